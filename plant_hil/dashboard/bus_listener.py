"""Dashboard bus participant (DBC node ``DASH``): listen, decode with the bus contract, batch into Rerun.

Runs as its own process and only listens; nothing here is ever imported by the ECU (rerun would stall its loop).

    python -m plant_hil.dashboard.bus_listener --bus remote:ws://127.0.0.1:PORT/ --rrd runs/x/dashboard.rrd \
        --viewer serve
    python -m plant_hil.dashboard.bus_listener --from-log runs/x/bus.log        # replay: .blf, .asc, .log
    python -m plant_hil.dashboard.bus_listener --vehicle four_wheel ...          # the four-wheel rig's frames

(``abs-hil dashboard`` is the same with the project's CLI conventions.)  The decoding, its time axis and its
frames: :mod:`plant_hil.dashboard.frame_listener` (quarter car) and :mod:`plant_hil.dashboard.bus_listener4w`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can

from ecu.comms import dbc
from ecu.comms.can_fd import listener_open_kwargs, on_bus
from ecu.comms.socket_buffer import enlarge_receive_buffer
from ecu.log import configure_cli_logging
from plant_hil.can_logs import log_reader
from plant_hil.dashboard.batcher import MIN_BATCH_S
from plant_hil.dashboard.frame_listener import (  # noqa: F401 - re-exported: the listener's public names
    DEFAULT_NICE,
    DIAG_RESPONSE_FRAME,
    IDLE_FLUSH_S,
    KEEP_BEFORE_BRAKING_S,
    ORIGIN_FRAMES,
    STATS_FILE,
    STOP_DRAIN_MAX_S,
    STOP_DRAIN_QUIET_S,
    VIEWER_URL_FILE,
    BusListener,
    EcuClock,
    listened_frames,
)
from plant_hil.dashboard.recorder import DashboardRecorder

logger = logging.getLogger(__name__)



def _default_wheel_radius_m(vehicle: str = "quarter_car") -> float:
    if vehicle == "four_wheel":
        from plant_hil.vehicle.four_wheel_config import ChassisParams

        return ChassisParams().wheel_radius_m
    from plant_hil.vehicle.config import VehicleParams

    return VehicleParams().wheel_radius_m


VEHICLES = ("quarter_car", "four_wheel")


def _kind(vehicle: str) -> tuple[Callable[..., Any], type[BusListener], tuple[str, ...]]:
    """The recorder, the listener and the frames for the rig of ``vehicle``."""
    if vehicle == "four_wheel":
        from plant_hil.dashboard.bus_listener4w import FourWheelBusListener, FourWheelRecorder

        return FourWheelRecorder, FourWheelBusListener, FourWheelBusListener.FRAMES
    if vehicle != "quarter_car":
        raise ValueError(f"vehicle: one of {', '.join(VEHICLES)}, got {vehicle!r}")
    return DashboardRecorder, BusListener, listened_frames()


def replay_log(log_path: str | Path, rrd_path: str | Path | None = None, *, viewer: str | None = None,
               recording_id: str | None = None, wheel_radius_m: float | None = None,
               min_batch_s: float = MIN_BATCH_S, vehicle: str = "quarter_car") -> tuple[Path, BusListener]:
    """Replay a bus log (anything ``can.LogReader`` reads: .blf, .asc, .log, .mf4, ...) into a recording.

    Default recording path: the log's path with suffix ``.rrd``. As fast as the file reads (no pacing); the time
    axis comes from the frames. Returns (rrd path, listener with its frame counts).
    """
    log_path = Path(log_path)
    if not log_path.is_file():
        raise FileNotFoundError(f"bus log {log_path} not found")
    rrd = Path(rrd_path) if rrd_path is not None else log_path.with_suffix(".rrd")
    recorder, listener_type, _ = _kind(vehicle)
    with recorder("abs_hil_bus", recording_id or log_path.stem, rrd, viewer=viewer) as dash:
        listener = listener_type(dash, wheel_radius_m=wheel_radius_m or _default_wheel_radius_m(vehicle),
                                 min_batch_s=min_batch_s)
        with log_reader(log_path) as reader:
            for msg in reader:
                listener.handle(msg)
        listener.close()
    return rrd, listener


def listen(bus_spec: str | None, rrd_path: str | Path, *, viewer: str | None = None,
           recording_id: str | None = None, duration_s: float | None = None,
           wheel_radius_m: float | None = None, min_batch_s: float = MIN_BATCH_S,
           ready_file: Path | None = None, nice: int = DEFAULT_NICE, vehicle: str = "quarter_car") -> BusListener:
    """Listen on the live bus (``ecu.comms.bus.open_bus`` spec) until SIGINT/SIGTERM or ``duration_s``.

    The process lowers its own priority by ``nice`` first (see ``DEFAULT_NICE``); the viewer subprocesses it
    starts inherit it.

    The viewer (if any) is up before ``ready_file`` is written, so a runner that waits for it loses no data;
    its URL is also written to ``VIEWER_URL_FILE`` next to the recording. On stop, frames still on their way are
    read (bounded by ``STOP_DRAIN_MAX_S``) before the recording is closed.
    """
    from ecu.comms import bus as ecu_bus

    stop = {"now": False}

    def _stop(*_: object) -> None:
        stop["now"] = True

    recorder, listener_type, frames = _kind(vehicle)
    rrd_path = Path(rrd_path)
    url_file = rrd_path.parent / VIEWER_URL_FILE
    url_file.unlink(missing_ok=True)
    rid = recording_id or time.strftime("bus_%Y%m%d_%H%M%S")
    if nice > 0:
        os.nice(nice)
    cpu0, wall0 = time.process_time(), time.monotonic()
    # Bus first (a wrong spec fails before anything is started or written); frames queue until we read them.
    # the ECU's physical responses, Classical and (where the DBC has it) CAN FD: the DTC panel reads either
    diag = tuple(dict.fromkeys((DIAG_RESPONSE_FRAME, on_bus(DIAG_RESPONSE_FRAME, True)))) if (
        DIAG_RESPONSE_FRAME in dbc.messages()) else ()
    bus = ecu_bus.open_bus(bus_spec, can_filters=dbc.can_filters(*frames, *diag),
                           **listener_open_kwargs(ecu_bus.resolve_bus_spec(bus_spec).interface))
    enlarge_receive_buffer(bus)  # SocketCAN: the backlog while the viewer draws stays in the kernel
    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with recorder("abs_hil_bus", rid, rrd_path, viewer=viewer) as dash:
            if dash.viewer_url:
                url_file.write_text(dash.viewer_url + "\n")
            if ready_file is not None:
                Path(ready_file).write_text("ready")
            listener = listener_type(dash, wheel_radius_m=wheel_radius_m or _default_wheel_radius_m(vehicle),
                                     min_batch_s=min_batch_s)
            deadline = None if duration_s is None else time.monotonic() + duration_s
            last_rx = time.monotonic()
            while not stop["now"] and (deadline is None or time.monotonic() < deadline):
                msg = bus.recv(timeout=0.05)
                now = time.monotonic()
                if msg is not None:
                    listener.handle(msg)
                    last_rx = now
                elif (now - last_rx > IDLE_FLUSH_S and not listener.batcher.empty
                      and listener.origin_s is not None):
                    listener.flush()  # quiet bus: show what we have
            # Frames already sent when we were told to stop belong to the run: read them (bounded).
            drain_end = time.monotonic() + STOP_DRAIN_MAX_S
            while time.monotonic() < drain_end:
                msg = bus.recv(timeout=STOP_DRAIN_QUIET_S)
                if msg is None:
                    break
                listener.handle(msg)
            listener.close()
    finally:
        bus.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    listener.cpu_s, listener.wall_s = time.process_time() - cpu0, time.monotonic() - wall0
    (rrd_path.parent / STATS_FILE).write_text(json.dumps({
        "frames": listener.frames, "rejected": listener.rejected, "batches": listener.batcher.flushes,
        "origin_s": listener.origin_s, "origin_source": listener.origin_source,
        "switch_event_frames": listener.event_frames, "cpu_s": round(listener.cpu_s, 3),
        "wall_s": round(listener.wall_s, 3), "cpu_fraction": round(listener.cpu_s / max(listener.wall_s, 1e-9), 4),
        "niceness": os.getpriority(os.PRIO_PROCESS, 0),
    }, indent=2))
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
    p.add_argument("--nice", type=int, default=DEFAULT_NICE, help=f"live: lower own priority (default {DEFAULT_NICE})")
    p.add_argument("--vehicle", choices=VEHICLES, default=VEHICLES[0],
                   help="the rig on the bus: the quarter car's frames, or the four-wheel rig's (default quarter_car)")
    a = p.parse_args(argv)
    configure_cli_logging()
    viewer = None if a.viewer == "none" else a.viewer
    if a.from_log is not None:
        rrd, lst = replay_log(a.from_log, a.rrd, viewer=viewer, recording_id=a.recording_id,
                              wheel_radius_m=a.wheel_radius_m, min_batch_s=a.batch_s, vehicle=a.vehicle)
    else:
        rrd = a.rrd or Path("dashboard_bus.rrd")
        try:
            lst = listen(a.bus, rrd, viewer=viewer, recording_id=a.recording_id, duration_s=a.duration,
                         wheel_radius_m=a.wheel_radius_m, min_batch_s=a.batch_s, ready_file=a.ready_file,
                         nice=a.nice, vehicle=a.vehicle)
        except (can.CanError, OSError, ConnectionError) as exc:  # the recording so far is saved by listen()
            logger.error(f"bus_listener: error: bus lost: {exc} (recording so far -> {rrd})")
            return 3
    logger.info(f"bus_listener: {lst.stats()} -> {rrd}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
