"""`abs-hil run SCENARIO.toml [--bus ...] [--realtime|--lockstep] --out DIR`: ECU and vehicle on one CAN bus."""

from __future__ import annotations

import sys
from pathlib import Path

from plant_hil.runner import RunError, RunOptions, run as run_bus


def default_bus() -> str:
    """socketcan:vcan0 where the kernel has it, else the cross-process remote bus."""
    from ecu.comms.bus import resolve_bus_spec

    spec = resolve_bus_spec(None)
    return "remote" if spec.interface == "remote" else f"{spec.interface}:{spec.channel}"


def register(sub) -> None:
    p = sub.add_parser("run", help="two processes on one CAN bus: the ECU and the vehicle")
    p.add_argument("scenario", type=Path, nargs="?", default=Path("scenarios/paper.toml"))
    p.add_argument("--bus", default=None,
                   help="remote (server started here, default without kernel CAN) | socketcan:vcan0 | virtual "
                        "(in-process, lockstep) | remote:ws://127.0.0.1:PORT/ (a server you started)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--realtime", dest="mode", action="store_const", const="realtime", help="wall-clock paced (default)")
    g.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep",
                   help="the vehicle waits for each command: deterministic, as fast as the bus allows")
    p.set_defaults(mode="realtime")
    p.add_argument("--controller", choices=("acs", "acm"), default="acm")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scenario>-<mode>)")
    p.add_argument("--rt", action="store_true", help="ECU: try SCHED_FIFO, affinity, mlockall, gc freeze")
    p.add_argument("--loop", choices=("sleep", "precise"), default="sleep", help="real-time wait strategy")
    p.add_argument("--precise-margin-us", type=float, default=100.0)
    p.add_argument("--no-record", action="store_true", help="do not record the bus log")
    p.add_argument("--dashboard", action="store_true", help="Rerun dashboard as its own bus participant (DIR/dashboard.rrd)")
    p.add_argument("--viewer", default=None, help="with --dashboard: serve (web viewer on 127.0.0.1) | spawn | URL")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--timeout-s", type=float, default=None, help="bound on the whole run (default from max_time_s)")
    p.set_defaults(func=run)


def run(args) -> int:
    bus = args.bus or default_bus()
    out = args.out or Path("runs") / f"{args.scenario.stem}-{args.mode}"
    opts = RunOptions(scenario_path=args.scenario, out=out, controller=args.controller, bus=bus, mode=args.mode,
                      record=not args.no_record, rt=args.rt, loop=args.loop, precise_margin_us=args.precise_margin_us,
                      figures=not args.no_figures, timeout_s=args.timeout_s,
                      dashboard=args.dashboard or args.viewer is not None, viewer=args.viewer)
    try:
        s = run_bus(opts)
    except RunError as exc:
        print(f"abs-hil run: error: {exc}", file=sys.stderr)
        return 1
    stop = (f"stopped in {s['stop_time_s']:.3f} s / {s['stop_distance_m']:.2f} m" if s["stop_time_s"] is not None
            else "did not stop")
    print(f"{s['scenario']} {args.controller.upper()} on {bus} ({args.mode}): IAE {s['iae']:.4f} over "
          f"{s['iae_window_s']}, {stop}, {len(s['switches'])} switches, fallback periods {s['fallback_periods']}, "
          f"{s['real_time_factor']:.2f}x real time")
    print(f"-> {out}/ (summary.json, trace.csv, timing.json, bus.asc, bus.log, figures)")
    return 0
