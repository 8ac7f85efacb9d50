"""The four-channel ECU application: frames in, frames out, one cycle at a time. No clock, no bus, no files.

The shape of ``ecu.app.EcuApplication`` for the four-wheel rig. ``on_frame`` validates every received frame
(codec + E2E + alive counter + DBC range + plausibility against the last accepted frame, ``ecu.rx_guard``; a
rejected frame is counted and moves nothing) and keeps the newest valid WheelSpeedFront, WheelSpeedRear and
Inertial of this cycle. ``run_cycle(send)`` runs ``ecu.core.four_channel.FourChannelAbs`` exactly once and sends
BrakePressureCmd at once (``command``), then the trace row, AbsWheelSpeeds, AbsVehicleState, AbsWheelStatus (one
wheel per frame, rotating), EcuTiming and EcuRxDiag at their DBC cycle times, staggered, and the diagnostics
(``after_command``); ``cycle()`` returns the same frames as a list.

What the core is told each cycle, per input:

* wheel i: ``wheel_received[i]`` is True if this cycle brought a frame of its axle that E2E accepted,
  ``wheel_valid[i]`` if the receive check accepted it whole and its ``WheelValid`` bit is set; otherwise the last
  accepted speed is held. A frame that came with the bit 0, or whose values the receive check refused (DBC
  range, implausible jump, non-finite), counts towards the core's sensor timeout (a latched sensor fault: a DTC
  per wheel-speed sensor); a lost frame, or one refused by E2E (CRC, alive counter), towards its frame timeout (a
  comm fault that ends with the next frame: a DTC per axle frame);
* inertial: ``inertial_valid`` is True only in the cycle an accepted Inertial frame with ``InertialStatus`` 1
  arrived (every 10 ms), with the last accepted values held in between; an out-of-range frame is a counted
  reject (RxOutOfRange) that still came. The core's timeouts: frames without a valid sample lose the sensor
  (latched, a DTC), no frame at all loses the frame (a DTC, until the next frame);
* pedal: the master-cylinder pressure of the newest accepted front frame whose ``PressureValid`` is set.

The ECU never reads a true speed: the rig's truth frame (VehicleTruth4W) is not addressed to it in the DBC, and
``on_frame`` drops every contract frame the ECU is not a receiver of before any check, as a CAN controller's
acceptance filter does (uncounted: another node's frame is not a fault); unknown IDs are counted rejects.
With no wheel-speed frame at all for ``SafetyConfig.sensor_timeout_cycles`` cycles (``ecu.safety``) the command
says PressureCmdValid 0 and EcuMode FailSafe: the modulator passes the driver's pressure through. Before the first
wheel-speed frame (power-up, ``SensorSupervisor`` WAITING) the core does not run: PressureCmdValid 0, Passive.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import can

from ecu.command_first import CommandFirstCycle, cycles_to_next_due
from ecu.comms import codec, dbc
from ecu.comms.reject import RejectReason
from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig
from ecu.core.controller import EcuMode
from ecu.core.four_channel import FourChannelAbs
from ecu.diag.calibration import rebuild_controller
from ecu.rx_guard import GuardedReceiver, Plausibility, StepCheck
from ecu.safety import SafetyConfig, SensorSupervisor
from ecu.trace4w import _WHEELS
from ecu.trace4w import APP_SCALAR_COLUMNS as APP_SCALAR_COLUMNS  # the trace's columns, imported from here too
from ecu.trace4w import APP_WHEEL_GROUPS as APP_WHEEL_GROUPS
from ecu.trace4w import SCALAR_COLUMNS as SCALAR_COLUMNS
from ecu.trace4w import WHEEL_GROUPS as WHEEL_GROUPS
from ecu.trace4w import Trace4W as Trace4W
from ecu.trace4w import trace_columns_4w as trace_columns_4w

if TYPE_CHECKING:
    import os

    from ecu.core.controller import AbsController
    from ecu.diag.node import DiagNode

_FRONT, _REAR, _INERTIAL = "WheelSpeedFront", "WheelSpeedRear", "Inertial"
#: What the four-channel ECU receives (besides diagnostics and the lockstep tick).
RX_FRAMES = (_FRONT, _REAR, _INERTIAL)
_Front, _Rear, _Inertial = codec.WheelSpeedFront, codec.WheelSpeedRear, codec.Inertial
#: rejects for the frame's values (DBC range, plausibility, non-finite): the frame came, its sensor's sample is bad
_DATA_REJECTS = (RejectReason.OUT_OF_RANGE, RejectReason.NON_FINITE)
#: The field order ``command`` unpacks the accepted frames in (tests/test_four_channel.py checks the codec's).
_FRONT_FIELDS = ("wheel_speed_fl_radps", "wheel_speed_fr_radps", "master_cyl_pressure_bar", "wheel_valid_fl",
                 "wheel_valid_fr", "pressure_valid", "alive_counter")
_REAR_FIELDS = ("wheel_speed_rl_radps", "wheel_speed_rr_radps", "wheel_valid_rl", "wheel_valid_rr", "rig_period",
                "alive_counter")
_FAILSAFE = EcuMode.FAILSAFE

#: The four-channel ECU's cyclic broadcast/status frames, in the order their transmission offsets are assigned.
PERIODIC_FRAMES_4W = ("AbsVehicleState", "AbsWheelSpeeds", "AbsWheelStatus", "EcuTiming", "EcuRxDiag")

def periodic_schedule_4w(period_s: float) -> dict[str, tuple[int, int]]:
    """Frame -> (every n cycles, in the cycles k with k % n == offset), as ``ecu.app.periodic_schedule``: n from
    the DBC's GenMsgCycleTime, offsets staggered over the shortest cycle so no cycle builds them all."""
    everies = [max(1, round(dbc.cycle_time_s(name) / period_s)) for name in PERIODIC_FRAMES_4W]
    shortest = min(everies)
    return {name: (every, (i * shortest // len(everies)) % every)
            for i, (name, every) in enumerate(zip(PERIODIC_FRAMES_4W, everies))}


def axle_plausibility(max_step_radps: float) -> dict[str, Plausibility]:
    """Check of a WheelSpeedFront/Rear frame against the last accepted one of its axle, ``periods`` sensor
    periods earlier: a wheel valid in both that moved more than ``max_step_radps`` per period is implausible
    (``SafetyConfig.max_wheel_step_radps``: 10x the fastest real wheel deceleration). Front and rear frames carry
    their two speeds in fields 0, 1 and their valid bits in fields 3, 4 (front) and 2, 3 (rear)."""
    return {_FRONT: StepCheck(max_step_radps, ((0, 3), (1, 4))), _REAR: StepCheck(max_step_radps, ((0, 2), (1, 3)))}


class FourWheelEcuApplication(CommandFirstCycle):
    """One four-channel ABS ECU: controller ``kind`` ('acs' | 'acm') per wheel, the four-channel calibration,
    and the safety settings of the receive checks (``ecu.safety.SafetyConfig``)."""

    #: The frame whose arrival releases a sensor-synchronised real-time cycle (the last of a period's pair).
    sync_frame = _REAR
    #: Frames the ECU process lets through its bus filter (besides diagnostics and the lockstep tick).
    rx_frames = RX_FRAMES

    def __init__(self, config: ControllerConfig, kind: str, safety: SafetyConfig | None = None,
                 four: FourChannelConfig | None = None, trace_capacity: int = 0,
                 trace_stream: str | os.PathLike[str] | None = None, *, can_fd: bool = False) -> None:
        if kind not in ("acs", "acm"):
            raise ValueError(f"controller: expected 'acs' or 'acm', got {kind!r}")
        del trace_stream  # the four-channel trace is kept in memory and written at the end
        self.config = config
        self.kind = kind
        self.safety = safety or SafetyConfig()
        self.four = four or FourChannelConfig(period_s=config.period_s)
        if abs(self.four.period_s - config.period_s) > 1e-15:
            raise ValueError(f"[abs] period_s: equal to the controller's period ({config.period_s} s), "
                             f"got {self.four.period_s}")
        self.abs4 = FourChannelAbs(self.four, config, kind)
        self.supervisor = SensorSupervisor(self.safety)
        self.receiver = GuardedReceiver(RX_FRAMES, resync_frames=self.safety.resync_frames,
                                        plausibility=axle_plausibility(self.safety.max_wheel_step_radps))
        self.trace = Trace4W(trace_capacity) if trace_capacity else None
        period = config.period_s
        self._period_s = period
        sched = periodic_schedule_4w(period)
        self._state_every, self._state_at = sched["AbsVehicleState"]
        self._speeds_every, self._speeds_at = sched["AbsWheelSpeeds"]
        self._status_every, self._status_at = sched["AbsWheelStatus"]
        self._timing_every, self._timing_at = sched["EcuTiming"]
        self._rxdiag_every, self._rxdiag_at = sched["EcuRxDiag"]
        # the next cycle with a broadcast due (the cycles in between skip _periodic_frames: one compare)
        self._periodic_due = 0
        self._schedule = tuple(sched.values())
        self._due_after = cycles_to_next_due(self._schedule)
        inertial_every = max(1, round(dbc.cycle_time_s(_INERTIAL) / period))
        #: cycles without an accepted valid Inertial frame after which InertialValid reads 0 on the bus
        self._inertial_late = 2 * inertial_every
        self._front: codec.WheelSpeedFront | None = None  # newest accepted this cycle
        self._rear: codec.WheelSpeedRear | None = None
        self._inertial: codec.Inertial | None = None
        self._n_front = self._n_rear = 0
        # came this cycle with values the receive check refused (_DATA_REJECTS): front, rear, inertial
        self._refused_kind = {codec.frame_codec(n).frame_id: i for i, n in enumerate(RX_FRAMES)}
        self._refused = [False, False, False]
        self.wheel_speed_radps = [0.0] * 4  # last accepted (held), rad/s
        self.wheel_valid = [False] * 4  # what the core was told this cycle
        self.wheel_received = [False] * 4
        self.pedal_pressure_bar = 0.0
        self._accel = [0.0, 0.0, 0.0]  # last accepted ax, ay, yaw rate
        self.inertial_valid = False  # an accepted valid Inertial frame within _inertial_late cycles
        self._inertial_age = 1 << 30
        self.pressure_cmd_bar = [0.0] * 4
        #: RigPeriod of the newest accepted WheelSpeedRear (-1: none yet): which vehicle period a cycle answered
        self.rig_period = -1
        self.cycle_count = 0
        self.samples = 0  # cycles with at least one accepted wheel-speed frame
        self.sensor_invalid = 0  # accepted wheel-speed frames with a WheelValid bit 0
        self.inertial_invalid = 0  # accepted Inertial frames with InertialStatus 0
        self.dropped_burst = 0  # accepted frames beyond the newest of their kind in one cycle
        self.overruns = 0
        self._last_echo: int | None = None
        self._tx_counter = 0
        self._status_wheel = 0
        self._mode = EcuMode.PASSIVE
        self._win_late = self._win_exec = self._win_period = 0
        self._radius_m = self.four.car.wheel_radius_m
        self.diag: DiagNode | None = None
        self._diag_ids: frozenset[int] = frozenset()
        # Contract frames the ECU is not a receiver of (the rig's truth, other ECUs' broadcasts): a CAN controller's
        # acceptance filter drops them before any check, uncounted. Unknown IDs still count as rejects.
        self._not_for_us = frozenset(m.frame_id for m in dbc.messages().values() if "ECU" not in m.receivers
                                     and m.frame_id not in {codec.frame_codec(n).frame_id for n in RX_FRAMES})
        #: False: only BrakePressureCmd is built (nobody on the link receives the rest)
        self.status_frames = True
        self._encode_cmd = codec.frame_codec("BrakePressureCmd").encode
        self._encode_state = codec.frame_codec("AbsVehicleState").encode
        self._encode_speeds = codec.frame_codec("AbsWheelSpeeds").encode
        self._encode_status = codec.frame_codec("AbsWheelStatus").encode
        #: a CAN FD bus (``[can] fd``, ``ecu.comms.can_fd``): the four wheels in one AbsWheelStatusFd every 10 ms
        self.can_fd = bool(can_fd)
        self._encode_status_fd = codec.frame_codec("AbsWheelStatusFd").encode
        self._status_fd_values: list[Any] = [0] * 32  # reused: the FD frame's 32 fields, 8 per wheel
        self._rest: list[can.Message] = []  # run_cycle's frames after the command (preallocated, reused)
        self._dtc_states_last: tuple[tuple[str, bool], ...] = tuple(
            (n, False) for n in ("wheel_sensor_fl", "wheel_sensor_fr", "wheel_sensor_rl", "wheel_sensor_rr",
                                 "inertial_sensor", "wheel_frame_front", "wheel_frame_rear", "inertial_frame"))

    # ------------------------------------------------------------------ what the diagnostics ask
    @property
    def ctrl(self) -> AbsController:
        """The front-left wheel's MMAC core (the single-wheel DIDs read it; per-wheel state: ``abs4``)."""
        return self.abs4.cores[0]

    @property
    def mode(self) -> EcuMode:
        return self._mode

    @property
    def vehicle_speed_mps(self) -> float:
        """The ECU's estimate of the vehicle speed (the reference speed: no true speed reaches the ECU)."""
        return float(self.abs4.reference_speed_mps)

    def attach_diagnostics(self, node: DiagNode) -> None:
        """Serve UDS through ``node`` (ecu.diag.node.DiagNode); applies its stored calibration."""
        self.diag = node
        self._diag_ids = node.rx_ids
        node.attach(self)

    def reconfigure(self, config: ControllerConfig) -> None:
        """Run every wheel's core on ``config`` from the next cycle on (a calibration write between two cycles)."""
        if config.period_s != self.config.period_s or config.models != self.config.models:
            raise ValueError("reconfigure: period_s and models are fixed while the ECU runs")
        self.config = config
        cores = self.abs4.cores
        for i in range(len(cores)):
            cores[i] = rebuild_controller(cores[i], config)

    def reset_controller(self) -> None:
        """ECU reset (UDS 0x11): the four-channel core at its power-up state."""
        self.abs4.reset()

    def dtc_states(self) -> tuple[tuple[str, bool], ...]:
        """(DTC name, failed) of the four-channel monitors (dbc/abs_diag.toml): one per wheel-speed sensor and
        one for the inertial sensor (the core latches these faults), one per axle's wheel-speed frame and one for
        the Inertial frame (their timeouts: failed while the frame stays away)."""
        a = self.abs4
        f, c = a.sensor_fault, a.comm_lost
        fl, fr, rl, rr, ine = bool(f[0]), bool(f[1]), bool(f[2]), bool(f[3]), bool(a.inertial_fault)
        front, rear, ine_frame = bool(c[0] or c[1]), bool(c[2] or c[3]), bool(a.inertial_comm_lost)
        last = self._dtc_states_last
        if (last[0][1] is fl and last[1][1] is fr and last[2][1] is rl and last[3][1] is rr
                and last[4][1] is ine and last[5][1] is front and last[6][1] is rear and last[7][1] is ine_frame):
            return last  # unchanged (the common cycle): the same tuple, nothing built
        last = (("wheel_sensor_fl", fl), ("wheel_sensor_fr", fr), ("wheel_sensor_rl", rl), ("wheel_sensor_rr", rr),
                ("inertial_sensor", ine), ("wheel_frame_front", front), ("wheel_frame_rear", rear),
                ("inertial_frame", ine_frame))
        self._dtc_states_last = last
        return last

    def wheel_values(self, name: str) -> dict[str, float]:
        """The per-wheel live DIDs (dbc/abs_diag.toml, ``ecu.diag.node.WHEEL_DIDS``) by field name."""
        a = self.abs4
        w = _WHEELS
        if name == "wheel_speeds":
            r, s, ws = self._radius_m, a.radius_scale, self.wheel_speed_radps
            return {f"wheel_speed_{w[i]}_mps": ws[i] * r * s[i] for i in range(4)}
        if name == "wheel_slip":
            return {f"slip_{w[i]}": _finite(a.slip[i]) for i in range(4)}
        if name == "wheel_mu_hat":
            return {f"mu_hat_{w[i]}": _finite(a.mu_hat[i]) for i in range(4)}
        if name == "wheel_pressure_cmd":
            return {f"pressure_cmd_{w[i]}_bar": self.pressure_cmd_bar[i] for i in range(4)}
        if name == "reference_speed":
            faults = (sum(1 << i for i in range(4) if a.sensor_fault[i]) | (16 if a.inertial_fault else 0)
                      | (32 if a.comm_lost[0] or a.comm_lost[1] else 0) | (64 if a.comm_lost[2] or a.comm_lost[3] else 0)
                      | (128 if a.inertial_comm_lost else 0))
            return {"reference_speed_mps": _finite(a.reference_speed_mps),
                    "reference_accel_mps2": _finite(a.reference_accel_mps2),
                    "accel_offset_mps2": _finite(a.accel_offset_mps2), "degraded_mode": float(int(a.degraded)),
                    "sensor_faults": float(faults)}
        raise KeyError(f"live DID {name!r}: no source in ecu.app4w")

    def diag_service(self) -> list[can.Message]:
        """Diagnostics without a control cycle (lockstep between sensor frames): jobs, one request, ISO-TP."""
        out: list[can.Message] = []
        if self.diag is not None:
            self.diag.begin_cycle(self)
            self.diag.link.service(out, self.diag._handle)
        return out

    # ------------------------------------------------------------------ rx
    def on_frame(self, msg: can.Message) -> None:
        """Validate one received frame; keeps the newest accepted one of each kind for this cycle. Never raises."""
        fid = getattr(msg, "arbitration_id", None)
        if self._diag_ids and fid in self._diag_ids:
            assert self.diag is not None
            self.diag.on_frame(msg)
            return
        if fid in self._not_for_us and not getattr(msg, "is_extended_id", True):
            return  # the acceptance filter: a contract frame not addressed to the ECU is not received at all
        res = self.receiver.decode(msg)
        t = type(res)
        if t is _Front:
            if self._front is not None:
                self.dropped_burst += 1
            self._front = res
            self._n_front += 1
        elif t is _Rear:
            if self._rear is not None:
                self.dropped_burst += 1
            self._rear = res
            self._n_rear += 1
        elif t is _Inertial:
            self._inertial = res
        elif res in _DATA_REJECTS and fid in self._refused_kind:
            self._refused[self._refused_kind[fid]] = True

    # ------------------------------------------------------------------ cycle
    def command(self) -> can.Message:
        """The cycle's critical path: diagnostics' calibration writes, this cycle's inputs, the four-channel core
        once, and the BrakePressureCmd frame. ``after_command`` completes the cycle."""
        diag = self.diag
        if diag is not None:
            diag.begin_cycle(self)
        w, valid, came = self.wheel_speed_radps, self.wheel_valid, self.wheel_received
        front, rear, ine = self._front, self._rear, self._inertial
        self._front = self._rear = self._inertial = None
        # an accepted frame is unpacked whole, in its value tuple's field order (_FRONT_FIELDS, _REAR_FIELDS)
        if front is not None:
            w[0], w[1], pedal, valid[0], valid[1], pedal_valid, _ = front
            if pedal_valid:
                self.pedal_pressure_bar = pedal
            if not (valid[0] and valid[1]):
                self.sensor_invalid += (not valid[0]) + (not valid[1])
        else:
            valid[0] = valid[1] = False
        refused = self._refused
        came[0] = came[1] = front is not None or refused[0]
        if rear is not None:
            # the echo names the frame that releases the cycle (sync_frame; the pair shares its alive counter): a
            # command that repeats it ran at the ECU's own deadline without that frame
            w[2], w[3], valid[2], valid[3], self.rig_period, self._last_echo = rear
            if not (valid[2] and valid[3]):
                self.sensor_invalid += (not valid[2]) + (not valid[3])
        else:
            valid[2] = valid[3] = False
        came[2] = came[3] = rear is not None or refused[1]
        ine_came = ine is not None or refused[2]
        refused[0] = refused[1] = refused[2] = False
        fresh = front is not None or rear is not None
        if fresh:
            self.samples += 1
        acc = self._accel
        ine_ok = False
        if ine is not None:
            if ine.inertial_valid:
                acc[0], acc[1], acc[2] = ine.accel_x_mps2, ine.accel_y_mps2, ine.yaw_rate_radps
                ine_ok = True
                self._inertial_age = 0
            else:
                self.inertial_invalid += 1
        if not ine_ok:
            self._inertial_age += 1
        self.inertial_valid = self._inertial_age <= self._inertial_late
        sup = self.supervisor
        failsafe = sup.step(fresh)
        p = self.pressure_cmd_bar
        started = sup.started
        if started:
            a = self.abs4
            p[0], p[1], p[2], p[3] = a.update(w, valid, self.pedal_pressure_bar, acc[0], acc[1], acc[2], ine_ok, came,
                                              ine_came)
            self._mode = _FAILSAFE if failsafe else a.mode
        # else power-up, no wheel-speed frame yet: the core does not run (its sensor timeouts would latch faults
        # of sensors that have not spoken yet); Passive, and the modulator passes the driver's pressure through
        command_valid = started and not failsafe
        echo = self._last_echo
        msg = self._encode_cmd((p[0], p[1], p[2], p[3], command_valid, int(self._mode), self._tx_counter,
                                echo or 0, echo is not None))
        self._tx_counter = (self._tx_counter + 1) & 0x0F
        return msg

    def after_command(self, out: list[can.Message], lateness_ns: int = 0, exec_ns: int = 0,
                      period_ns: int = 0) -> None:
        """The cycle after its command: its trace row, the timing window, the broadcasts due and the diagnostics
        (their responses) appended to ``out``; then the cycle is counted."""
        k = self.cycle_count
        if self.trace is not None:
            self.trace.record(k * self._period_s, self)
        if lateness_ns > self._win_late:
            self._win_late = lateness_ns
        if exec_ns > self._win_exec:
            self._win_exec = exec_ns
        if period_ns > self._win_period:
            self._win_period = period_ns
        if self.status_frames and k >= self._periodic_due:
            self._periodic_frames(k, out)
        diag = self.diag
        if diag is not None:
            diag.end_cycle(self, out, lateness_ns)
        self.cycle_count = k + 1

    def _periodic_frames(self, k: int, out: list[can.Message]) -> None:
        if k % self._state_every == self._state_at:
            out.append(self._state_frame())
        if k % self._speeds_every == self._speeds_at:
            r, s, w = self._radius_m, self.abs4.radius_scale, self.wheel_speed_radps
            out.append(self._encode_speeds((w[0] * r * s[0], w[1] * r * s[1], w[2] * r * s[2], w[3] * r * s[3])))
        if k % self._status_every == self._status_at:
            out.append(self._wheel_status_fd_frame() if self.can_fd else self._wheel_status_frame())
        if k % self._rxdiag_every == self._rxdiag_at:
            out.append(codec.encode_ecu_rx_diag(*self.receiver.reject_counts[1:]))
        if k % self._timing_every == self._timing_at:
            out.append(codec.encode_ecu_timing(self._win_late / 1e3, self._win_exec / 1e3, self._win_period / 1e3,
                                               k))
            self._win_late = self._win_exec = self._win_period = 0
        due = self._due_after
        self._periodic_due = k + 1 + (due[k % len(due)] if due is not None else
                                      min((at - k - 1) % every for every, at in self._schedule))

    def _state_frame(self) -> can.Message:
        a = self.abs4
        act, fault = a.abs_active, a.sensor_fault
        active = (1 if act[0] else 0) | (2 if act[1] else 0) | (4 if act[2] else 0) | (8 if act[3] else 0)
        faults = (1 if fault[0] else 0) | (2 if fault[1] else 0) | (4 if fault[2] else 0) | (8 if fault[3] else 0)
        return self._encode_state((_finite(a.reference_speed_mps), _finite(a.reference_accel_mps2), active,
                                   a.ebd_active, a.abs_warning_lamp, a.ebd_warning_lamp, int(a.degraded),
                                   int(self._mode), self.inertial_valid, faults, a.inertial_fault,
                                   _finite(a.accel_offset_mps2), self.receiver.rejected))

    def _wheel_status_frame(self) -> can.Message:
        i = self._status_wheel
        self._status_wheel = (i + 1) & 3
        a = self.abs4
        core = a.cores[i]
        model = a.active_model[i]
        return self._encode_status((i, _finite(a.slip[i]), _finite(core.slip_target), _finite(a.mu_hat[i]),
                                    min(max(int(model), 0), 4), self.wheel_valid[i], a.sensor_fault[i],
                                    a.switches[i], _finite(a.radius_scale[i], 1.0)))

    def _wheel_status_fd_frame(self) -> can.Message:
        a, v = self.abs4, self._status_fd_values
        for i in range(4):
            v[8 * i:8 * i + 8] = (_finite(a.slip[i]), _finite(a.cores[i].slip_target), _finite(a.mu_hat[i]),
                                  min(max(int(a.active_model[i]), 0), 4), self.wheel_valid[i], a.sensor_fault[i],
                                  a.switches[i], _finite(a.radius_scale[i], 1.0))
        return self._encode_status_fd(v)

    # ------------------------------------------------------------------ reporting
    def counters(self) -> dict[str, Any]:
        """What was received, rejected (by cause) and used; for ecu_report.json."""
        a = self.abs4
        return {"vehicle": "four_wheel", "cycles": self.cycle_count, "samples_used": self.samples,
                "accepted_frames": self.receiver.accepted, "rejected_frames": self.receiver.rejected,
                "rejected_by_cause": self.receiver.rejected_by_cause(),
                "sensor_invalid": self.sensor_invalid, "inertial_invalid": self.inertial_invalid,
                "dropped_in_burst": self.dropped_burst,
                "failsafe_entered": self.supervisor.entered, "failsafe_recovered": self.supervisor.recovered,
                "overruns": self.overruns,
                "sensor_fault": [bool(x) for x in a.sensor_fault], "inertial_fault": bool(a.inertial_fault),
                "degraded": int(a.degraded),
                # what the run's summary needs of the core (plant_hil.runs.bus_report4w): the offline run reads them
                # off the FourChannelAbs object, a bus run off this report
                "four_channel": {"switches": [int(x) for x in a.switches],
                                 "switch_events": [[int(c), int(i), int(j)] for c, i, j in a.switch_events],
                                 "anchors": int(a.reference.anchors), "sensor_fault": [bool(x) for x in a.sensor_fault],
                                 "inertial_fault": bool(a.inertial_fault),
                                 "accel_offset_mps2": float(a.accel_offset_mps2),
                                 "radius_scale": [float(x) for x in a.radius_scale]},
                "counter_tracker": {n: {"accepted": t.accepted, "lost": t.lost, "repeated": t.repeated,
                                        "skipped": t.skipped, "resyncs": t.resyncs}
                                    for n, t in self.receiver.trackers.items()}}


def _finite(x: float, default: float = 0.0) -> float:
    """``x`` if finite, else ``default`` (the DBC ranges have no "unknown"; the encoders refuse NaN)."""
    return x if math.isfinite(x) else default
