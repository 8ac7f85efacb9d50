"""Lockstep real-time factor of the two-process paper run, per bus, with the offline run beside it.

    .venv/bin/python bench/lockstep_rtf.py [--repeat 3] [--scenario scenarios/paper.toml]

Prints simulated seconds per wall second for: offline (no bus), in-process virtual bus (threads), two
processes over the remote bus (python-can-remote server on loopback).  Bounded: each run is bounded by the
runner's own timeout.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plant_hil.offline import simulate  # noqa: E402
from plant_hil.runner import RunOptions, run  # noqa: E402
from plant_hil.scenario import load_scenario  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--scenario", type=Path, default=Path("scenarios/paper.toml"))
    p.add_argument("--repeat", type=int, default=3)
    a = p.parse_args()
    sc = load_scenario(a.scenario)
    rows = {"offline (no bus)": [], "virtual bus, 1 process": [], "remote bus, 2 processes": []}
    for _ in range(a.repeat):
        rows["offline (no bus)"].append(simulate(sc, "acm").summary["real_time_factor"])
        for label, bus in (("virtual bus, 1 process", "virtual"), ("remote bus, 2 processes", "remote")):
            with tempfile.TemporaryDirectory() as d:
                t0 = time.monotonic()
                s = run(RunOptions(scenario_path=a.scenario, out=Path(d), bus=bus, mode="lockstep", record=False,
                                   figures=False, progress=False))
                wall = time.monotonic() - t0
                rows[label].append(s["simulated_s"] / wall)
    print(f"lockstep real-time factor, {sc.name} scenario ({sc.run.window_s} s window), ACM, median of {a.repeat} "
          f"(min..max); wall time includes process start-up")
    for label, vals in rows.items():
        print(f"  {label:<26} {statistics.median(vals):8.2f}x  ({min(vals):.2f}..{max(vals):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
