"""`abs-vehicle` / `python -m plant_hil`: the vehicle as a process on the CAN bus (`abs-vehicle`: the same command
under its earlier name).

Writes to --out on completion: vehicle_trace.csv (one row per control period), vehicle_report.json (outcome,
frames, fallback, end-to-end latency, link-fault counters), latency.npz (per WheelSpeed frame: produced / wire /
arrival / applied times and period indices, see plant_hil.jitter.latency), vehicle_loop.npz (real time: per-cycle
lateness/execution/period). ``--link-faults FILE.toml`` puts the delay/jitter/drop model of
plant_hil.nodes.link_faults on the sensor and command paths (the vehicle is the rig's fault-insertion unit).
A four-wheel scenario file (``vehicle = "four_wheel"``) runs the four-wheel vehicle
(plant_hil.nodes.vehicle4w_node) on the four-wheel rig's frames instead (its sensor path: each period's
WheelSpeedFront + WheelSpeedRear + Inertial as one unit; its command path: BrakePressureCmd).
Exit codes: 0 finished (vehicle stopped or max time), 1 stopped early by a signal, 2 bad input, 3 bus lost.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from ecu import lean_can  # noqa: F401 - first: python-can without asammdf (its doc: ~0.5 s a start)
from ecu.cli_errors import ENV_DEBUG, run_guarded
from ecu.comms import dbc
from ecu.comms.bus import open_bus, resolve_bus_spec, sender_wait_s, shutdown_quietly
from ecu.log import configure_cli_logging
from ecu.process_guard import StopFlag, die_with_parent
from ecu.rt.rt_options import CPU_LATENCY_HELP
from ecu.typed_config import ConfigError
from plant_hil.nodes.link_faults import load_link_faults
from plant_hil.nodes.vehicle_outputs import write_vehicle_outputs
from plant_hil.nodes.vehicle_runtime import run_lockstep, run_realtime
from plant_hil.vehicle.scenario import load_scenario

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="abs-vehicle", description="the vehicle process on the CAN bus")
    p.add_argument("scenario", type=Path, help="scenario TOML")
    p.add_argument("--bus", default=None,
                   help="unixdgram[:NAME] | socketcan[:vcan0] | remote[:URL] | virtual[:NAME] | any python-can "
                        "interface:channel (default as abs-ecu: env, config file, vcan0 if present, else unixdgram:abs)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--command-timeout-ms", type=float, default=5.0,
                   help="no valid BrakeCmd for this long (simulated) -> conventional braking")
    p.add_argument("--lockstep-timeout-s", type=float, default=2.0,
                   help="lockstep: wall time to wait for the ECU's answer before falling back")
    p.add_argument("--preroll-s", type=float, default=0.05, help="real time: cruising before braking starts")
    p.add_argument("--loop", choices=("sleep", "precise"), default="sleep")
    p.add_argument("--link-faults", type=Path, default=None,
                   help="TOML with [sensor_path] / [command_path] delay, jitter, drop (plant_hil.nodes.link_faults)")
    p.add_argument("--faults", type=Path, default=None,
                   help="lockstep: a fault file whose injector runs in the vehicle's loop on simulated time "
                        "(plant_hil.faults); its report goes to --injector-out")
    p.add_argument("--injector-out", type=Path, default=None, help="folder for injector_report.json (--faults)")
    p.add_argument("--sensor-faults", type=Path, default=None,
                   help="four-wheel scenarios: [[sensor]] faults per wheel-speed sensor / the inertial sensor "
                        "(plant_hil.faults.wheel_sensor)")
    p.add_argument("--rt", action="store_true",
                   help="real time: try SCHED_FIFO (--priority), CPU affinity (--cpu), mlockall, gc freeze and a CPU "
                        "latency request (--cpu-latency-us) for the vehicle's loop (what is granted is reported in "
                        "vehicle_report.json)")
    p.add_argument("--priority", type=int, default=70,
                   help="SCHED_FIFO priority with --rt (default 70: below the ECU's 80, above every SCHED_OTHER task)")
    p.add_argument("--cpu", type=int, default=None, help="CPU to pin the vehicle to with --rt (default: not pinned)")
    p.add_argument("--cpu-latency-us", type=int, default=0, help=CPU_LATENCY_HELP)
    p.add_argument("--ready-file", type=Path, default=None)
    p.add_argument("--start-file", type=Path, default=None,
                   help="after --ready-file: wait for this file to exist before the first period (the runner starts "
                        "the ECU and the vehicle at once and releases the vehicle once both are on the bus)")
    p.add_argument("--start-timeout-s", type=float, default=120.0,
                   help="with --start-file: give up (exit 1) after this long without it")
    p.add_argument("--debug", action="store_true",
                   help=f"on an error, the traceback instead of one line (also {ENV_DEBUG}=1)")
    return p


def wait_for_start(path: Path, timeout_s: float, stop: StopFlag) -> bool:
    """Wait (polling every 2 ms) until ``path`` exists; False if stopped or ``timeout_s`` passed first."""
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if stop() or time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_cli_logging()
    # an error a user can cause (a bad $ABS_DBC, an unwritable --out): one line and exit 2 / 1 (ecu.cli_errors)
    return run_guarded("abs-vehicle", lambda: _main(args), debug=args.debug)


def _main(args: argparse.Namespace) -> int:
    die_with_parent()
    stop = StopFlag()
    from plant_hil.vehicle.scenario4w import is_four_wheel_file

    four_wheel = is_four_wheel_file(args.scenario)
    if args.sensor_faults is not None and not four_wheel:
        print(f"abs-vehicle: error: --sensor-faults: only with a four-wheel scenario ({args.scenario} is not one)",
              file=sys.stderr)
        return 2
    try:
        if four_wheel:
            from plant_hil.vehicle.scenario4w import load_scenario4w

            scenario = load_scenario4w(args.scenario)
        else:
            scenario = load_scenario(args.scenario)
    except ConfigError as exc:
        print(f"abs-vehicle: error: {exc}", file=sys.stderr)
        return 2
    try:
        faults = load_link_faults(args.link_faults) if args.link_faults is not None else None
    except ConfigError as exc:
        print(f"abs-vehicle: error: {exc}", file=sys.stderr)
        return 2
    injector = None
    if args.faults is not None:
        from plant_hil.faults.config import load_fault_plan
        from plant_hil.faults.injector import Injector

        if args.mode != "lockstep":
            print("abs-vehicle: error: --faults: only with --mode lockstep (in real time the injector is a node of "
                  "its own: python -m plant_hil.faults.injector)", file=sys.stderr)
            return 2
        try:
            injector = Injector(load_fault_plan(args.faults), "four_wheel" if four_wheel else "quarter_car")
        except (ConfigError, ValueError) as exc:  # a bad file, or one written for the other vehicle's frames
            print(f"abs-vehicle: error: {exc}", file=sys.stderr)
            return 2
    sensor_faults = None
    if args.sensor_faults is not None:
        from plant_hil.faults.wheel_sensor import load_sensor_faults

        try:
            sensor_faults = load_sensor_faults(args.sensor_faults, scenario.run.control_period_s)
        except ConfigError as exc:
            print(f"abs-vehicle: error: {exc}", file=sys.stderr)
            return 2
    # a bad $ABS_DBC is bad input (exit 2), not a bus that failed
    from plant_hil.nodes.vehicle4w_node import vehicle_node, vehicle_node_class

    filters = dbc.can_filters(vehicle_node_class(four_wheel).COMMAND_FRAME)
    try:
        bus = open_bus(args.bus, can_filters=filters)
    except Exception as exc:  # noqa: BLE001 - process boundary: any driver error opening the bus is exit 3 with its message
        logger.error(f"abs-vehicle: error: cannot open bus: {exc}")
        return 3
    if args.ready_file:
        args.ready_file.write_text(str(time.time()))
    # Where senders wait for a full receiver (a lockstep unixdgram bus), the ECU's answer may come one such wait
    # late: a listener that stopped reading holds up the first frame sent after its queue filled, before the
    # sender drops it (ecu.comms.unixbus). That is not the ECU failing to answer.
    answer_timeout_s = args.lockstep_timeout_s + sender_wait_s(resolve_bus_spec(args.bus))
    node = vehicle_node(scenario, bus, sensor_faults=sensor_faults, command_timeout_s=args.command_timeout_ms * 1e-3,
                        lockstep_timeout_s=answer_timeout_s, link_faults=faults, injector=injector)
    rt_report = None
    if args.rt and args.mode == "realtime":
        from ecu.rt.rt_options import apply_rt_options

        rt_report = apply_rt_options(cpu=args.cpu, fifo_priority=args.priority, lock_memory=True, freeze_gc=True,
                                     cpu_latency_us=args.cpu_latency_us if args.cpu_latency_us >= 0 else None)
    if args.start_file is not None and not wait_for_start(args.start_file, args.start_timeout_s, stop):
        shutdown_quietly(bus)
        if not stop():
            logger.error(f"abs-vehicle: error: {args.start_file} did not appear within {args.start_timeout_s:g} s")
        return 1
    t0 = time.monotonic()
    record = None
    try:
        if args.mode == "lockstep":
            try:
                outcome = run_lockstep(node, stop)
            except Exception as exc:  # can.CanError, OSError, ConnectionError: the bus failed mid-run
                node.stats.error = f"{type(exc).__name__}: {exc}"
                outcome = "bus_lost"
        else:
            outcome, record = run_realtime(node, stop, preroll_s=args.preroll_s, mode=args.loop)
    finally:
        stats = getattr(bus, "stats", None)  # the unixdgram bus's own frame and drop counts
        bus_stats = stats() if callable(stats) else None
        shutdown_quietly(bus)
    wall = time.monotonic() - t0
    if injector is not None and args.injector_out is not None:
        rep = injector.report()
        rep.update({"outcome": outcome, "error": node.stats.error, "wall_s": wall, "in_vehicle_loop": True})
        args.injector_out.mkdir(parents=True, exist_ok=True)
        (args.injector_out / "injector_report.json").write_text(json.dumps(rep, indent=2) + "\n")
    if args.out:
        write_vehicle_outputs(args.out, node, outcome, mode=args.mode, wall_s=wall, record=record,
                              preroll_s=args.preroll_s if args.mode == "realtime" else 0.0, rt_report=rt_report,
                              bus_stats=bus_stats)
    if outcome == "bus_lost":
        logger.error(f"abs-vehicle: error: bus lost: {node.stats.error}")
        return 3
    return 0 if outcome == "finished" else 1


if __name__ == "__main__":
    sys.exit(main())
