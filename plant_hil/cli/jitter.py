"""`abs-hil jitter [SCENARIO] [--rate HZ] [--seconds N] [--policy other|fifo] [--loop sleep|precise] --out DIR`.

The ECU loop against the vehicle in real time, measured per cycle (wake lateness against the absolute deadline,
execution time, actual period) and per sensor frame (end-to-end latency WheelSpeed send -> BrakeCmd at the
plant), with cyclictest's figures for the same period and policy side by side (plant_hil.jitter.measure).
"""

from __future__ import annotations

import sys
from pathlib import Path

from plant_hil.cli.run import default_bus
from plant_hil.cli.run_output import check_out_dir
from plant_hil.jitter.measure import MAX_RATE_HZ, JitterOptions, format_report, run_jitter
from plant_hil.runs.runner import RunError


def register(sub) -> None:
    p = sub.add_parser("jitter", help="real-time timing of the ECU loop against the vehicle, next to cyclictest")
    p.add_argument("scenario", type=Path, nargs="?", default=Path("ice"),
                   help="braking scenario (default ice: the ABS regulates for ~20 s, so the loop does real work)")
    p.add_argument("--rate", type=float, default=1000.0, help=f"ECU and vehicle rate, Hz (default 1000, max {MAX_RATE_HZ:g})")
    p.add_argument("--seconds", type=float, default=10.0,
                   help="braking time measured, s (default 10; ends earlier if the vehicle stops)")
    p.add_argument("--policy", choices=("other", "fifo"), default="other",
                   help="fifo: the ECU asks for SCHED_FIFO, CPU affinity, mlockall, gc freeze (what is granted is reported)")
    p.add_argument("--loop", choices=("sleep", "precise"), default="sleep",
                   help="precise: sleep to deadline - margin, then spin (holds 5 kHz)")
    p.add_argument("--sync", choices=("sensor", "free"), default="sensor",
                   help="ECU schedule: sensor = phase-locked to and released by the WheelSpeed frame (default, "
                        "ecu.rt.sensor_sync); free = a free-running loop (the old behaviour, for comparison)")
    p.add_argument("--precise-margin-us", type=float, default=100.0, help="spin margin of --loop precise, us")
    p.add_argument("--miss-threshold-us", type=float, default=None,
                   help="a wake later than this is a deadline miss (default 10 %% of the period)")
    p.add_argument("--controller", choices=("acs", "acm"), default="acm")
    p.add_argument("--bus", default=None, help="unixdgram (default without vcan0) | remote (server started here) | "
                                               "socketcan:vcan0 | any python-can interface:channel")
    p.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (ECU and cyclictest)")
    p.add_argument("--cpu", type=int, default=None, help="CPU for the ECU with --policy fifo (default: the last)")
    p.add_argument("--cpu-latency-us", type=int, default=0,
                   help="with --policy fifo: the PM QoS CPU latency request ECU and vehicle hold while they run, us "
                        "(default 0, as cyclictest's: idle CPUs poll; cyclictest gets the same); negative: none")
    p.add_argument("--link-faults", type=Path, default=None,
                   help="TOML: delay/jitter/drop on the sensor and command paths (plant_hil.nodes.link_faults)")
    p.add_argument("--no-cyclictest", action="store_true", help="skip the cyclictest baseline")
    p.add_argument("--record", action="store_true", help="also record the bus log (costs the bus server CPU)")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--out", type=Path, required=True, help="output folder (jitter.json, histograms, the run)")
    p.set_defaults(func=run)


def run(args) -> int:
    args.bus = args.bus or default_bus()
    if args.bus.startswith("virtual"):
        print("abs-hil jitter: error: --bus virtual is in-process lockstep only; real time needs remote or socketcan",
              file=sys.stderr)
        return 2
    try:
        opts = JitterOptions(scenario_path=args.scenario, out=args.out, rate_hz=args.rate, seconds=args.seconds,
                             policy=args.policy, loop=args.loop, sync=args.sync, precise_margin_us=args.precise_margin_us,
                             miss_threshold_us=args.miss_threshold_us, controller=args.controller,
                             bus=args.bus,
                             cyclictest=not args.no_cyclictest, priority=args.priority, cpu=args.cpu,
                             cpu_latency_us=args.cpu_latency_us,
                             link_faults=args.link_faults, record=args.record, figures=not args.no_figures)
    except ValueError as exc:
        print(f"abs-hil jitter: error: {exc}", file=sys.stderr)
        return 2
    problem = check_out_dir(args.out)
    if problem:
        print(f"abs-hil jitter: error: {problem}", file=sys.stderr)
        return 2
    try:
        doc = run_jitter(opts)
    except RunError as exc:
        print(f"abs-hil jitter: error: {exc}", file=sys.stderr)
        return 1
    print(format_report(doc))
    files = ["jitter.json", "timing.json", *doc.get("figures", []), "ecu/ecu_loop.npz", "vehicle/latency.npz"]
    print(f"-> {args.out}/ ({', '.join(files)})")
    return 0
