"""What one lockstep period costs: real-time factor and us per period of both lockstep paths, and the ECU cycle
alone, all in one run (so the ratios hold on a noisy machine); for the quarter car and the four-wheel rig.

    .venv/bin/python bench/lockstep_cost.py [--repeat 3] [--scenario paper] [--scenario-4w paper_4w]
                                            [--vehicle both|quarter_car|four_wheel] [--no-two-process]
                                            [--profile out.prof] [--opcodes N]

Rows (median of --repeat, min..max):

* offline: ``simulate(..., link=DbcLink())``, the loop only (no bus, no frames: the floor);
* in-process: both nodes in this thread (``plant_hil.runs.inprocess.LockstepBus``), the vehicle's lockstep loop, set
  up as the ECU process sets itself up (trace streamed to a memory-mapped file, UDS server attached);
  broken down per period into the ECU's part (``on_frame`` of the period's frames + ``cycle``), the vehicle's
  physics (``VehicleSim.measure`` + ``apply``) and the rest (the vehicle node's frames, checks and latency
  record, the in-thread hand-over); also its thread CPU time per period (what the load does not inflate);
* two processes: ``abs-hil run --lockstep`` on the default unixdgram bus, recording off and on: the vehicle's
  loop (vehicle report ``wall_s``) and the whole run (process start-up and outputs included);
* the floor of a two-process period: a raw Unix socketpair round trip between two processes (``bench/bus_latency.py``'s
  8-byte echo, p50) with both on the one CPU the runner gives the lockstep pair, plus the offline period; the same
  round trip across CPUs is printed beside it (what a pair that was not pinned would pay).

The last block prints the targets' figures, each the named ratio to its floor measured in this run (median of
--repeat): the two-process period (recording off) over (socketpair round trip + offline period), the same with
recording on (reported, no target), and the in-process period over the offline period, for each vehicle.

The first line gives the machine's speed (``interpreter_ns``: this VM's has varied ~3x between days), and every
row its period as a multiple of the offline period measured in the same run, which compares across days.

Per-period timers cost ~0.1 us each (perf_counter_ns); the in-process total is measured without them, in a run
of its own. Bounded: every run ends when the vehicle stops (scenario max_time_s) or by the runner's timeout.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from bus_latency import bench_raw  # noqa: E402  (bench/ is this script's folder)

from ecu.__main__ import load_configs  # noqa: E402
from ecu.app import EcuApplication  # noqa: E402
from ecu.app4w import FourWheelEcuApplication  # noqa: E402
from ecu.build4w import four_wheel_ecu  # noqa: E402
from ecu.comms import dbc  # noqa: E402
from ecu.diag.node import DiagNode  # noqa: E402
from ecu.diag.nvm import NvmStore  # noqa: E402
from plant_hil.nodes.vehicle4w_node import VehicleNode4W  # noqa: E402
from plant_hil.nodes.vehicle_node import VehicleNode  # noqa: E402
from plant_hil.nodes.vehicle_runtime import run_lockstep  # noqa: E402
from plant_hil.runs.dbc_link import DbcLink  # noqa: E402
from plant_hil.runs.dbc_link4w import DbcLink4W  # noqa: E402
from plant_hil.runs.inprocess import LockstepBus  # noqa: E402
from plant_hil.runs.lockstep_affinity import lockstep_cpus  # noqa: E402
from plant_hil.runs.offline import simulate  # noqa: E402
from plant_hil.runs.offline4w import simulate_4w  # noqa: E402
from plant_hil.runs.runner import RunOptions, run  # noqa: E402
from plant_hil.vehicle.scenario import load_scenario, resolve_scenario_path  # noqa: E402
from plant_hil.vehicle.scenario4w import FourWheelScenario, load_scenario4w  # noqa: E402

#: The targets of the lockstep paths, as ratios to their floors (both floors measured in the same run): the
#: in-process period within 1.5x the offline period through the DBC (what the link and the nodes add to the two
#: steps), the two-process period within 2.5x a raw socketpair round trip plus the offline period. The round trip of
#: the floor is measured where the lockstep pair runs (both ends on the one CPU the pair shares,
#: plant_hil.runs.lockstep_affinity): across CPUs a round trip on this VM costs an inter-processor wake-up each way
#: (20-80 us, varying by day), which the pinned pair never pays, so against it the target would say nothing.
TARGET_INPROCESS = 1.5
TARGET_TWO_PROCESS = 2.5


def offline(sc) -> tuple[float, int]:
    if isinstance(sc, FourWheelScenario):
        r = simulate_4w(sc, "acm", link=DbcLink4W(sc.run.control_period_s))
    else:
        r = simulate(sc, "acm", link=DbcLink())
    return r.summary["wall_time_s"], r.summary["steps"]


def _nodes(path: Path, sc, tmp: Path):
    """The ECU application (set up as ``python -m ecu`` sets it up: trace, UDS server, status frames), the
    in-process link and the vehicle node of ``sc`` (either vehicle)."""
    ctrl_cfg, safety = load_configs(path)
    periods = int(sc.run.max_time_s / ctrl_cfg.period_s) + 16
    if isinstance(sc, FourWheelScenario):
        app = four_wheel_ecu(path, "acm", trace_capacity=periods)
        rx, tx = (*FourWheelEcuApplication.rx_frames, "LockstepTick"), ("BrakePressureCmd",)
    else:
        app = EcuApplication(ctrl_cfg, "acm", safety, trace_capacity=periods, trace_stream=tmp / "ecu_trace.stream")
        rx, tx = ("WheelSpeed", "LockstepTick"), ("BrakeCmd",)
    app.attach_diagnostics(DiagNode(nvm=NvmStore(None), secret=os.urandom(32)))
    node_ids = app.diag.rx_ids
    bus = LockstepBus(app, dbc.can_filters(*rx) + [{"can_id": i, "can_mask": 0x7FF} for i in node_ids],
                      dbc.can_filters(*tx))
    app.status_frames = True  # as in the ECU process (the in-process link alone would switch them off)
    node = VehicleNode4W(sc, bus) if isinstance(sc, FourWheelScenario) else VehicleNode(sc, bus)
    return app, bus, node


def inprocess(path: Path, sc, tmp: Path, timers: bool, stop=lambda: False) -> dict:
    """One in-process lockstep run of the vehicle node against an ECU set up as ``python -m ecu`` sets it up."""
    app, bus, node = _nodes(path, sc, tmp)
    acc = {"ecu_ns": 0, "veh_ns": 0, "ecu_cycle_ns": []}
    if timers:
        perf = time.perf_counter_ns
        on_frame, run_cycle = app.on_frame, app.run_cycle
        measure, apply = node.veh.measure, node.veh.apply
        per_cycle = acc["ecu_cycle_ns"]
        last_on_frame = [0]

        def t_on_frame(msg):
            t0 = perf()
            on_frame(msg)
            last_on_frame[0] += perf() - t0

        def t_cycle(*a):
            t0 = perf()
            run_cycle(*a)
            dt = perf() - t0 + last_on_frame[0]
            last_on_frame[0] = 0
            per_cycle.append(dt)
            acc["ecu_ns"] += dt

        def t_measure():
            t0 = perf()
            r = measure()
            acc["veh_ns"] += perf() - t0
            return r

        def t_apply(*a):
            t0 = perf()
            apply(*a)
            acc["veh_ns"] += perf() - t0

        app.on_frame, app.run_cycle = t_on_frame, t_cycle
        node.veh.measure, node.veh.apply = t_measure, t_apply
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        run_lockstep(node, stop)
    finally:
        wall = time.perf_counter() - t0
        cpu = time.thread_time() - c0
        bus.shutdown()
        app.trace.close()
    steps = node.veh.k
    acc.update(wall_s=wall, cpu_s=cpu, steps=steps, simulated_s=steps * sc.run.control_period_s)
    return acc


def two_process(path: Path, tmp: Path, record: bool) -> dict:
    t0 = time.monotonic()
    s = run(RunOptions(scenario_path=path, out=tmp, bus="unixdgram", mode="lockstep", record=record, figures=False,
                       progress=False))
    wall = time.monotonic() - t0
    loop = json.loads((tmp / "vehicle" / "vehicle_report.json").read_text())["wall_s"]
    return {"simulated_s": s["simulated_s"], "steps": s["steps"], "loop_s": loop, "run_s": wall}


def opcodes(path: Path, sc, tmp: Path, first: int, n: int) -> tuple[int, collections.Counter]:
    """Bytecodes executed per function over periods [first, first + n) of one in-process run (sys.settrace with
    opcode events): a cost figure the machine's load does not change. Returns (periods traced, counts)."""
    counts: collections.Counter = collections.Counter()

    def trace(frame, event, arg):
        frame.f_trace_opcodes = True
        if event == "opcode":
            co = frame.f_code
            counts[f"{Path(co.co_filename).name}:{co.co_qualname}"] += 1
        return trace

    k = [0]

    def stop() -> bool:  # called once per period, at its start
        k[0] += 1
        if k[0] == first + 1:
            sys.settrace(trace)
        elif k[0] == first + n + 1:
            sys.settrace(None)
            return True
        return False

    try:
        inprocess(path, sc, tmp, timers=False, stop=stop)
    finally:
        sys.settrace(None)
    counts.pop(f"{Path(__file__).name}:opcodes.<locals>.stop", None)
    return min(max(k[0] - first - 1, 0), n), counts


def interpreter_ns(n: int = 1_000_000, best_of: int = 3) -> float:
    """The machine's speed for pure Python: ns per iteration of a bare ``for`` loop adding ints (best of
    ``best_of``). This VM's speed has varied ~3x between days; figures of two days compare only with it."""
    best = float("inf")
    for _ in range(best_of):
        t0 = time.perf_counter_ns()
        s = 0
        for i in range(n):
            s += i
        best = min(best, (time.perf_counter_ns() - t0) / n)
    return best


def _q(a: list[int], p: float) -> float:
    a = sorted(a)
    return a[int(p * (len(a) - 1))] / 1e3


def raw_round_trip_us(pinned: bool) -> float:
    """p50 of bench/bus_latency.py's socketpair echo; ``pinned``: both ends on the CPU a lockstep pair shares
    (as the runner pins the ECU and the vehicle), else wherever the scheduler puts them."""
    cpus = lockstep_cpus() if pinned else None
    if cpus is None:
        return bench_raw(2000, 200)["p50_us"]
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus[0])  # the echo child inherits it
    try:
        return bench_raw(2000, 200)["p50_us"]
    finally:
        os.sched_setaffinity(0, before)


def measure(path: Path, sc, repeat: int, two_proc: bool) -> dict:
    """Every row's runs of one scenario, alternated ``repeat`` times so that all see the same machine."""
    res: dict = {"off": [], "inp": [], "tim": [], "two_off": [], "two_on": [], "raw_us": [], "raw_cross_us": []}
    for _ in range(repeat):
        res["off"].append(offline(sc))
        with tempfile.TemporaryDirectory() as d:
            res["inp"].append(inprocess(path, sc, Path(d), timers=False))
        with tempfile.TemporaryDirectory() as d:
            res["tim"].append(inprocess(path, sc, Path(d), timers=True))
        if two_proc:
            for key, record in (("two_off", False), ("two_on", True)):
                with tempfile.TemporaryDirectory() as d:
                    res[key].append(two_process(path, Path(d), record))
            res["raw_us"].append(raw_round_trip_us(pinned=True))
            res["raw_cross_us"].append(raw_round_trip_us(pinned=False))
    return res


def report(name: str, dt: float, res: dict) -> dict:
    """Print one scenario's rows; returns its target figures (ratio, floor, period; us)."""
    off, inp, tim = res["off"], res["inp"], res["tim"]
    floor_us = statistics.median([w / n * 1e6 for w, n in off])
    print(f"{name}:")

    def row(label: str, us: list[float], rtf: list[float]) -> None:
        # the period as a multiple of the offline floor's, measured in the same run: what the machine's speed
        # changes least (both are mostly interpreter)
        print(f"  {label:<34} {statistics.median(us):7.1f} us/period ({min(us):.1f}..{max(us):.1f})   "
              f"{statistics.median(rtf):6.1f}x real time ({min(rtf):.1f}..{max(rtf):.1f})   "
              f"{statistics.median(us) / floor_us:5.2f}x the offline period")

    row("offline, through the DBC", [w / n * 1e6 for w, n in off], [n * dt / w for w, n in off])
    inp_us = [r["wall_s"] / r["steps"] * 1e6 for r in inp]
    row("in-process lockstep, vehicle loop", inp_us, [r["simulated_s"] / r["wall_s"] for r in inp])
    v = [r["cpu_s"] / r["steps"] * 1e6 for r in inp]
    print(f"  {'  same, thread CPU time':<34} {statistics.median(v):7.1f} us/period ({min(v):.1f}..{max(v):.1f})")
    figures = {"inprocess": (statistics.median(inp_us) / floor_us, floor_us, statistics.median(inp_us))}
    for key, label in (("two_off", "recording off"), ("two_on", "recording on")):
        two = res[key]
        if not two:
            continue
        loop_us = [r["loop_s"] / r["steps"] * 1e6 for r in two]
        row(f"2 processes, {label}, loop", loop_us, [r["simulated_s"] / r["loop_s"] for r in two])
        row(f"2 processes, {label}, whole run", [r["run_s"] / r["steps"] * 1e6 for r in two],
            [r["simulated_s"] / r["run_s"] for r in two])
        floor2 = statistics.median(res["raw_us"]) + floor_us
        figures[key] = (statistics.median(loop_us) / floor2, floor2, statistics.median(loop_us))
    for key, label in (("raw_us", "raw socketpair round trip, one CPU"), ("raw_cross_us", "  same, across CPUs")):
        if res[key]:
            r = res[key]
            print(f"  {label:<34} {statistics.median(r):7.1f} us p50 ({min(r):.1f}..{max(r):.1f})")
    print("  in-process, per period (timed run):")
    for label, key in (("ECU on_frame + cycle", "ecu_ns"), ("vehicle physics", "veh_ns")):
        v = [r[key] / r["steps"] / 1e3 for r in tim]
        print(f"    {label:<32} {statistics.median(v):7.1f} us ({min(v):.1f}..{max(v):.1f})")
    v = [(r["wall_s"] * 1e9 - r["ecu_ns"] - r["veh_ns"]) / r["steps"] / 1e3 for r in tim]
    print(f"    {'the rest (node, frames, timers)':<32} {statistics.median(v):7.1f} us ({min(v):.1f}..{max(v):.1f})")
    cyc = [c for r in tim for c in r["ecu_cycle_ns"]]
    print(f"  ECU cycle (on_frame + cycle) in-process: p50 {_q(cyc, 0.5):.1f} / p99 {_q(cyc, 0.99):.1f} / "
          f"max {_q(cyc, 1.0):.1f} us over {len(cyc)} cycles")
    return figures


def print_targets(name: str, figures: dict) -> None:
    """The targets' figures: each a ratio to its floor measured in this run."""
    rows = (("two_off", "2-process lockstep period, recording off / (one-CPU socketpair round trip + offline period)",
             TARGET_TWO_PROCESS),
            ("two_on", "2-process lockstep period, recording on / (one-CPU socketpair round trip + offline period)",
             None),
            ("inprocess", "in-process lockstep period / offline period through the DBC", TARGET_INPROCESS))
    for key, label, target in rows:
        if key not in figures:
            continue
        ratio, floor, period = figures[key]
        verdict = "reported" if target is None else (f"target <= {target}: " + ("met" if ratio <= target else "NOT met"))
        print(f"  {name:<11} {label:<88} {ratio:5.2f}  ({period:.1f} / {floor:.1f} us; {verdict})")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="paper", help="quarter-car scenario TOML file or packaged scenario name")
    p.add_argument("--scenario-4w", default="paper_4w", help="four-wheel scenario TOML file or packaged name")
    p.add_argument("--vehicle", choices=("both", "quarter_car", "four_wheel"), default="both")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--no-two-process", action="store_true")
    p.add_argument("--profile", type=Path, default=None, help="cProfile one in-process run into this file")
    p.add_argument("--opcodes", type=int, default=0, metavar="N",
                   help="also count the bytecodes per period, by function, over N periods of an in-process run "
                        "(from period 1000; deterministic, load-independent)")
    a = p.parse_args()
    runs = []
    if a.vehicle in ("both", "quarter_car"):
        path = resolve_scenario_path(a.scenario)  # a packaged name -> its file (the processes read it by path)
        runs.append(("quarter car", path, load_scenario(path)))
    if a.vehicle in ("both", "four_wheel"):
        path = resolve_scenario_path(a.scenario_4w)
        runs.append(("four-wheel", path, load_scenario4w(path)))
    print(f"load {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} on {os.cpu_count()} CPUs; "
          f"{', '.join(sc.name for _, _, sc in runs)}, ACM, median of {a.repeat} (min..max); interpreter "
          f"{interpreter_ns():.0f} ns per loop iteration (the machine's speed)")
    targets = []
    for name, path, sc in runs:
        res = measure(path, sc, a.repeat, not a.no_two_process)
        targets.append((name, report(f"{name} ({sc.name})", sc.run.control_period_s, res)))
    print(f"load at the end {os.getloadavg()[0]:.2f}")
    print("targets (ratio to its floor, both measured in this run; median of --repeat):")
    for name, figures in targets:
        print_targets(name, figures)
    name, path, sc = runs[0]
    if a.opcodes:
        with tempfile.TemporaryDirectory() as d:
            n, counts = opcodes(path, sc, Path(d), 1000, a.opcodes)
        if n:
            print(f"  bytecodes per period, in-process (periods 1000..{1000 + n - 1}): {sum(counts.values()) / n:.0f}")
            for fname, c in counts.most_common(25):
                print(f"    {c / n:7.1f}  {fname}")
    if a.profile:
        import cProfile

        with tempfile.TemporaryDirectory() as d:
            cProfile.runctx("inprocess(path, sc, Path(d), timers=False)", globals(), locals(), str(a.profile))
        print(f"profile -> {a.profile}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
