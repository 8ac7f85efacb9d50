"""Lockstep real-time factor of the paper run, per bus, with the offline run beside it.

    .venv/bin/python bench/lockstep_rtf.py [--repeat 3] [--scenario paper] [--no-remote]
                                           [--no-record] [--profile-inprocess out.prof]

Prints simulated seconds per wall second for: offline (no bus), in-process (both nodes in one thread,
plant_hil.runs.inprocess), two processes over the default unixdgram bus, two processes over the remote bus
(python-can-remote server on loopback). "run" is the runner's wall time (process start-up included), "loop" the
vehicle's own lockstep loop (vehicle report wall_s). Recording (recorder process writing bus.asc/bus.log) is on
unless --no-record. Bounded: each run is bounded by the runner's own timeout.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plant_hil.runs.offline import simulate  # noqa: E402
from plant_hil.runs.runner import RunOptions, run  # noqa: E402
from plant_hil.vehicle.scenario import load_scenario  # noqa: E402


def _loop_wall(out: Path) -> float | None:
    for name in ("report.json", "vehicle_report.json", "summary.json"):
        p = out / "vehicle" / name
        if p.exists():
            try:
                return float(json.loads(p.read_text())["wall_s"])
            except (KeyError, ValueError):
                pass
    return None


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--scenario", type=Path, default=Path("paper"))
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--no-remote", action="store_true")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--profile-inprocess", type=Path, default=None, help="cProfile one in-process run into this file")
    a = p.parse_args()
    sc = load_scenario(a.scenario)
    buses = [("in-process, 1 thread", "virtual"), ("unixdgram, 2 processes", "unixdgram")]
    if not a.no_remote:
        buses.append(("remote, 2 processes", "remote"))
    rows: dict[str, dict[str, list[float]]] = {"offline (no bus)": {"run": [], "loop": []}}
    rows.update({label: {"run": [], "loop": []} for label, _ in buses})
    print(f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; recording {'off' if a.no_record else 'on'}")
    for _ in range(a.repeat):
        rows["offline (no bus)"]["run"].append(simulate(sc, "acm").summary["real_time_factor"])
        for label, bus in buses:
            with tempfile.TemporaryDirectory() as d:
                t0 = time.monotonic()
                s = run(RunOptions(scenario_path=a.scenario, out=Path(d), bus=bus, mode="lockstep",
                                   record=not a.no_record and bus != "virtual", figures=False, progress=False))
                wall = time.monotonic() - t0
                rows[label]["run"].append(s["simulated_s"] / wall)
                lw = _loop_wall(Path(d))
                if lw:
                    rows[label]["loop"].append(s["simulated_s"] / lw)
    print(f"lockstep real-time factor, {sc.name} scenario ({sc.run.window_s} s window), ACM, median of {a.repeat} "
          f"(min..max)")
    for label, r in rows.items():
        line = f"  {label:<24} run {statistics.median(r['run']):7.2f}x ({min(r['run']):.2f}..{max(r['run']):.2f})"
        if r["loop"]:
            line += f"   loop {statistics.median(r['loop']):7.2f}x ({min(r['loop']):.2f}..{max(r['loop']):.2f})"
        print(line)
    print(f"load at the end {os.getloadavg()[0]:.2f}")
    if a.profile_inprocess:
        import cProfile

        with tempfile.TemporaryDirectory() as d:
            cProfile.runctx("run(RunOptions(scenario_path=a.scenario, out=Path(d), bus='virtual', mode='lockstep', "
                            "record=False, figures=False, progress=False))", globals(), locals(),
                            str(a.profile_inprocess))
        print(f"profile -> {a.profile_inprocess}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
