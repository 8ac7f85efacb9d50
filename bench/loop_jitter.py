"""Wake-lateness benchmark of ecu.rt.FixedRateLoop, side by side with cyclictest.

Runs, one after the other (never concurrently: on 2 cores they would disturb each other):

  sleep_1k       1 kHz, mode "sleep", SCHED_OTHER                  vs cyclictest --policy other
  sleep_rt_1k    1 kHz, mode "sleep", SCHED_FIFO + affinity + mlockall + gc freeze (where granted)
                                                                    vs cyclictest fifo (+ -a, -m likewise)
  precise_rt_1k  1 kHz, mode "precise" (100 us spin margin), RT as above   vs cyclictest fifo 1 kHz
  precise_rt_5k  5 kHz, mode "precise" (100 us margin), RT as above        vs cyclictest fifo 5 kHz

and prints lateness p50/p99/p99.9/max (us), CPU cost (process CPU time / wall time), miss rate, and
cyclictest's figures for the same period and policy with our/theirs ratios. cyclictest has no spin mode,
so the "precise" ratios compare our spin against its clock_nanosleep.

Usage:
  .venv/bin/python bench/loop_jitter.py                    # 10 s per configuration (~80 s in all)
  .venv/bin/python bench/loop_jitter.py --duration-s 3 --configs sleep_1k,precise_rt_5k \
      --out /tmp/timing.json --png-dir /tmp/jitter

With ``--hil [SCENARIO]`` each configuration is instead the whole rig in real time (``abs-hil jitter``: the
ECU process against the vehicle process on the python-can-remote bus, default scenario ice, ABS regulating), each
followed by cyclictest at the same period and policy; the table adds the ECU's CPU and the end-to-end latency:

  .venv/bin/python bench/loop_jitter.py --hil --duration-s 10 --png-dir /tmp/jitter-hil    # ~2 min

Every run is bounded: our loop by its deadline count, cyclictest by a subprocess timeout.
Figures depend on the machine and its load; the JSON carries the machine context.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from ecu.rt.fixed_rate_loop import FixedRateLoop  # noqa: E402
from ecu.rt.rt_options import apply_rt_options, restore  # noqa: E402
from plant_hil.jitter import cyclictest as ct  # noqa: E402
from plant_hil.jitter.machine import machine_context  # noqa: E402
from plant_hil.jitter.stats import histogram_png, timing_report  # noqa: E402


@dataclass(frozen=True)
class Config:
    name: str
    period_s: float
    mode: str
    rt: bool
    margin_s: float = 100e-6


CONFIGS = {
    c.name: c
    for c in (
        Config("sleep_1k", 1e-3, "sleep", False),
        Config("sleep_rt_1k", 1e-3, "sleep", True),
        Config("precise_rt_1k", 1e-3, "precise", True),
        Config("precise_rt_5k", 200e-6, "precise", True),
        # Not in the default set: the spin without RT settings.
        Config("precise_1k", 1e-3, "precise", False),
        Config("precise_5k", 200e-6, "precise", False),
    )
}
DEFAULT_CONFIGS = "sleep_1k,sleep_rt_1k,precise_rt_1k,precise_rt_5k"


def _make_cycle(work_ns: int):
    """cycle_fn doing nothing (work_ns = 0) or spinning work_ns to stand in for read/update/write."""
    if work_ns <= 0:
        return lambda k, deadline_ns: True
    clock = time.monotonic_ns

    def cycle(k: int, deadline_ns: int) -> bool:
        end = clock() + work_ns
        while clock() < end:
            pass
        return True

    return cycle


def run_ours(cfg: Config, duration_s: float, cpu: int | None, prio: int, work_ns: int) -> dict:
    n = max(1, round(duration_s / cfg.period_s))
    loop = FixedRateLoop(cfg.period_s, n, mode=cfg.mode, precise_margin_s=cfg.margin_s)
    cycle = _make_cycle(work_ns)
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    rep = apply_rt_options(cpu if cfg.rt else None, prio if cfg.rt else None, cfg.rt, cfg.rt)
    try:
        record = loop.run(cycle, n_cycles=n)
    finally:
        restore(rep)
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "record": record,
        "rt": rep,
        "ctx_switches": {"voluntary": ru1.ru_nvcsw - ru0.ru_nvcsw, "involuntary": ru1.ru_nivcsw - ru0.ru_nivcsw},
    }


def run_theirs(cfg: Config, duration_s: float, cpu: int | None, prio: int, rt_granted: dict,
               miss_threshold_ns: int) -> ct.CyclictestRun:
    loops = max(1, round(duration_s / cfg.period_s))
    fifo = cfg.rt and rt_granted.get("fifo", False)
    return ct.run_cyclictest(
        cfg.period_s,
        loops,
        policy="fifo" if fifo else "other",
        priority=prio,
        cpu=cpu if cfg.rt and rt_granted.get("affinity", False) else None,
        lock_memory=cfg.rt and rt_granted.get("mlockall", False),
        miss_threshold_ns=miss_threshold_ns,
        timeout_s=duration_s * 2 + 10,
    )


def _us(v_ns) -> str:
    return "   -   " if v_ns is None else f"{v_ns / 1000:7.1f}"


def _ratio(a, b) -> str:
    if a is None or not b:
        return "   -  "
    return f"{a / b:6.2f}"


def run_hil(names, args) -> int:
    """Each configuration through `abs-hil jitter` (ECU against the vehicle, real time), then cyclictest."""
    import tempfile

    from plant_hil.jitter.measure import JitterOptions, run_jitter

    root = args.png_dir or Path(tempfile.mkdtemp(prefix="jitter-hil-"))
    print("# HIL: ECU process vs vehicle process on the remote bus, scenario "
          f"{args.hil}, {args.duration_s:g} s each; cyclictest after each run; shared VM: tails vary run to run")
    print(f"# {'config':<15}{'policy':>12}{'p50':>8}{'p99':>8}{'max':>9}  | cyclictest {'p50':>6}{'p99':>8}{'max':>9}"
          f"  | ratio {'p50':>5}{'p99':>6}{'max':>7}  | CPU %  miss %  | e2e p50  p99 (us)")
    results = []
    for name in names:
        cfg = CONFIGS[name]
        thr_us = args.miss_threshold_frac * cfg.period_s * 1e6
        opts = JitterOptions(scenario_path=Path(args.hil), out=root / name, rate_hz=1.0 / cfg.period_s,
                             seconds=args.duration_s, policy="fifo" if cfg.rt else "other", loop=cfg.mode,
                             precise_margin_us=cfg.margin_s * 1e6, miss_threshold_us=thr_us,
                             cyclictest=not args.no_cyclictest, priority=args.fifo_priority, cpu=args.cpu,
                             figures=args.png_dir is not None, progress=False)
        doc = run_jitter(opts)
        results.append({"name": name, "jitter": doc})
        e = doc["ecu"]
        lat = e["lateness"]
        th = (doc.get("cyclictest") or {}).get("summary") or {}
        e2e = (doc.get("end_to_end") or {}).get("end_to_end_arrival") or {}
        print(f"  {name:<15}{doc['policy_granted']:>12}{_us(lat['p50_ns'])} {_us(lat['p99_ns'])} {_us(lat['max_ns'])}  |"
              f"           {_us(th.get('p50_ns'))} {_us(th.get('p99_ns'))} {_us(th.get('max_ns'))}  |"
              f"       {_ratio(lat['p50_ns'], th.get('p50_ns'))}{_ratio(lat['p99_ns'], th.get('p99_ns'))}"
              f"{_ratio(lat['max_ns'], th.get('max_ns'))}  | {100 * e['cpu_fraction']:5.1f} {100 * e['miss_rate']:6.2f}  |"
              f" {_us(e2e.get('p50_ns'))} {_us(e2e.get('p99_ns'))}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"hil": True, "duration_s": args.duration_s, "results": results}, indent=2))
        print(f"# wrote {args.out}")
    print(f"# run folders: {root}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration-s", type=float, default=10.0, help="seconds per configuration (default 10)")
    ap.add_argument("--configs", default=DEFAULT_CONFIGS, help=f"comma list from {', '.join(CONFIGS)}")
    ap.add_argument("--cpu", type=int, default=None, help="CPU for the RT runs (default: highest allowed)")
    ap.add_argument("--fifo-priority", type=int, default=80, help="SCHED_FIFO priority for RT runs (default 80)")
    ap.add_argument("--miss-threshold-frac", type=float, default=0.1,
                    help="a wake later than this fraction of the period is a miss (default 0.1)")
    ap.add_argument("--work-us", type=float, default=0.0, help="spin this long in each cycle, us (default 0)")
    ap.add_argument("--no-cyclictest", action="store_true", help="skip the cyclictest baseline")
    ap.add_argument("--out", type=Path, default=None, help="write timing JSON here")
    ap.add_argument("--png-dir", type=Path, default=None, help="write lateness histograms here")
    ap.add_argument("--hil", nargs="?", const="ice", default=None, metavar="SCENARIO",
                    help="run each configuration as the whole rig (abs-hil jitter) on SCENARIO (default ice)")
    args = ap.parse_args(argv)

    names = [s.strip() for s in args.configs.split(",") if s.strip()]
    unknown = [s for s in names if s not in CONFIGS]
    if unknown:
        ap.error(f"unknown config(s) {unknown}; expected some of {list(CONFIGS)}")
    if not 0 < args.duration_s <= 3600:
        ap.error(f"--duration-s must be in (0, 3600], got {args.duration_s}")
    if args.hil is not None:
        return run_hil(names, args)
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    work_ns = round(args.work_us * 1000)

    machine = machine_context()
    print(f"# machine: {machine['kernel']['release']} ({machine['kernel']['preempt']}), "
          f"{machine['cpu_count']} CPU {machine['cpu_model']}, virt={machine['virtualisation']['systemd_detect_virt']}, "
          f"clocksource={machine['clocksource']['current']}, timer_slack={machine['timer_slack_ns']} ns, "
          f"load={machine['loadavg_1_5_15']}")
    print(f"# {args.duration_s:g} s per configuration, RT cpu={cpu} prio={args.fifo_priority}, "
          f"work={args.work_us:g} us/cycle, miss = wake later than {args.miss_threshold_frac:g} x period")
    print("# shared VM: other engineers' processes run on the same 2 cores; tails vary run to run")

    results = []
    t_start = time.monotonic()
    for name in names:
        cfg = CONFIGS[name]
        period_ns = round(cfg.period_s * 1e9)
        thr_ns = round(args.miss_threshold_frac * period_ns)
        ours = run_ours(cfg, args.duration_s, cpu, args.fifo_priority, work_ns)
        rec, rep = ours["record"], ours["rt"]
        timing = timing_report(rec, period_ns, thr_ns)
        granted = {"fifo": rep.fifo.granted, "affinity": rep.affinity.granted, "mlockall": rep.mlockall.granted}
        theirs = None if args.no_cyclictest else run_theirs(cfg, args.duration_s, cpu, args.fifo_priority,
                                                              granted, thr_ns)
        if args.png_dir is not None:
            args.png_dir.mkdir(parents=True, exist_ok=True)
            histogram_png(rec.lateness_ns, args.png_dir / f"{name}_lateness.png",
                          f"{name}: wake lateness, {rec.cycles} cycles")
            if theirs is not None and theirs.values_ns is not None:
                histogram_png(theirs.values_ns, args.png_dir / f"{name}_cyclictest.png",
                              f"{name}: cyclictest latency ({theirs.policy}), {theirs.values_ns.size} cycles")
        results.append({"name": name, "config": cfg.__dict__, "rt": rep.to_dict(), "timing": timing,
                        "ctx_switches": ours["ctx_switches"],
                        "cyclictest": None if theirs is None else theirs.to_dict()})

        lat = timing["lateness"]
        policy = "FIFO" if rep.fifo.granted else "OTHER"
        refused = [k for k, o in (("affinity", rep.affinity), ("fifo", rep.fifo), ("mlockall", rep.mlockall))
                   if o.refused]
        print(f"\n{name}: {1 / cfg.period_s:g} Hz {cfg.mode}"
              + (f" margin {cfg.margin_s * 1e6:g} us" if cfg.mode == "precise" else "")
              + f", SCHED_{policy}" + (f" (refused: {', '.join(refused)})" if refused else ""))
        print(f"  ours       lateness us  p50 {_us(lat['p50_ns'])}  p99 {_us(lat['p99_ns'])}  "
              f"p99.9 {_us(lat['p99_9_ns'])}  max {_us(lat['max_ns'])}   CPU {100 * rec.cpu_fraction:5.1f} %  "
              f"miss {100 * timing['miss_rate']:6.3f} % (>{thr_ns / 1000:g} us or skipped)  "
              f"overruns {rec.overruns} skipped {rec.skipped_cycles}  exec p99 {_us(timing['execution']['p99_ns'])} us  "
              f"invol.cs {ours['ctx_switches']['involuntary']}")
        if theirs is None:
            continue
        if theirs.summary is None:
            print(f"  cyclictest unavailable: {theirs.reason}")
            continue
        th = theirs.summary
        print(f"  cyclictest lateness us  p50 {_us(th['p50_ns'])}  p99 {_us(th['p99_ns'])}  "
              f"p99.9 {_us(th['p99_9_ns'])}  max {_us(th['max_ns'])}   "
              f"miss {100 * th['miss_rate']:6.3f} %   ({' '.join(theirs.command[1:])})")
        print(f"  ours/theirs             p50 {_ratio(lat['p50_ns'], th['p50_ns'])}   p99 {_ratio(lat['p99_ns'], th['p99_ns'])}"
              f"   p99.9 {_ratio(lat['p99_9_ns'], th['p99_9_ns'])}   max {_ratio(lat['max_ns'], th['max_ns'])}")

    print(f"\n# total {time.monotonic() - t_start:.1f} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"machine": machine, "duration_s": args.duration_s, "work_us": args.work_us,
                                        "results": results}, indent=2))
        print(f"# wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
