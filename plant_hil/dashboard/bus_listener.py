"""Dashboard bus participant (DBC node ``DASH``): listen, decode with the bus contract, batch into Rerun.

Runs as its own process and only listens; nothing here is ever imported by the ECU (rerun would stall its loop).

    python -m plant_hil.dashboard.bus_listener --bus remote:ws://127.0.0.1:PORT/ --rrd runs/x/dashboard_bus.rrd \
        --viewer serve
    python -m plant_hil.dashboard.bus_listener --from-log runs/x/bus.blf        # replay: .blf, .asc, .log

Frames (``dbc/abs.dbc``, decoded by ``ecu.comms.codec``): EcuStatus, EcuModelDebug, EcuTiming, PlantTruth,
BrakeCmd, and WheelSpeed (the wheel/vehicle speed plot). Time axis: the ECU's time. Each EcuTiming frame carries
the ECU's cycle count (13 bits, wraps every 8.192 s at 1 ms); unwrapped and multiplied by the control period (the
BrakeCmd cycle time of the DBC) it is the ECU time of that frame. Every other frame gets its receive timestamp plus
the receive-to-ECU offset of the latest EcuTiming frame. Frames seen before the first EcuTiming wait for it (at
most ``SYNC_WAIT_S`` of receive time; then receive time since the first frame is used, and said so).

Samples go to the recorder in batches spanning >= ``MIN_BATCH_S`` of ECU time (one ``send_columns`` per column).
Switching events are detected from EcuStatus.ActiveModel changes; ΔV = V̂_to - V̂_from from the latest
EcuModelDebug values (each model refreshes every 50 ms), NaN while a model has not been reported yet.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import can
import numpy as np

from ecu.comms import codec, dbc
from plant_hil.dashboard.recorder import DashboardRecorder

#: Frames the dashboard decodes (all of them are in dbc/abs.dbc).
LISTENED_FRAMES: tuple[str, ...] = ("WheelSpeed", "BrakeCmd", "EcuStatus", "EcuModelDebug", "EcuTiming",
                                    "PlantTruth")
#: Minimum ECU-time span of one batch handed to the recorder [s] (FACTS.md: >= 100 ms batches).
MIN_BATCH_S = 0.1
#: How long (receive time) frames wait for the first EcuTiming before falling back to receive time [s].
SYNC_WAIT_S = 0.5
#: Live mode: flush what is buffered when the bus has been quiet this long (wall time) [s].
IDLE_FLUSH_S = 0.3


class EcuClock:
    """ECU time from EcuTiming.CycleCount (unwrapped) times the control period; see the module docstring."""

    def __init__(self, period_s: float, modulus: int) -> None:
        self.period_s = period_s
        self.modulus = modulus
        self.cycles: int | None = None  # unwrapped cycle count of the last EcuTiming frame
        self._last_cc = 0
        self._last_rx = 0.0
        # Reference pair (receive time, ECU time) of the latest EcuTiming frame. Kept as a pair, not an offset:
        # t_ref + (rx - rx_ref) is exact for nearby receive times (~1.7e9 s epoch floats), rx + offset is not.
        self._rx_ref: float | None = None
        self._t_ref = 0.0
        self.fallback = False

    @property
    def synced(self) -> bool:
        return self._rx_ref is not None

    def on_timing(self, cycle_count: int, rx_s: float) -> float:
        """ECU time [s] of an EcuTiming frame received at ``rx_s``; makes it the reference for other frames."""
        if self.cycles is None or self.fallback:
            # The first count is taken as is: a listener started after the first wrap (8.192 s) sees the run's
            # time modulo 8.192 s. Receive time is used to count the wraps of later gaps.
            self.cycles = int(cycle_count)
            self.fallback = False
        else:
            delta = (int(cycle_count) - self._last_cc) % self.modulus
            expected = (rx_s - self._last_rx) / self.period_s
            wraps = max(0, round((expected - delta) / self.modulus))
            self.cycles += delta + wraps * self.modulus
        self._last_cc, self._last_rx = int(cycle_count), rx_s
        t = self.cycles * self.period_s
        self._rx_ref, self._t_ref = rx_s, t
        return t

    def at(self, rx_s: float) -> float:
        """ECU time [s] of a frame received at ``rx_s`` (requires ``synced``)."""
        # Rounded to 1 us: epoch-based float timestamps resolve ~0.24 us, receive jitter is far larger anyway.
        return round(self._t_ref + (rx_s - self._rx_ref), 6)  # type: ignore[operator]

    def fall_back(self, first_rx_s: float) -> None:
        """No EcuTiming: use receive time since the first frame (replaced as soon as EcuTiming shows up)."""
        self._rx_ref, self._t_ref = first_rx_s, 0.0
        self.fallback = True


class Batcher:
    """Column buffers per frame group, handed to the recorder when they span >= ``min_batch_s`` of ECU time."""

    def __init__(self, sink: Any, min_batch_s: float = MIN_BATCH_S) -> None:
        if min_batch_s < MIN_BATCH_S:
            raise ValueError(f"min_batch_s={min_batch_s}: batches must span >= {MIN_BATCH_S} s (FACTS.md)")
        self.sink = sink  # DashboardRecorder-like: log_columns(time_s, columns), log_switches(events)
        self.min_batch_s = min_batch_s
        self._groups: dict[str, tuple[list[float], dict[str, list[float]]]] = {}
        self._switches: list[tuple[float, int, int, float]] = []
        self._t_first: float | None = None
        self._t_last: float | None = None
        self.flushes = 0

    def add(self, group: str, t: float, values: dict[str, float]) -> None:
        ts, cols = self._groups.get(group) or self._groups.setdefault(group, ([], {k: [] for k in values}))
        ts.append(t)
        for k, v in values.items():
            cols[k].append(v)
        self._span(t)

    def add_switch(self, t: float, from_idx: int, to_idx: int, delta_v: float) -> None:
        self._switches.append((t, from_idx, to_idx, delta_v))
        self._span(t)

    def _span(self, t: float) -> None:
        if self._t_first is None or t < self._t_first:
            self._t_first = t
        if self._t_last is None or t > self._t_last:
            self._t_last = t

    def due(self) -> bool:
        return self._t_first is not None and self._t_last - self._t_first >= self.min_batch_s  # type: ignore

    def flush(self) -> None:
        """Hand every buffered sample to the sink now."""
        for ts, cols in self._groups.values():
            if ts:
                self.sink.log_columns(np.array(ts), {k: np.array(v, dtype=np.float64) for k, v in cols.items()})
                ts.clear()
                for v in cols.values():
                    v.clear()
        if self._switches:
            self.sink.log_switches(self._switches)
            self._switches = []
        if self._t_first is not None:
            self.flushes += 1
        self._t_first = self._t_last = None


class BusListener:
    """Decodes contract frames into dashboard columns on the ECU's time; see the module docstring."""

    def __init__(self, sink: Any, *, wheel_radius_m: float, min_batch_s: float = MIN_BATCH_S,
                 log: Callable[[str], None] | None = None) -> None:
        self.receiver = codec.Receiver(LISTENED_FRAMES)
        self.clock = EcuClock(dbc.cycle_time_s("BrakeCmd"), 1 << dbc.message("EcuTiming").get_signal_by_name(
            "CycleCount").length)
        self.batcher = Batcher(sink, min_batch_s)
        self.wheel_radius_m = wheel_radius_m
        self._log = log or (lambda s: print(s, file=sys.stderr))
        self._pending: list[tuple[float, Any]] = []
        self._first_rx: float | None = None
        self._active: int | None = None
        self._v_latest: dict[int, float] = {}
        self.frames = 0
        self.other_ids = 0  # frames of IDs the dashboard does not listen to
        self.rejected = 0
        self._handlers = {
            codec.WheelSpeed: self._wheel_speed, codec.BrakeCmd: self._brake_cmd, codec.EcuStatus: self._status,
            codec.EcuModelDebug: self._model_debug, codec.EcuTiming: self._timing, codec.PlantTruth: self._truth,
        }

    # -- per frame ------------------------------------------------------------------------------------------------

    def handle(self, msg: can.Message) -> None:
        """Decode one received frame and buffer its values (flushes batches as they fill)."""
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
        if isinstance(r, codec.EcuTiming):
            t = self.clock.on_timing(r.cycle_count, rx)
            self._timing(t, r)
            if self._pending:
                self._drain_pending()
        elif self.clock.synced:
            self._handlers[type(r)](self.clock.at(rx), r)
        else:
            self._pending.append((rx, r))
            if rx - self._first_rx > SYNC_WAIT_S:
                self._log(f"bus_listener: no EcuTiming frame within {SYNC_WAIT_S:g} s: plotting receive time "
                          "since the first frame until one arrives")
                self.clock.fall_back(self._first_rx)
                self._drain_pending()
        if self.batcher.due():
            self.flush()

    def _drain_pending(self) -> None:
        pending, self._pending = self._pending, []
        for rx, r in pending:
            self._handlers[type(r)](self.clock.at(rx), r)

    def flush(self) -> None:
        self.batcher.add("dash", self._last_t(), {"dash_rejected_frames": float(self.rejected)})
        self.batcher.flush()

    def _last_t(self) -> float:
        return self.batcher._t_last if self.batcher._t_last is not None else 0.0

    def close(self) -> None:
        """Flush everything still buffered (frames still waiting for EcuTiming use the fallback time base)."""
        if self._pending and self._first_rx is not None:
            self.clock.fall_back(self._first_rx)
            self._drain_pending()
        if self.batcher._t_first is not None:
            self.flush()

    # -- frame -> columns ---------------------------------------------------------------------------------------

    def _wheel_speed(self, t: float, r: codec.WheelSpeed) -> None:
        self.batcher.add("WheelSpeed", t, {
            "wheel_speed_radps": r.wheel_speed_radps,
            "wheel_linear_speed_mps": r.wheel_speed_radps * self.wheel_radius_m,
            "vehicle_speed_mps": r.vehicle_speed_mps,
            "brake_demand_nm": r.brake_demand_nm,
            "flag_sensor_invalid": 0.0 if r.sensor_valid else 1.0,
        })

    def _brake_cmd(self, t: float, r: codec.BrakeCmd) -> None:
        self.batcher.add("BrakeCmd", t, {"torque_cmd_nm": r.brake_torque_cmd_nm,
                                         "abs_active": 1.0 if r.abs_active else 0.0})

    def _status(self, t: float, r: codec.EcuStatus) -> None:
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
        if self._active is not None and active != self._active:
            dv = self._v_latest.get(active, math.nan) - self._v_latest.get(self._active, math.nan)
            self.batcher.add_switch(t, self._active, active, dv)
        self._active = active

    def _model_debug(self, t: float, r: codec.EcuModelDebug) -> None:
        i = int(r.model_index)
        self._v_latest[i] = float(r.v_est)
        v_col = "V_adaptive" if i == codec.ADAPTIVE_MODEL else f"V_model_{i}"
        self.batcher.add(f"EcuModelDebug/{i}", t, {v_col: r.v_est, f"theta_err_model_{i}": r.theta_err_est})

    def _timing(self, t: float, r: codec.EcuTiming) -> None:
        self.batcher.add("EcuTiming", t, {"wake_lateness_max_us": float(r.wake_lateness_max_us),
                                          "exec_time_max_us": float(r.exec_time_max_us),
                                          "period_max_us": float(r.period_max_us)})

    def _truth(self, t: float, r: codec.PlantTruth) -> None:
        self.batcher.add("PlantTruth", t, {
            "plant_time_s": r.sim_time_s, "distance_m": r.stop_distance_m, "mu_true": r.mu_true,
            "slip_true": r.slip_true, "torque_applied_nm": r.torque_applied_nm,
            "fallback_active": 1.0 if r.fallback_active else 0.0,
        })


# ---------------------------------------------------------------------------------------------------------------


def _default_wheel_radius_m() -> float:
    from plant_hil.config import VehicleParams

    return VehicleParams().wheel_radius_m


def replay_log(log_path: str | Path, rrd_path: str | Path | None = None, *, viewer: str | None = None,
               recording_id: str | None = None, wheel_radius_m: float | None = None,
               min_batch_s: float = MIN_BATCH_S) -> tuple[Path, BusListener]:
    """Replay a bus log (anything ``can.LogReader`` reads: .blf, .asc, .log, ...) into a recording.

    Default recording path: the log's path with suffix ``.rrd``. As fast as the file reads (no pacing); the time
    axis comes from the frames. Returns (rrd path, listener with its frame counts).
    """
    log_path = Path(log_path)
    if not log_path.is_file():
        raise FileNotFoundError(f"bus log {log_path} not found")
    rrd = Path(rrd_path) if rrd_path is not None else log_path.with_suffix(".rrd")
    with DashboardRecorder("abs_hil_bus", recording_id or log_path.stem, rrd, viewer=viewer) as dash:
        listener = BusListener(dash, wheel_radius_m=wheel_radius_m or _default_wheel_radius_m(),
                               min_batch_s=min_batch_s)
        with can.LogReader(str(log_path)) as reader:
            for msg in reader:
                listener.handle(msg)
        listener.close()
    return rrd, listener


def listen(bus_spec: str | None, rrd_path: str | Path, *, viewer: str | None = None,
           recording_id: str | None = None, duration_s: float | None = None,
           wheel_radius_m: float | None = None, min_batch_s: float = MIN_BATCH_S,
           ready_file: Path | None = None) -> BusListener:
    """Listen on the live bus (``ecu.comms.bus.open_bus`` spec) until SIGINT/SIGTERM or ``duration_s``."""
    from ecu.comms import bus as ecu_bus

    stop = {"now": False}

    def _stop(*_: object) -> None:
        stop["now"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    bus = ecu_bus.open_bus(bus_spec, can_filters=dbc.can_filters(*LISTENED_FRAMES))
    if ready_file is not None:
        Path(ready_file).write_text("ready")
    rid = recording_id or time.strftime("bus_%Y%m%d_%H%M%S")
    try:
        with DashboardRecorder("abs_hil_bus", rid, rrd_path, viewer=viewer) as dash:
            listener = BusListener(dash, wheel_radius_m=wheel_radius_m or _default_wheel_radius_m(),
                                   min_batch_s=min_batch_s)
            deadline = None if duration_s is None else time.monotonic() + duration_s
            last_rx = time.monotonic()
            while not stop["now"] and (deadline is None or time.monotonic() < deadline):
                msg = bus.recv(timeout=0.05)
                now = time.monotonic()
                if msg is not None:
                    listener.handle(msg)
                    last_rx = now
                elif now - last_rx > IDLE_FLUSH_S and listener.batcher._t_first is not None:
                    listener.flush()  # quiet bus: show what we have
            listener.close()
    finally:
        bus.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    return listener


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant_hil.dashboard.bus_listener",
                                description="Dashboard bus listener: decode the ABS bus into a Rerun recording.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--bus", default=None, help="bus spec for ecu.comms.bus.open_bus (default: its auto choice)")
    src.add_argument("--from-log", type=Path, metavar="RUN.blf|.asc|.log", help="replay a bus log instead")
    p.add_argument("--rrd", type=Path, default=None, help="recording path (default: LOG.rrd, or ./dashboard_bus.rrd)")
    p.add_argument("--viewer", default="none", help="none | serve | spawn | rerun+http://127.0.0.1:PORT/proxy")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="live: stop after S seconds")
    p.add_argument("--recording-id", default=None)
    p.add_argument("--wheel-radius-m", type=float, default=None, help="for wheel linear speed (default: rig's)")
    p.add_argument("--batch-s", type=float, default=MIN_BATCH_S, help=f"ECU-time span of a batch (>= {MIN_BATCH_S})")
    p.add_argument("--ready-file", type=Path, default=None, help="live: touched once the bus is open")
    a = p.parse_args(argv)
    viewer = None if a.viewer == "none" else a.viewer
    if a.from_log is not None:
        rrd, lst = replay_log(a.from_log, a.rrd, viewer=viewer, recording_id=a.recording_id,
                              wheel_radius_m=a.wheel_radius_m, min_batch_s=a.batch_s)
    else:
        rrd = a.rrd or Path("dashboard_bus.rrd")
        lst = listen(a.bus, rrd, viewer=viewer, recording_id=a.recording_id, duration_s=a.duration,
                     wheel_radius_m=a.wheel_radius_m, min_batch_s=a.batch_s, ready_file=a.ready_file)
    print(f"bus_listener: {lst.frames} frames decoded, {lst.rejected} rejected, {lst.other_ids} other IDs, "
          f"{lst.batcher.flushes} batches -> {rrd}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
