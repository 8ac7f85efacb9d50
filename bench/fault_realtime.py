"""Real-time runs under every shipped fault file: IAE against the clean real-time runs, fallback periods.

    .venv/bin/python bench/fault_realtime.py                     # 3 runs of clean + each file (paper scenario)
    .venv/bin/python bench/fault_realtime.py --repeat 1 --files corrupt_frames.toml --load-only

Target: IAE within 10 % of the mean of the clean real-time runs and 0 fallback periods, unless the
file removes the ECU (kill_ecu, kill_restart_ecu, stop_bus_server: those are printed, not judged).

``--load-only`` adds, for each file with corrupt tables, a variant in which every corrupt kind is replaced by
``bad_crc`` at the same rate and window: the same frames on the bus (same load on the bus server, the ECU and
the vehicle), but none that can reach a counter check. If a file falls back and its load-only variant does not,
the cause is an interaction of the copies with the receive check, not starvation of the bus.

Real time is noisy on a shared machine: the figures are printed with the machine's load average, and with the
stalls of each run (vehicle periods integrated without a sensor frame; ECU deadlines skipped after an overrun):
a fallback right after a stall is the fail-safe rule at work (sensor or commands quiet for longer than its
timeout), not a fault file's doing. The judgement is printed per file, nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from plant_hil import data  # noqa: E402
from plant_hil.runs.runner import RunOptions, run  # noqa: E402

REMOVES_ECU = {"kill_ecu.toml", "kill_restart_ecu.toml", "stop_bus_server.toml"}


def _toml(doc: dict) -> str:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        return repr(v)

    lines = [f"{k} = {val(v)}" for k, v in doc.items() if not isinstance(v, (list, dict))]
    for name, items in doc.items():
        if isinstance(items, list):
            for item in items:
                lines.append(f"[[{name}]]")
                lines += [f"{k} = {val(v)}" for k, v in item.items()]
        elif isinstance(items, dict):
            lines.append(f"[{name}]")
            lines += [f"{k} = {val(v)}" for k, v in items.items()]
    return "\n".join(lines) + "\n"


def load_only_variant(path: Path, out_dir: Path) -> Path | None:
    """The fault file with every corrupt kind replaced by bad_crc (same rate, window, frame)."""
    doc = tomllib.loads(path.read_text())
    if not doc.get("corrupt"):
        return None
    for c in doc["corrupt"]:
        c["kind"] = "bad_crc"
        for k in ("bits", "dlc", "age_frames"):
            c.pop(k, None)
    doc["description"] = f"load-only variant of {path.name}"
    dst = out_dir / f"loadonly_{path.name}"
    dst.write_text(_toml(doc))
    return dst


def fallback_after_stalls(plant_dir: Path, window: int = 40) -> int:
    """Fallback periods within ``window`` periods after a vehicle stall (periods integrated without a sensor
    frame: the machine, not the faults; sensor_timeout 10 + recovery 20 cycles fit in 40)."""
    import numpy as np

    from plant_hil.runs.results import read_trace

    fb = read_trace(plant_dir, "vehicle_trace.csv")["fallback_active"] > 0.5
    k_prod = np.load(plant_dir / "latency.npz")["k_produced"]
    produced = np.zeros(len(fb) + 1, dtype=bool)
    produced[k_prod[(k_prod >= 0) & (k_prod < len(produced))]] = True
    stall = ~produced[:len(fb)]
    near = np.zeros(len(fb), dtype=bool)
    for k in np.nonzero(stall)[0]:
        near[k:k + window] = True
    return int(np.count_nonzero(fb & near))


def one_run(scenario: Path, faults: Path | None, out: Path) -> dict:
    s = run(RunOptions(scenario_path=scenario, out=out, bus="remote", mode="realtime", figures=False,
                       progress=False, record=False, faults=faults))
    plant = json.loads((out / "vehicle" / "vehicle_report.json").read_text())
    stall_fb = fallback_after_stalls(out / "vehicle")
    ecu_path = out / "ecu" / "ecu_report.json"  # absent if the file killed the ECU
    loop = json.loads(ecu_path.read_text()).get("loop") if ecu_path.exists() else None
    return {"fallback_after_stall": stall_fb, "ecu_skipped_deadlines": loop["skipped_cycles"] if loop else None,
            "iae": s["iae"], "stop_m": s["stop_distance_m"], "switches": len(s["switches"]),
            "fallback": s["fallback_periods"], "first_fallback_s": s["first_fallback_s"],
            "caught_up": plant["caught_up_periods"],
            "e2e_p99_us": (plant["latency_us"] or {}).get("p99")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", type=Path, default=data.folder("scenario") / "paper.toml")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--files", default="", help="comma-separated packaged fault file names (default: all)")
    p.add_argument("--load-only", action="store_true", help="also run the bad_crc-only variant of each file")
    p.add_argument("--json", type=Path, default=None, help="write every run's figures here")
    args = p.parse_args(argv)
    if not 1 <= args.repeat <= 20:
        p.error(f"--repeat: 1..20, got {args.repeat}")
    files = sorted((data.folder("faults")).glob("*.toml"))
    if args.files:
        want = {f.strip() for f in args.files.split(",")}
        files = [f for f in files if f.name in want or f.stem in want]
    results: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="fault_rt_") as tmp:
        tmp = Path(tmp)
        cases: list[tuple[str, Path | None]] = [("clean", None)]
        for f in files:
            cases.append((f.name, f))
            if args.load_only:
                v = load_only_variant(f, tmp)
                if v is not None:
                    cases.append((v.name, v))
        print(f"# {args.scenario.name}, real time, {args.repeat} run(s) per case; load average "
              f"{os.getloadavg()[0]:.1f} at start", flush=True)
        for name, f in cases:
            for i in range(args.repeat):
                t0 = time.monotonic()
                r = one_run(args.scenario, f, tmp / f"{name}_{i}")
                r["wall_s"] = time.monotonic() - t0
                results.setdefault(name, []).append(r)
                stop = f"{r['stop_m']:.2f} m" if r["stop_m"] is not None else "no stop"
                print(f"  {name} #{i + 1}: IAE {r['iae']:.4f}, stop {stop}, {r['switches']} switches, "
                      f"fallback {r['fallback']} ({r['fallback_after_stall']} within 40 periods after a stall; first "
                      f"{r['first_fallback_s']}), vehicle caught-up periods {r['caught_up']}, ECU skipped "
                      f"deadlines {r['ecu_skipped_deadlines']}, e2e p99 {r['e2e_p99_us']} us", flush=True)
    clean = statistics.fmean(r["iae"] for r in results["clean"])
    print("\n| case | IAE (runs) | IAE / clean | fallback periods | verdict |\n|---|---|---|---|---|")
    for name, runs in results.items():
        iae = statistics.fmean(r["iae"] for r in runs)
        fb = [r["fallback"] for r in runs]
        judged = name != "clean" and name.removeprefix("loadonly_") not in REMOVES_ECU
        ok = abs(iae / clean - 1) <= 0.10 and not any(fb)
        verdict = ("ok" if ok else "NOT MET") if judged else "-"
        runs_txt = ", ".join(f"{r['iae']:.4f}" for r in runs)
        print(f"| {name} | {runs_txt} | {iae / clean:.3f} | {fb} | {verdict} |")
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end (noisy machine: re-run on a quiet one)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
