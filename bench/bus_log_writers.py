"""What an MF4 bus log costs: each bus-log writer per frame, python-can's import, and a lockstep run's loop speed.

    .venv/bin/python bench/bus_log_writers.py [--frames 20000] [--repeat 3] [--runs 3]

1. Writers: the same frames (a recorded run's mix: WheelSpeed and BrakeCmd every period, 10 ms frames between)
   through python-can's candump writer (the floor), ASC, BLF, its MF4Writer and the block writer
   (plant_hil.nodes.mf4_bus_log), best of --repeat; per frame on receipt, and the stop (the save).
2. ``import can`` in a fresh process, with asammdf as python-can imports it and as the nodes do
   (``ecu.lean_can``), median of --repeat.
3. ``abs-hil run paper --lockstep`` alternately with the default bus log (asc, log) and with ``asc,log,mf4``,
   --runs each: the loop's real-time factor (summary.json ``loop_real_time_factor``), the wall time and the
   recorder's CPU time per frame (its last log line; what the machine's load does not inflate).
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))


def _frames(n: int) -> list:
    import can

    from ecu.comms import codec

    out = []
    t = 1.8e9  # an epoch time, as the bus stamps frames
    for k in range(n // 3):
        t += 1e-3
        out.append(codec.encode_wheel_speed(30.0, 28.0, float(k % 4000), True, k & 0x0F))
        out[-1].timestamp = t
        out.append(can.Message(timestamp=t + 1e-4, arbitration_id=0x0C8, is_extended_id=False,
                               data=bytes([k & 0xFF] * 8)))
        out.append(can.Message(timestamp=t + 2e-4, arbitration_id=0x300 + k % 4, is_extended_id=False,
                               data=bytes([k & 0x7F] * 8)))
    return out


def writers(n_frames: int, repeat: int) -> list[tuple[str, float, float]]:
    import can

    from plant_hil.nodes.mf4_bus_log import BlockMF4Writer

    frames = _frames(n_frames)
    kinds = {"candump .log": lambda p: can.CanutilsLogWriter(p / "b.log", channel="can0"),
             "ASC": lambda p: can.ASCWriter(p / "b.asc"), "BLF": lambda p: can.BLFWriter(p / "b.blf"),
             "python-can MF4Writer": lambda p: can.MF4Writer(p / "a.mf4"),
             "block MF4 writer": lambda p: BlockMF4Writer(p / "b.mf4")}
    rows = []
    with tempfile.TemporaryDirectory(prefix="mf4bench-") as tmp:
        for name, make in kinds.items():
            per, stop = [], []
            for _ in range(repeat):
                w = make(Path(tmp))
                t0 = time.perf_counter()
                for m in frames:
                    w.on_message_received(m)
                t1 = time.perf_counter()
                w.stop()
                per.append((t1 - t0) / len(frames))
                stop.append(time.perf_counter() - t1)
            rows.append((name, min(per), min(stop)))
    return rows


def import_cost(repeat: int) -> dict[str, float]:
    out = {}
    for name, code in (("import can", "import can"), ("import can (ecu.lean_can)", "import ecu.lean_can")):
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True, cwd=_REPO)
            times.append(time.perf_counter() - t0)
        out[name] = statistics.median(times)
    out["python alone"] = statistics.median(
        [_timed([sys.executable, "-c", "pass"]) for _ in range(repeat)])
    return out


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=_REPO)
    return time.perf_counter() - t0


def runs(n: int) -> dict[str, list[tuple[float, float, float]]]:
    res: dict[str, list[tuple[float, float, float]]] = {"asc,log": [], "asc,log,mf4": []}
    with tempfile.TemporaryDirectory(prefix="mf4run-") as tmp:
        for k in range(n):
            for fmt in res:
                out = Path(tmp) / f"{fmt}-{k}"
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "run", "paper", "--lockstep",
                                "--no-figures", "--bus-log-format", fmt, "--out", str(out)], check=True, cwd=_REPO,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
                wall = time.perf_counter() - t0
                s = json.loads((out / "summary.json").read_text())
                cpu = re.search(r"([0-9.]+) us CPU a frame", (out / "recorder.stderr.log").read_text())
                res[fmt].append((s["loop_real_time_factor"], wall, float(cpu.group(1)) if cpu else float("nan")))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20_000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--runs", type=int, default=3, help="lockstep runs per bus-log setting (0: none)")
    args = p.parse_args(argv)
    rows = writers(args.frames, args.repeat)
    floor = rows[0][1]
    print(f"bus-log writers, {args.frames} frames, best of {args.repeat} (floor: candump .log "
          f"{floor * 1e6:.2f} us a frame)")
    for name, per, stop in rows:
        print(f"  {name:22s} {per * 1e6:8.2f} us a frame = {per / floor:6.2f}x the floor; stop {stop * 1e3:7.1f} ms")
    imp = import_cost(args.repeat)
    base = imp["python alone"]
    print(f"process start, median of {args.repeat}: python alone {base:.3f} s; "
          + "; ".join(f"{k} {v:.3f} s (+{v - base:.3f} s)" for k, v in imp.items() if k != "python alone"))
    if args.runs:
        for fmt, vals in runs(args.runs).items():
            print(f"abs-hil run paper --lockstep --bus-log-format {fmt}: loop "
                  + ", ".join(f"{r:.2f}x" for r, _, _ in vals) + " real time; wall "
                  + ", ".join(f"{w:.1f}" for _, w, _ in vals) + " s; recorder "
                  + ", ".join(f"{c:.1f}" for _, _, c in vals) + " us CPU a frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
