"""The ECU application: frames in, frames out, one cycle at a time. No clock, no bus, no files.

``on_frame`` validates every received frame (codec + E2E + counter + range) and keeps the valid sensor samples
of this cycle; ``run_cycle(send)`` runs the controller once per fresh sample (so the discrete-time controller sees
the sensor's own rate), supervises the sensor (``ecu.safety``) and sends BrakeCmd at once (``command``, the
cycle's critical path), then records the trace, builds EcuStatus, EcuModelDebug, EcuTiming and EcuRxDiag at their
DBC cycle times and serves the diagnostics (``after_command``) and sends those frames; ``cycle()`` returns the
same frames as a list.  The runtime (``ecu.runtime``) owns time and the bus.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import can

from ecu.command_first import CommandFirstCycle, cycles_to_next_due
from ecu.comms import codec, dbc
from ecu.config import ControllerConfig
from ecu.core.controller import AbsController, EcuMode
from ecu.diag.calibration import rebuild_controller
from ecu.measurement import EcuTrace
from ecu.rx_guard import GuardedReceiver
from ecu.safety import SafetyConfig, SensorSupervisor, wheel_speed_plausibility

if TYPE_CHECKING:
    import os

    from ecu.diag.node import DiagNode

_WHEEL = "WheelSpeed"
_WheelSpeed = codec.WheelSpeed
_ACTIVE = EcuMode.ACTIVE
_FAILSAFE = EcuMode.FAILSAFE
# EcuStatus.FaultFlags bits as plain ints: an IntFlag's member read and its | each cost ~0.15-1 us in the cycle
_F_TIMEOUT, _F_BAD_FRAMES, _F_OVERRUN = (int(f) for f in (codec.FaultFlag.SENSOR_TIMEOUT, codec.FaultFlag.BAD_FRAMES,
                                                         codec.FaultFlag.OVERRUN))


#: The ECU's cyclic status frames, in the order their transmission offsets are assigned.
PERIODIC_FRAMES = ("EcuStatus", "EcuModelDebug", "EcuTiming", "EcuRxDiag")


def overrides_cycle_only(cls: type) -> bool:
    """True for an application class (an ``[ecu] build``) that overrides ``cycle()`` below the class that defines
    its ``run_cycle``: what the loops then call is its ``cycle()``, its frames sent when it returns (its command
    after its whole cycle, as that list API always sent them), so that the override still takes effect."""
    def definer(name: str) -> type | None:
        return next((k for k in cls.__mro__ if name in vars(k)), None)

    c, r = definer("cycle"), definer("run_cycle")
    return c is not None and r is not None and c is not r and issubclass(c, r)


def periodic_schedule(period_s: float) -> dict[str, tuple[int, int]]:
    """Frame -> (every n cycles, in the cycles k with k % n == offset) for ``PERIODIC_FRAMES``.

    n is the DBC's GenMsgCycleTime in cycles. The offsets (AUTOSAR COM's ComTxModeTimeOffset) stagger the
    frames over the shortest of their cycles, so that no cycle builds and sends all of them at once: built
    together every 10th cycle they cost that cycle 15-40 us more on this VM, the real-time ECU's p90-p99
    execution time. At 1 kHz: EcuStatus in cycles 0, 10, ..., EcuModelDebug 2, 12, ..., EcuTiming 5, 15, ...,
    EcuRxDiag 7, 107, ...
    """
    everies = [max(1, round(dbc.cycle_time_s(name) / period_s)) for name in PERIODIC_FRAMES]
    shortest = min(everies)
    return {name: (every, (i * shortest // len(everies)) % every)
            for i, (name, every) in enumerate(zip(PERIODIC_FRAMES, everies))}



class EcuApplication(CommandFirstCycle):
    """One ABS ECU: controller ``kind`` ('acs' | 'acm'), its calibration and its safety settings."""

    def __init__(self, config: ControllerConfig, kind: str, safety: SafetyConfig | None = None,
                 trace_capacity: int = 0, trace_stream: str | os.PathLike[str] | None = None) -> None:
        if kind not in ("acs", "acm"):
            raise ValueError(f"controller: expected 'acs' or 'acm', got {kind!r}")
        self.config = config
        self.kind = kind
        self.safety = safety or SafetyConfig()
        self.ctrl = AbsController(config, multiple_models=(kind == "acm"))
        self.supervisor = SensorSupervisor(self.safety)
        # Rejected frames move nothing, not even the counter check (ecu.rx_guard).
        self.receiver = GuardedReceiver([_WHEEL], resync_frames=self.safety.resync_frames,
                                        plausibility={_WHEEL: wheel_speed_plausibility(self.safety)})
        # trace_stream: a file the trace is mapped to as it is recorded (readable after kill -9).
        # The stream's first 40 s of rows are faulted in writable at once (ecu.measurement._populate_for_writing).
        self.trace = EcuTrace(len(self.ctrl.model_mu), trace_capacity, stream_path=trace_stream,
                              populate_rows=round(40.0 / config.period_s)) if trace_capacity else None
        period = config.period_s
        sched = periodic_schedule(period)
        self._status_every, self._status_at = sched["EcuStatus"]
        self._debug_every, self._debug_at = sched["EcuModelDebug"]
        self._timing_every, self._timing_at = sched["EcuTiming"]
        self._rxdiag_every, self._rxdiag_at = sched["EcuRxDiag"]
        self._schedule = tuple(sched.values())  # (every, offset) of each frame
        self._periodic_due = 0  # the first cycle _periodic_frames must see (it sets the next)
        self._due_after = cycles_to_next_due(self._schedule)
        # Switch events: queued in the cycle of the switch, sent at most once per DBC cycle time (min interval);
        # a bounded ring, preallocated: (cycle, from, to, delta_v) per slot.
        self._event_every = max(1, round(dbc.cycle_time_s("EcuSwitchEvent") / period))
        self._events: list[list[Any]] = [[0, 0, 0, 0.0] for _ in range(8)]  # [cycle, from, to, delta_v]
        self._events_head = self._events_n = 0
        self._events_dropped = 0
        self._switch_count = 0
        self._last_event_k = -self._event_every
        self._n_v = min(len(self.ctrl.model_mu), 4) + 1  # EcuModelDebug.ModelIndex is 0..4
        self._pending: list[codec.WheelSpeed] = []
        self._max_samples = self.safety.max_samples_per_cycle
        self._stall_samples = 1 + round(config.command_delay_max_s / config.period_s)
        self.cycle_count = 0
        self.samples = 0  # valid sensor samples used by the controller
        self.sensor_invalid = 0  # CRC-valid frames whose SensorStatus said "invalid"
        self.dropped_burst = 0  # valid samples beyond max_samples_per_cycle in one cycle (oldest dropped)
        self.overruns = 0
        self._last_counter: int | None = None
        self._tx_counter = 0
        self._debug_index = 0
        self._demand_nm = 0.0
        self._torque_nm = 0.0
        self._mode = EcuMode.PASSIVE
        self._win_late = self._win_exec = self._win_period = 0
        self._sample_index = 0
        self._rejected_at_status = 0  # receiver.rejected when the last EcuStatus was built
        self.sample_time_s = 0.0  # ECU time of the last sample: sensor periods since the first (alive counter)
        self.vehicle_speed_mps = 0.0  # reference speed of the last valid sample
        self.diag: DiagNode | None = None  # once attach_diagnostics() is called
        self._diag_ids: frozenset[int] = frozenset()
        #: False: the status, debug, timing, rx-diag and switch-event frames are not built (nobody on the link
        #: receives them: the in-process lockstep link, plant_hil.runs.inprocess). BrakeCmd always is.
        self.status_frames = True
        self._encode_brake = codec.frame_codec("BrakeCmd").encode
        self._period_s = config.period_s
        self._trace_due = False  # the newest sample's trace row waits for after_command
        self._rest: list[can.Message] = []  # run_cycle's frames after the command (preallocated, reused)

    # ------------------------------------------------------------------ diagnostics / calibration
    def attach_diagnostics(self, node: DiagNode) -> None:
        """Serve UDS through ``node`` (ecu.diag.node.DiagNode); applies its stored calibration."""
        self.diag = node
        self._diag_ids = node.rx_ids
        node.attach(self)

    def reconfigure(self, config: ControllerConfig) -> None:
        """Run on ``config`` from the next cycle on (a calibration write, between two cycles). The controller
        carries on from its state (ecu.diag.calibration.rebuild_controller); the period cannot change."""
        if config.period_s != self.config.period_s or config.models != self.config.models:
            raise ValueError("reconfigure: period_s and models are fixed while the ECU runs")
        self.config = config
        self.ctrl = rebuild_controller(self.ctrl, config)

    @property
    def mode(self) -> EcuMode:
        return self._mode

    def diag_service(self) -> list[can.Message]:
        """Diagnostics without a control cycle (lockstep between sensor frames): jobs, one request, ISO-TP."""
        out: list[can.Message] = []
        if self.diag is not None:
            self.diag.begin_cycle(self)
            self.diag.link.service(out, self.diag._handle)
        return out

    # ------------------------------------------------------------------ rx
    def on_frame(self, msg: can.Message) -> None:
        """Validate one received frame; valid WheelSpeed samples queue for this cycle. Never raises."""
        if self._diag_ids and getattr(msg, "arbitration_id", None) in self._diag_ids:
            assert self.diag is not None  # _diag_ids is set by attach_diagnostics
            self.diag.on_frame(msg)
            return
        res = self.receiver.decode(msg)
        if type(res) is _WheelSpeed:
            if not res.sensor_valid:
                self.sensor_invalid += 1
                return
            self._pending.append(res)

    # ------------------------------------------------------------------ cycle
    def command(self) -> can.Message:
        """The cycle's critical path: diagnostics' calibration writes, the controller once per fresh sample of
        this cycle, the sensor supervision, and the BrakeCmd frame. ``after_command`` completes the cycle."""
        diag = self.diag
        if diag is not None:
            diag.begin_cycle(self)  # calibration writes apply here, between two cycles
        pending = self._pending
        n = len(pending)
        valid = n > 0
        if n > self._stall_samples:
            self.ctrl.torque_unknown()  # stalled beyond the delay the actuator model bounds: applied torque unknown
        if n > self._max_samples:
            self.dropped_burst += n - self._max_samples
            del pending[:n - self._max_samples]
            self.ctrl.sample_gap()
        failsafe = self.supervisor.step(valid)
        ctrl = self.ctrl
        if valid:
            trace = self.trace
            period_s = self._period_s
            newest = pending[-1]
            for s in pending:
                last = self._last_counter
                # Sensor periods since the last sample, from the alive counter (lost frames show as a jump).
                step = 0 if last is None else (s.alive_counter - last) % 16 or 16
                if step != 1 and last is not None:
                    ctrl.sample_gap()
                self._last_counter = s.alive_counter
                self._sample_index += step
                self.sample_time_s = self._sample_index * period_s
                self._demand_nm = s.brake_demand_nm
                self.vehicle_speed_mps = s.vehicle_speed_mps
                if failsafe:
                    ctrl.sample_gap()
                    continue
                from_model = ctrl.active_model
                self._torque_nm = ctrl.update(s.wheel_speed_radps, s.vehicle_speed_mps, s.brake_demand_nm)
                self.samples += 1
                if ctrl.switched_to:
                    self._queue_switch(from_model, ctrl.switched_to, ctrl.switch_delta_v)
                if trace is not None:
                    if s is newest:
                        self._trace_due = True  # recorded after the command is sent (the state stays as it is)
                    else:
                        trace.record(self.sample_time_s, ctrl)
            pending.clear()
        if failsafe:
            self._mode = _FAILSAFE
            self._torque_nm = self._demand_nm
        elif valid:
            self._mode = ctrl.mode
        # else: no fresh sample this cycle -> hold the last command (zero-order hold)

        echo = self._last_counter  # the newest sensor frame this command was computed from (latency echo)
        mode = self._mode
        torque, active = self._torque_nm, mode == _ACTIVE
        if diag is not None and diag.actuator_torque_nm is not None:  # UDS actuator test (only at standstill)
            torque, active = diag.actuator_torque_nm, True
        msg = self._encode_brake((torque, active, int(mode), self._tx_counter, echo or 0, echo is not None))
        self._tx_counter = (self._tx_counter + 1) & 0x0F
        return msg

    def after_command(self, out: list[can.Message], lateness_ns: int = 0, exec_ns: int = 0,
                      period_ns: int = 0) -> None:
        """The cycle after its command: the trace of its newest sample, the timing window, the status frames
        due and the diagnostics (their responses) appended to ``out``; then the cycle is counted."""
        if self._trace_due:
            self._trace_due = False
            assert self.trace is not None  # _trace_due is set only with a trace
            self.trace.record(self.sample_time_s, self.ctrl)
        k = self.cycle_count
        if lateness_ns > self._win_late:
            self._win_late = lateness_ns
        if exec_ns > self._win_exec:
            self._win_exec = exec_ns
        if period_ns > self._win_period:
            self._win_period = period_ns
        if self.status_frames and (k >= self._periodic_due or self._events_n):
            self._periodic_frames(k, out)
        diag = self.diag
        if diag is not None:
            diag.end_cycle(self, out, lateness_ns)
        self.cycle_count = k + 1

    def _periodic_frames(self, k: int, out: list[can.Message]) -> None:
        """EcuStatus, EcuModelDebug, EcuSwitchEvent, EcuRxDiag and EcuTiming when due in cycle ``k`` (each at its
        own offset: ``periodic_schedule``)."""
        if k % self._status_every == self._status_at:
            out.append(self._status_frame())
        if k % self._debug_every == self._debug_at:
            out.append(self._debug_frame())
        if self._events_n and k - self._last_event_k >= self._event_every:
            ev = self._events[self._events_head]
            self._events_head = (self._events_head + 1) % len(self._events)
            self._events_n -= 1
            self._switch_count += 1
            out.append(codec.encode_ecu_switch_event(ev[0], ev[1], ev[2], self._switch_count, ev[3]))
            self._last_event_k = k
        if k % self._rxdiag_every == self._rxdiag_at:
            out.append(codec.encode_ecu_rx_diag(*self.receiver.reject_counts[1:]))
        if k % self._timing_every == self._timing_at:
            out.append(codec.encode_ecu_timing(self._win_late / 1e3, self._win_exec / 1e3, self._win_period / 1e3,
                                               k))
            self._win_late = self._win_exec = self._win_period = 0
        # the next cycle with a status frame due (every cycle in between skips this call: one compare)
        due = self._due_after
        self._periodic_due = k + 1 + (due[k % len(due)] if due is not None else
                                      min((at - k - 1) % every for every, at in self._schedule))

    def _queue_switch(self, from_model: int, to_model: int, delta_v: float) -> None:
        """Queue an EcuSwitchEvent of this cycle; with the ring full the oldest is dropped (counted; the
        receiver sees a SwitchCount gap)."""
        ring = self._events
        if self._events_n == len(ring):
            self._events_head = (self._events_head + 1) % len(ring)
            self._events_n -= 1
            self._events_dropped += 1
            self._switch_count += 1
        slot = ring[(self._events_head + self._events_n) % len(ring)]
        ctrl = self.ctrl
        if ctrl.config.slip_target == "peak" and ctrl.multiple_models:  # on the bus: surfaces, as in EcuStatus
            shapes = ctrl.model_shape
            from_model = min(shapes[from_model - 1] + 1, 4) if from_model else 0
            to_model = min(shapes[to_model - 1] + 1, 4) if to_model else 0
        slot[0], slot[1], slot[2] = self.cycle_count, from_model, to_model
        slot[3] = delta_v if delta_v == delta_v else 0.0
        self._events_n += 1

    def _status_frame(self) -> can.Message:
        ctrl = self.ctrl
        flags = 0
        if self.supervisor.failsafe:
            flags |= _F_TIMEOUT
        rejected = self.receiver.rejected
        if rejected != self._rejected_at_status:  # DBC: rejected frames seen in this status window
            flags |= _F_BAD_FRAMES
            self._rejected_at_status = rejected
        if self.overruns:
            flags |= _F_OVERRUN
        # slip_target = "peak": the target follows the identified surface, and ActiveModel (0..4 on the bus) carries
        # that surface, 1 + its index in [controller] surfaces (0 before the first switch); the full bank index
        # is in the ECU trace and the switch events.
        model = ctrl.active_model
        if ctrl.config.slip_target == "peak" and ctrl.multiple_models and model:
            model = min(ctrl.shape + 1, 4)
        return codec.encode_ecu_status(ctrl.slip, ctrl.slip_target, ctrl.mu_hat, model,
                                       int(self._mode), flags, self.overruns, rejected)

    def _debug_frame(self) -> can.Message:
        i = self._debug_index
        self._debug_index = (i + 1) % self._n_v
        v = self.ctrl.v_est[i]
        theta_ls = self.ctrl.theta_ls
        ref = self.ctrl.mu_hat if i == 0 else self.ctrl.model_mu[i - 1]
        err = theta_ls - ref
        # NaN (estimator not excited) is sent as 0 with V = 0: the DBC range has no "unknown"; the dashboard
        # reads V only where EcuStatus says the ECU is active.
        return codec.encode_ecu_model_debug(i, v if v == v else 0.0, err if err == err else 0.0)

    # ------------------------------------------------------------------ reporting
    def counters(self) -> dict[str, Any]:
        """What was received, rejected (by cause) and used; for timing.json / the soak report."""
        return {"cycles": self.cycle_count, "samples_used": self.samples, "accepted_frames": self.receiver.accepted,
                "rejected_frames": self.receiver.rejected,
                "rejected_by_cause": self.receiver.rejected_by_cause(),
                "sensor_invalid": self.sensor_invalid, "dropped_in_burst": self.dropped_burst,
                "failsafe_entered": self.supervisor.entered, "failsafe_recovered": self.supervisor.recovered,
                "overruns": self.overruns,
                # alive-counter check per frame: frames skipped over inside max delta (lost), repeats, jumps,
                # resynchronisations onto a new sequence (ecu.rx_guard)
                "counter_tracker": {n: {"accepted": t.accepted, "lost": t.lost, "repeated": t.repeated,
                                        "skipped": t.skipped, "resyncs": getattr(t, "resyncs", 0)}
                                    for n, t in self.receiver.trackers.items()}}
