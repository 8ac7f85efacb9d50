"""What a HIL test waits for before its first check and after its last: the rig's start and close, and the start of
each process the rig runs, as ratios to a bare interpreter's start measured in the same run.

    .venv/bin/python bench/rig_start.py [--repeat 5] [--scenario paper]

1. The floor: ``python -c pass`` in a fresh process, median of --repeat.
2. Each child module as the rig starts it (``python -m MODULE --help``: its packages, its imports, its parser),
   median of --repeat.
3. ``Rig(RigConfig(scenario, mode=...)).start()`` and ``close()`` in lockstep and in real time, alternating,
   median of --repeat (the real-time rig's ECU, tap, CPU probes and plant are processes of their own).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

CHILDREN = ("ecu", "plant_hil", "plant_hil.testing.rt_tap", "plant_hil.testing.rt_probe",
            "plant_hil.testing.rt_plant", "plant_hil.testing.ecu_build_main", "plant_hil.faults.injector")


def _wall(cmd: list[str]) -> float:
    """Wall time of ``cmd`` to its exit, waited for by ``Popen.wait()`` without a timeout (a blocking waitpid;
    with a timeout it polls in sleeps of up to 50 ms, which would quantise the figure); a timer kills it after
    120 s."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    guard = threading.Timer(120.0, proc.kill)
    guard.start()
    try:
        proc.wait()
        return time.perf_counter() - t
    finally:
        guard.cancel()


def _rig_times(scenario: str, mode: str) -> tuple[float, float]:
    from plant_hil.testing.rig import Rig, RigConfig

    with tempfile.TemporaryDirectory() as d:
        rig = Rig(RigConfig(scenario, mode=mode), workdir=Path(d))
        t0 = time.perf_counter()
        try:
            rig.start()
            t1 = time.perf_counter()
            rig.run_until(0.1)
        finally:
            t2 = time.perf_counter()
            rig.close()
        return t1 - t0, time.perf_counter() - t2


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--scenario", default="paper")
    args = p.parse_args(argv)
    n = max(1, args.repeat)
    floor = statistics.median(_wall([sys.executable, "-c", "pass"]) for _ in range(n))
    print(f"floor: python -c pass {floor * 1e3:.0f} ms (median of {n})")
    for mod in CHILDREN:
        t = statistics.median(_wall([sys.executable, "-m", mod, "--help"]) for _ in range(n))
        cmd = f"python -m {mod} --help"
        print(f"  {cmd:<52} {t * 1e3:6.0f} ms  {t / floor:5.1f}x the floor")
    runs: dict[str, list[tuple[float, float]]] = {"lockstep": [], "realtime": []}
    for _ in range(n):
        for mode in runs:
            runs[mode].append(_rig_times(args.scenario, mode))
    for mode, times in runs.items():
        start = statistics.median(s for s, _ in times)
        close = statistics.median(c for _, c in times)
        print(f"  rig {mode:<8} ({args.scenario}): start {start:5.2f} s ({start / floor:5.1f}x the floor), "
              f"close {close:5.2f} s (medians of {n})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
