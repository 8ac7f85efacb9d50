"""`abs-ecu` / `python -m ecu`: the ABS ECU as a process on the CAN bus.

Reads WheelSpeed, writes BrakeCmd (+ status, model debug, timing), in real time at a fixed rate or in lockstep
with the vehicle. ``--vehicle four_wheel``: the four-channel ECU (ecu.app4w) instead, on the four-wheel rig's
frames (WheelSpeedFront/Rear, Inertial in; BrakePressureCmd, AbsWheelSpeeds, AbsVehicleState, AbsWheelStatus
out), its calibration from the ``[abs]`` table of --config. On stop (SIGTERM/SIGINT, duration, idle) it writes its measurement to --out:
ecu_trace.csv (one row per sensor sample), ecu_report.json (counters, switching events, RT options granted,
loop counts), ecu_loop.npz (per-cycle lateness / execution / period, ns; real time only). While it runs,
ecu_trace.stream holds the same trace as it is recorded (a memory-mapped file: after kill -9 it is readable up to
the last cycle, ``ecu.measurement.read_stream``).
Exit codes: 0 stopped normally, 2 bad arguments or configuration, 3 bus lost.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ecu import lean_can  # noqa: F401 - first: python-can without asammdf (its doc: ~0.5 s a start)
from ecu.app import EcuApplication
from ecu.cli_errors import ENV_DEBUG, run_guarded
from ecu.comms import dbc
from ecu.comms.bus import open_bus, resolve_bus_spec, shutdown_quietly
from ecu.comms.can_fd import CanConfig, fd_open_kwargs
from ecu.log import configure_cli_logging
from ecu.process_files import load_configs, write_ecu_outputs
from ecu.process_guard import StopFlag, die_with_parent
from ecu.rt.rt_options import CPU_LATENCY_HELP
from ecu.runtime import EcuApp, run_lockstep, run_realtime
from ecu.typed_config import ConfigError, from_mapping, load_toml

logger = logging.getLogger(__name__)

if TYPE_CHECKING:
    from ecu.diag.config import DiagConfig
    from ecu.diag.node import DiagNode
    from ecu.rt.sensor_sync import SyncConfig
    from ecu.xcp.config import XcpConfig

#: Rig configurations the ECU serves (the DBC's RigVehicle values, as the scenario files name them).
VEHICLES = ("quarter_car", "four_wheel")

#: The ECU's trace as it is recorded (a memory-mapped file, readable after kill -9).
STREAM_NAME = "ecu_trace.stream"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="abs-ecu", description="ABS ECU process on the CAN bus")
    p.add_argument("--bus", default=None,
                   help="unixdgram[:NAME] | socketcan[:vcan0] | remote[:URL] | virtual[:NAME] | any python-can "
                        "interface:channel (default: $CAN_INTERFACE/$CAN_CHANNEL, then python-can's config file, then "
                        "socketcan:vcan0 if present, else unixdgram:abs; ecu.comms.bus)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--controller", choices=("acs", "acm"), default="acm")
    p.add_argument("--vehicle", choices=VEHICLES, default=VEHICLES[0],
                   help="the rig the ECU is on: 'quarter_car' (the paper's single wheel, told the vehicle speed) or "
                        "'four_wheel' (four channels, the reference speed estimated from the wheels)")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML with [controller] (e.g. a scenario file) and optional [safety]")
    p.add_argument("--out", type=Path, default=None, help="folder for ecu_trace.csv / ecu_report.json")
    p.add_argument("--duration-s", type=float, default=120.0, help="upper bound on the run (s)")
    p.add_argument("--idle-timeout-s", type=float, default=30.0, help="lockstep: stop after this long without frames")
    p.add_argument("--loop", choices=("sleep", "precise"), default="sleep", help="real-time wait strategy")
    p.add_argument("--precise-margin-us", type=float, default=100.0)
    p.add_argument("--sync", choices=("sensor", "free"), default=None,
                   help="real time: 'sensor' = cycle phase-locked to and released by the WheelSpeed frame, with its "
                        "own deadline (default, ecu.rt.sensor_sync); 'free' = free-running fixed-rate loop. "
                        "Default: [schedule] mode in --config, else sensor")
    p.add_argument("--rt", action="store_true",
                   help="try SCHED_FIFO, CPU affinity, mlockall, gc freeze and a CPU latency request")
    p.add_argument("--cpu", type=int, default=None, help="CPU to pin to with --rt (default: the last one)")
    p.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority with --rt")
    p.add_argument("--cpu-latency-us", type=int, default=0, help=CPU_LATENCY_HELP)
    p.add_argument("--ready-file", type=Path, default=None, help="touched once the bus is open")
    p.add_argument("--nvm", type=Path, default=None,
                   help="folder of the ECU's non-volatile memory (DTC memory, calibration, security counter); "
                        "kept across restarts. Default: RAM only")
    p.add_argument("--diag-secret", type=Path, default=None,
                   help="SecurityAccess secret file (0600; created if missing). Default: $ABS_DIAG_SECRET_FILE, "
                        "else ~/.config/abs-hil/diag_secret")
    p.add_argument("--no-diag", action="store_true", help="no UDS server (and no XCP slave) on the bus")
    p.add_argument("--debug", action="store_true",
                   help=f"on an error, the traceback instead of one line (also {ENV_DEBUG}=1)")
    return p


def load_diag_config(path: Path | None) -> DiagConfig:
    from ecu.diag.config import DiagConfig

    if path is None:
        return DiagConfig()
    return from_mapping(DiagConfig, load_toml(path).get("diag", {}), source=f"{path} [diag]")


def build_diag_node(args: argparse.Namespace, diag_cfg: DiagConfig,
                    xcp_cfg: XcpConfig | None = None) -> DiagNode | None:
    """The UDS server (and the XCP slave, ``xcp_cfg``) of this ECU process (ecu.diag), or None with --no-diag."""
    if args.no_diag:
        return None
    from ecu.diag.node import DiagNode
    from ecu.diag.nvm import NvmStore
    from ecu.diag.security import load_secret

    secret = load_secret(args.diag_secret, create=True)
    # background: DTC and calibration writes leave the real-time cycle (ecu.diag.nvm)
    return DiagNode(nvm=NvmStore(args.nvm, fsync=diag_cfg.nvm_fsync, background=True), secret=secret,
                    config=diag_cfg, xcp=xcp_cfg, can_fd=bool(getattr(args, "can_fd", False)))


def load_can_config(path: Path | None) -> CanConfig:
    """The frame formats of the bus (``[can]`` in the config file, ``ecu.comms.can_fd.CanConfig``)."""
    if path is None:
        return CanConfig()
    return from_mapping(CanConfig, load_toml(path).get("can", {}), source=f"{path} [can]")


def load_xcp_config(path: Path | None) -> XcpConfig:
    """The XCP slave's settings (``[xcp]`` in the config file, ``ecu.xcp.config.XcpConfig``)."""
    from ecu.xcp.config import XcpConfig

    if path is None:
        return XcpConfig()
    return from_mapping(XcpConfig, load_toml(path).get("xcp", {}), source=f"{path} [xcp]")


def load_sync_config(path: Path | None, mode: str | None = None) -> SyncConfig:
    """The real-time schedule (``[schedule]`` in the config file, ``ecu.rt.sensor_sync.SyncConfig``); ``mode``
    (the --sync flag) overrides the file's."""
    import dataclasses

    from ecu.rt.sensor_sync import SyncConfig

    cfg = SyncConfig() if path is None else from_mapping(SyncConfig, load_toml(path).get("schedule", {}),
                                                          source=f"{path} [schedule]")
    return cfg if mode is None else dataclasses.replace(cfg, mode=mode)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_cli_logging()
    # an error a user can cause (a bad $ABS_DBC, an unwritable --out): one line and exit 2 / 1 (ecu.cli_errors)
    return run_guarded("abs-ecu", lambda: _main(args), debug=args.debug)


def _main(args: argparse.Namespace) -> int:
    die_with_parent()
    stop = StopFlag()
    try:
        ctrl_cfg, safety = load_configs(args.config)
        diag_cfg = load_diag_config(args.config)
        xcp_cfg = load_xcp_config(args.config)
        sync_cfg = load_sync_config(args.config, args.sync)
        args.can_fd = load_can_config(args.config).fd
    except ConfigError as exc:
        print(f"abs-ecu: error: {exc}", file=sys.stderr)
        return 2
    capacity = int(args.duration_s / ctrl_cfg.period_s) + 16 if args.out else 0
    stream = None
    if args.out:  # the trace goes to disk as it is recorded: what survives kill -9 (ecu.measurement.read_stream)
        args.out.mkdir(parents=True, exist_ok=True)
        stream = args.out / STREAM_NAME
    try:
        app: EcuApp = (EcuApplication(ctrl_cfg, args.controller, safety, trace_capacity=capacity, trace_stream=stream)
                       if args.vehicle == "quarter_car" else
                       _four_wheel_app(args, capacity))
    except ConfigError as exc:
        print(f"abs-ecu: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the trace stream's file: no room, no permission
        print(f"abs-ecu: error: trace stream {stream}: {exc}", file=sys.stderr)
        return 2
    try:
        node = build_diag_node(args, diag_cfg, xcp_cfg)
    except Exception as exc:  # SecretError, DescriptionError, OSError on the NVM folder: the message says what
        print(f"abs-ecu: error: diagnostics: {exc}", file=sys.stderr)
        return 2
    try:
        return _serve(args, app, node, sync_cfg, stop)
    finally:  # every exit (bus not found, RT options refused, ...): what the NVM writer was handed is written
        if node is not None:
            node.nvm.close()


#: The four-channel ECU's application class (None: ecu.app4w.FourWheelEcuApplication); another build's process
#: (plant_hil.testing.ecu_build_main) sets it, as it sets ``EcuApplication`` for the quarter car's.
FourWheelBuild: type | None = None


def _four_wheel_app(args: argparse.Namespace, capacity: int) -> EcuApp:
    """The four-channel ECU, its calibration from the ``[abs]`` table of --config (ConfigError names the file)."""
    from ecu.build4w import four_wheel_ecu

    if FourWheelBuild is None:
        return four_wheel_ecu(args.config, args.controller, trace_capacity=capacity)
    return four_wheel_ecu(args.config, args.controller, trace_capacity=capacity, build=FourWheelBuild)


def _serve(args: argparse.Namespace, app: EcuApp, node: DiagNode | None, sync_cfg: SyncConfig,
           stop: StopFlag) -> int:
    """The ECU process after its configuration: diagnostics attached, RT options, bus, loop, outputs."""
    if node is not None:
        app.attach_diagnostics(node)
        daq = node.xcp.daq if node.xcp is not None else None
        if daq is not None:  # this process's frames go to a python-can bus only, which copies them in send
            daq.reuse_frames = True
    rt_report = None
    if args.rt:
        import os

        from ecu.rt.rt_options import apply_rt_options

        cpu = args.cpu if args.cpu is not None else (os.cpu_count() or 1) - 1
        rt_report = apply_rt_options(cpu=cpu, fifo_priority=args.priority, lock_memory=True, freeze_gc=True,
                                     cpu_latency_us=args.cpu_latency_us if args.cpu_latency_us >= 0 else None)
    sensors: tuple[str, ...] = getattr(app, "rx_frames", ("WheelSpeed",))
    frames = sensors if node is None else (*sensors, *node.rx_frames)
    if args.mode == "lockstep":
        frames += ("LockstepTick",)  # the vehicle's end-of-period marker: one cycle per tick
    filters = dbc.can_filters(*frames)  # a bad $ABS_DBC is bad input (exit 2), not a bus that failed
    fd_kwargs: dict[str, Any] = {}
    if args.can_fd:
        try:
            spec = resolve_bus_spec(args.bus)
            fd_kwargs = fd_open_kwargs(spec.interface, spec.channel, True)
        except ValueError as exc:  # FdBusError: [can] fd on a bus that cannot carry FD frames; a bad bus spec
            print(f"abs-ecu: error: {exc}", file=sys.stderr)
            return 2
    try:
        bus = open_bus(args.bus, can_filters=filters, **fd_kwargs)
    except Exception as exc:  # BusUnavailableError and friends: the message says what to do
        logger.error(f"abs-ecu: error: cannot open bus: {exc}")
        return 3
    if args.ready_file:
        args.ready_file.write_text(str(time.time()))
    t0 = time.monotonic()
    try:
        if args.mode == "lockstep":
            outcome = run_lockstep(app, bus, stop=stop, idle_timeout_s=args.idle_timeout_s)
        else:
            outcome = run_realtime(app, bus, duration_s=args.duration_s, stop=stop, mode=args.loop,
                                   precise_margin_s=args.precise_margin_us * 1e-6, sync=sync_cfg)
    finally:
        stats = getattr(bus, "stats", None)  # the unixdgram bus's own frame and drop counts
        bus_stats = stats() if callable(stats) else None
        shutdown_quietly(bus)
        if node is not None and not node.nvm.close():  # before the report: its NVM counts are then final
            logger.warning("abs-ecu: NVM writer did not finish within 5 s: the last DTC/calibration write may be lost")
    wall = time.monotonic() - t0
    if args.out:
        write_ecu_outputs(args.out, app, outcome, mode=args.mode, bus=str(args.bus), wall_s=wall,
                          rt_report=rt_report, bus_stats=bus_stats,
                          loop_config={"wait": args.loop, "precise_margin_us": args.precise_margin_us,
                                       "sync": sync_cfg.mode})
        if app.trace is not None:
            app.trace.close()
    if outcome.reason == "bus_lost":
        logger.error(f"abs-ecu: error: bus lost: {outcome.error}")
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
