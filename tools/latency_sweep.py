"""Regenerate docs/latency_sweep.png (+ docs/latency_sweep.json): the control cost of timing.

Runs ``abs-hil sweep-latency`` on the paper scenario in lockstep over the python-can-remote bus (two processes,
the rig injecting a fixed delay on the command path), ACS and ACM, and copies the figure and its numbers to docs/.
Lockstep makes the result independent of the machine: the same figure comes out anywhere (a few minutes here).

Usage (from the repository root):
  .venv/bin/python tools/latency_sweep.py                      # default points, ~3-4 min on 2 cores
  .venv/bin/python tools/latency_sweep.py --latency-ms 0,1,2,5,10 --backend offline   # seconds, approximate
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from plant_hil import data  # noqa: E402
from plant_hil.jitter.latency_sweep import PATHS, run_sweep  # noqa: E402

# The points (0, 1, 2, 5, 10 ms) plus enough beyond to show where braking breaks down.
DEFAULT_LATENCIES = "0,1,2,5,10,15,20,25,30,40,50"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=Path, default=data.folder("scenario") / "paper.toml")
    ap.add_argument("--latency-ms", default=DEFAULT_LATENCIES)
    ap.add_argument("--path", choices=PATHS, default="command")
    ap.add_argument("--backend", choices=("remote", "offline"), default="remote")
    ap.add_argument("--docs", type=Path, default=REPO / "docs", help="where the PNG and JSON go (default docs/)")
    ap.add_argument("--keep-runs", type=Path, default=None, help="keep the run folders here (default: temporary)")
    args = ap.parse_args(argv)
    lats = [float(x) for x in args.latency_ms.split(",") if x.strip()]
    work = args.keep_runs or Path(tempfile.mkdtemp(prefix="latency-sweep-"))
    try:
        doc = run_sweep(args.scenario, lats, work, path=args.path, backend=args.backend,
                        progress=lambda m: print(m, flush=True))
        args.docs.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(work / "latency_sweep.png", args.docs / "latency_sweep.png")
        slim = dict(doc, points=[{k: v for k, v in p.items() if k != "run_dir"} for p in doc["points"]])
        slim["command"] = "tools/latency_sweep.py " + " ".join(argv if argv is not None else sys.argv[1:])
        (args.docs / "latency_sweep.json").write_text(json.dumps(slim, indent=2) + "\n")
    finally:
        if args.keep_runs is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"-> {args.docs / 'latency_sweep.png'}, {args.docs / 'latency_sweep.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
