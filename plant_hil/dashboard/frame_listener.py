"""The dashboard's frame decoder: contract frames into dashboard columns on the ECU's time, batched for Rerun.

The process around it (live bus, bus log, command line) is :mod:`plant_hil.dashboard.bus_listener`; nothing here
is ever imported by the ECU (rerun would stall its loop).

Frames (``dbc/abs.dbc``, decoded by ``ecu.comms.codec``): EcuStatus, EcuModelDebug, EcuTiming, VehicleTruth,
BrakeCmd, WheelSpeed, and EcuSwitchEvent when the DBC has it.

Time axis: "time since braking started" on the ECU's clock, like summary.json.

* ECU frames are placed on their exact ECU cycle. The ECU sends one BrakeCmd per cycle, first in the cycle, with
  a 4-bit alive counter; EcuTiming carries the cycle count (13 bits) of its cycle. So a BrakeCmd is at cycle
  ``previous + counter delta``, re-anchored by every EcuTiming, and EcuStatus / EcuModelDebug / EcuTiming /
  EcuSwitchEvent belong to the cycle of the BrakeCmd before them. ECU time = cycle x control period (the
  BrakeCmd cycle time of the DBC). Wraps (counter, cycle count) are resolved with the receive time.
* Plant frames (WheelSpeed, VehicleTruth) are placed by receive time after the latest ECU cycle.
* Braking starts at plant time 0: VehicleTruth.SimTime_s is the vehicle's time since braking started, so
  ``origin = ECU time(VehicleTruth) - SimTime_s`` (median of the first ``ORIGIN_FRAMES`` frames, rounded to a
  period). In lockstep runs the ECU's cycle count is the sensor-sample index, so the axis equals summary.json's
  exactly; in real-time runs (vehicle pre-roll, ECU started first) it agrees to about a period. Samples from
  more than ``KEEP_BEFORE_BRAKING_S`` before braking (the ECU idling before the vehicle starts) are dropped.
  Nothing is logged until the origin is known; with no VehicleTruth within ``ORIGIN_WAIT_S`` of ECU time the
  raw ECU time is used (and said so).

Samples go to the recorder in batches spanning >= ``MIN_BATCH_S`` of ECU time (one ``send_columns`` per column).

Switching events: from EcuSwitchEvent frames when the ECU sends them (the switch's own cycle count, from, to
and Delta V as the controller computed it; rate-limited to one per 10 ms by the ECU, so they may come late but
are dated exactly). Otherwise from changes of EcuStatus.ActiveModel: the time is that of the first status
frame showing the new model (at most one status period late), Delta V is unknown (the EcuModelDebug values are
up to 50 ms old, useless at a switch), and two switches within one status period, or a switch back to the model
already active, are not seen.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections.abc import Callable
from typing import Any

import can

from ecu.comms import codec, dbc
from plant_hil.dashboard.batcher import MIN_BATCH_S, Batcher
from plant_hil.dashboard.ecu_clock import EcuClock

logger = logging.getLogger(__name__)

#: Name of the optional switching-event frame (sent by the ECU in the cycle of each switch).
SWITCH_EVENT_FRAME = "EcuSwitchEvent"
#: Frames the dashboard decodes (all of them are in dbc/abs.dbc).
BASE_FRAMES: tuple[str, ...] = ("WheelSpeed", "BrakeCmd", "EcuStatus", "EcuModelDebug", "EcuTiming", "VehicleTruth")
SYNC_WAIT_S = 0.5
#: Live mode: flush what is buffered when the bus has been quiet this long (wall time) [s].
IDLE_FLUSH_S = 0.3
#: VehicleTruth frames whose (ECU time - SimTime) median gives the braking-start origin.
ORIGIN_FRAMES = 5
#: Without VehicleTruth for this much buffered ECU time, plot raw ECU time [s].
ORIGIN_WAIT_S = 10.0
#: Samples older than this before braking started are not logged [s] (covers the vehicle's 50 ms pre-roll).
KEEP_BEFORE_BRAKING_S = 0.1
#: After SIGINT/SIGTERM, keep reading frames already on their way until the bus is quiet this long [s] ...
STOP_DRAIN_QUIET_S = 0.2
#: ... but at most this long [s].
STOP_DRAIN_MAX_S = 2.0
#: File next to the recording that holds the viewer URL (for `abs-hil run` to print).
VIEWER_URL_FILE = "dashboard_url.txt"
#: Niceness the live listener adds to itself: under CFS the ECU (nice 0) then wins the CPU whenever it wakes
#: on a busy machine, and the dashboard (~15 % of a core decoding ~2.4k frames/s with cantools) takes what is left.
DEFAULT_NICE = 10
#: Live listener's figures (frames, batches, time origin, its own CPU time), next to the recording.
STATS_FILE = "dashboard_stats.json"

_ECU_FRAME_TYPES = (codec.EcuStatus, codec.EcuModelDebug)


RX_DIAG_FRAME = "EcuRxDiag"
DIAG_RESPONSE_FRAME = "DiagResp"  # UDS responses (ISO-TP): the DTC panel, when the DBC has them


def listened_frames() -> tuple[str, ...]:
    """Frames the dashboard decodes: the base set, plus EcuSwitchEvent / EcuRxDiag when the DBC and codec have them."""
    extra = tuple(n for n in (SWITCH_EVENT_FRAME, RX_DIAG_FRAME)
                  if n in dbc.messages() and n in codec.frame_names())
    return BASE_FRAMES + extra


class BusListener:
    """Decodes contract frames into dashboard columns on the ECU's time; see the module docstring."""

    #: the ECU's command frame: one per cycle, first in the cycle, its alive counter steps the ECU clock
    COMMAND_FRAME: type = codec.BrakeCmd

    def __init__(self, sink: Any, *, wheel_radius_m: float, min_batch_s: float = MIN_BATCH_S,
                 log: Callable[[str], None] | None = None) -> None:
        self.frame_names = listened_frames()
        self.receiver = codec.Receiver(self.frame_names)
        self.clock = EcuClock(dbc.cycle_time_s("BrakeCmd"), 1 << dbc.message("EcuTiming").get_signal_by_name(
            "CycleCount").length)
        self.batcher = Batcher(sink, min_batch_s)
        self.wheel_radius_m = wheel_radius_m
        self._log = log or logger.warning
        self._pending: list[tuple[float, Any]] = []
        self._first_rx: float | None = None
        self._active: int | None = None
        self._origin_offsets: list[float] = []
        self.origin_s: float | None = None  # ECU time at which braking started
        self.origin_source = ""  # "VehicleTruth" | "ECU time (no VehicleTruth)"
        self.event_frames = 0  # EcuSwitchEvent frames seen: when > 0, status-change detection is off
        self.cpu_s: float | None = None  # live: the listener process's CPU time and wall time [s]
        self.wall_s: float | None = None
        self.frames = 0
        self.other_ids = 0  # frames of IDs the dashboard does not listen to
        self.rejected = 0
        self._handlers: dict[type, Callable[[Any, float], None]] = {
            codec.WheelSpeed: self._wheel_speed, codec.BrakeCmd: self._brake_cmd, codec.EcuStatus: self._status,
            codec.EcuModelDebug: self._model_debug, codec.EcuTiming: self._timing, codec.VehicleTruth: self._truth,
        }
        event_type = getattr(codec, SWITCH_EVENT_FRAME, None)
        if SWITCH_EVENT_FRAME in self.frame_names and event_type is not None:
            self._handlers[event_type] = self._switch_event
        if RX_DIAG_FRAME in self.frame_names:
            self._handlers[codec.EcuRxDiag] = self._rx_diag
        self.sink = sink
        self._dtc_sniffer = None  # DTC panel: ECU diagnostic responses read passively (dtc_sniffer)
        self._diag_resp_ids: frozenset[int] = frozenset()
        if DIAG_RESPONSE_FRAME in dbc.messages():
            from plant_hil.dashboard.dtc_sniffer import DtcSniffer

            self._dtc_sniffer = DtcSniffer()
            self._diag_resp_ids = frozenset(self._dtc_sniffer.resp_ids)

    # -- per frame ------------------------------------------------------------------------------------------------

    def handle(self, msg: can.Message) -> None:
        """Decode one received frame and buffer its values (flushes batches as they fill)."""
        if msg.arbitration_id in self._diag_resp_ids:
            self._diag_response(msg)
            return
        r = self.receiver.decode(msg)
        if r is codec.RejectReason.UNKNOWN_ID:
            self.other_ids += 1
            return
        if isinstance(r, codec.RejectReason):
            self.rejected += 1
            return
        self.frames += 1
        rx = float(msg.timestamp)
        if self._first_rx is None:
            self._first_rx = rx
        if self.clock.synced and not (self.clock.fallback and isinstance(r, codec.EcuTiming)):
            self._dispatch(r, rx)
        elif isinstance(r, codec.EcuTiming):
            self._sync(r, rx)
        else:
            self._pending.append((rx, r))
            if rx - self._first_rx > SYNC_WAIT_S:
                self._log(f"bus_listener: no EcuTiming frame within {SYNC_WAIT_S:g} s: plotting receive time "
                          "since the first frame until one arrives")
                self.clock.fall_back(self._first_rx)
                self._drain_pending()
        self._maybe_flush()

    def _diag_response(self, msg: can.Message) -> None:
        text = self._dtc_sniffer.feed(bytes(msg.data), msg.dlc, msg.arbitration_id)
        log = getattr(self.sink, "log_dtcs", None)
        if text is None or log is None:
            return
        t = self.clock.t(float(msg.timestamp)) if self.clock.synced else 0.0
        log(round(t - (self.origin_s or 0.0), 9), text)

    def _dispatch(self, r: Any, rx: float) -> None:
        self._handlers[type(r)](r, rx)

    def _sync(self, timing: codec.EcuTiming, rx: float) -> None:
        """First EcuTiming: place the frames received before it (at most a cycle's worth), then go on."""
        bcs = [r for _, r in self._pending if isinstance(r, self.COMMAND_FRAME)]
        cc = int(timing.cycle_count)
        if bcs:
            # The last BrakeCmd before EcuTiming is of the same cycle; earlier ones are counter steps back.
            m = self.clock.counter_modulus
            first = bcs[0].alive_counter
            back = (bcs[-1].alive_counter - first) % m
            rx0 = next(t for t, r in self._pending if isinstance(r, self.COMMAND_FRAME))
            # One cycle before the first BrakeCmd, which then steps onto cc - back.
            self.clock.preset(cc - back - 1, (first - 1) % m, rx0 - self.clock.period_s)
        else:
            self.clock.preset(cc, None, rx)
        self._drain_pending()
        self._dispatch(timing, rx)

    def _drain_pending(self) -> None:
        pending, self._pending = self._pending, []
        for rx, r in pending:
            self._dispatch(r, rx)

    def _maybe_flush(self) -> None:
        if self.origin_s is None:
            if self.batcher.span_s > ORIGIN_WAIT_S:
                self._set_origin(0.0, "ECU time (no VehicleTruth)")
                self._log(f"bus_listener: no VehicleTruth frame within {ORIGIN_WAIT_S:g} s of ECU time: the time "
                          "axis is the ECU's own time, not time since braking started")
            else:
                return
        if self.batcher.due():
            self.flush()

    def _set_origin(self, origin_s: float, source: str) -> None:
        self.origin_s = origin_s
        self.origin_source = source
        self.batcher.origin_s = origin_s
        self.batcher.keep_from_s = -KEEP_BEFORE_BRAKING_S if source == "VehicleTruth" else -math.inf

    def flush(self) -> None:
        """Log everything buffered (requires a known origin; :meth:`close` settles it)."""
        t_last = self.batcher.t_last
        if t_last is not None:
            self.batcher.add("dash", t_last, {"dash_rejected_frames": float(self.rejected)})
        self.batcher.flush()

    def close(self) -> None:
        """Flush everything still buffered (frames still waiting for EcuTiming use the fallback time base)."""
        if self._pending and self._first_rx is not None:
            self.clock.fall_back(self._first_rx)
            self._drain_pending()
        if self.origin_s is None:
            if self._origin_offsets:
                self._set_origin(self._median_origin(), "VehicleTruth")
            else:
                self._set_origin(0.0, "ECU time (no VehicleTruth)")
        if not self.batcher.empty:
            self.flush()

    def _median_origin(self) -> float:
        p = self.clock.period_s
        return round(statistics.median(self._origin_offsets) / p) * p

    # -- frame -> columns ---------------------------------------------------------------------------------------

    def _wheel_speed(self, r: codec.WheelSpeed, rx: float) -> None:
        self.batcher.add("WheelSpeed", self.clock.at(rx), {
            "wheel_speed_radps": r.wheel_speed_radps,
            "wheel_linear_speed_mps": r.wheel_speed_radps * self.wheel_radius_m,
            "vehicle_speed_mps": r.vehicle_speed_mps,
            "brake_demand_nm": r.brake_demand_nm,
            "flag_sensor_invalid": 0.0 if r.sensor_valid else 1.0,
        })

    def _brake_cmd(self, r: codec.BrakeCmd, rx: float) -> None:
        t = self.clock.on_brake_cmd(r.alive_counter, rx)
        self.batcher.add("BrakeCmd", t, {"torque_cmd_nm": r.brake_torque_cmd_nm,
                                         "abs_active": 1.0 if r.abs_active else 0.0})

    def _status(self, r: codec.EcuStatus, rx: float) -> None:
        t = self.clock.t(rx)
        flags = codec.FaultFlag(r.fault_flags)
        self.batcher.add("EcuStatus", t, {
            "slip": r.slip, "slip_target": r.slip_target, "mu_hat": r.mu_hat,
            "active_model": float(r.active_model), "ecu_mode": float(r.ecu_mode),
            "flag_sensor_timeout": float(bool(flags & codec.FaultFlag.SENSOR_TIMEOUT)),
            "flag_bad_frames": float(bool(flags & codec.FaultFlag.BAD_FRAMES)),
            "flag_overrun": float(bool(flags & codec.FaultFlag.OVERRUN)),
            "loop_overruns": float(r.loop_overruns), "rejected_frames": float(r.rejected_frames),
        })
        active = int(r.active_model)
        if self.event_frames == 0 and self._active is not None and active != self._active:
            # Delta V (eq. 42: V_2j - V_20 at the switch) is not on the bus without EcuSwitchEvent: the debug
            # frames' values are up to 50 ms old, and the V_j change fastest right when the ECU switches (tried:
            # even the sign came out wrong). So: unknown.
            self.batcher.add_switch(t, self._active, active, math.nan, exact=False)
        self._active = active

    def _switch_event(self, r: Any, rx: float) -> None:
        self.event_frames += 1
        self.batcher.add_switch(self.clock.t_of_cycle_count(r.cycle_count, rx), int(r.from_model),
                                int(r.to_model), float(r.delta_v), exact=True)
        self._active = int(r.to_model)

    def _model_debug(self, r: codec.EcuModelDebug, rx: float) -> None:
        i = int(r.model_index)
        v_col = "V_adaptive" if i == codec.ADAPTIVE_MODEL else f"V_model_{i}"
        self.batcher.add(f"EcuModelDebug/{i}", self.clock.t(rx), {v_col: r.v_est,
                                                                 f"theta_err_model_{i}": r.theta_err_est})

    def _timing(self, r: codec.EcuTiming, rx: float) -> None:
        t = self.clock.on_timing(r.cycle_count, r.period_max_us, rx)
        self.batcher.add("EcuTiming", t, {"wake_lateness_max_us": float(r.wake_lateness_max_us),
                                          "exec_time_max_us": float(r.exec_time_max_us),
                                          "period_max_us": float(r.period_max_us)})

    def _rx_diag(self, r: codec.EcuRxDiag, rx: float) -> None:
        """The ECU's rejected frames by cause (rolling counts), one series per cause."""
        self.batcher.add("EcuRxDiag", self.clock.t(rx), {f"rx_{name}": float(v) for name, v in r._asdict().items()})

    def _truth_time(self, rx: float, sim_time_s: float) -> float:
        """ECU time of a truth frame received at ``rx`` carrying the vehicle's ``sim_time_s``; its first
        ``ORIGIN_FRAMES`` set the origin (median of ECU time - SimTime)."""
        t = self.clock.at(rx) if self.clock.realtime else self.clock.t(rx)
        if self.origin_s is None and not self.clock.fallback:
            self._origin_offsets.append(t - sim_time_s)
            if len(self._origin_offsets) >= ORIGIN_FRAMES:
                self._set_origin(self._median_origin(), "VehicleTruth")
        return t

    def _truth(self, r: codec.VehicleTruth, rx: float) -> None:
        # Lockstep: the vehicle sends VehicleTruth of period k after the ECU's command of cycle k, so the cycle
        # is its exact ECU time (and origin = cycle - SimTime exactly). Real time: by timestamp.
        t = self._truth_time(rx, r.sim_time_s)
        self.batcher.add("VehicleTruth", t, {
            "vehicle_time_s": r.sim_time_s, "distance_m": r.stop_distance_m, "mu_true": r.mu_true,
            "slip_true": r.slip_true, "torque_applied_nm": r.torque_applied_nm,
            "fallback_active": 1.0 if r.fallback_active else 0.0,
        })

    def stats(self) -> str:
        """One line for the log: frames, rejects, batches, time base."""
        origin = "unknown" if self.origin_s is None else f"{self.origin_s:.3f} s of ECU time ({self.origin_source})"
        events = (f"{self.event_frames} EcuSwitchEvent frames" if self.event_frames
                  else "switches from EcuStatus.ActiveModel changes")
        cpu = "" if self.cpu_s is None else f", CPU {self.cpu_s:.2f} s over {self.wall_s:.2f} s"
        return (f"{self.frames} frames decoded, {self.rejected} rejected, {self.other_ids} other IDs, "
                f"{self.batcher.flushes} batches, braking started at {origin}, {events}, "
                f"{self.batcher.dropped_samples} samples before braking not logged{cpu}")
