"""The four-channel ECU's cycle (ecu.app4w) against the single-wheel one (ecu.app), measured in one process.

Each ECU runs its scenario in lockstep on the in-process link (plant_hil.runs.inprocess.LockstepBus): the
vehicle's frames reach the application as on a bus (codec decode and receive checks in ``on_frame``), one
``cycle()`` per vehicle period (the core, the command frame, the broadcasts at their cycle times). Timed per
period: every ``on_frame`` of the period plus its ``cycle`` -- what a real-time cycle executes between its wake-up
and its sends. Quarter car on ``paper``, four-channel on ``paper_4w`` (the same road); the two runs alternate
``--rounds`` times so that both see the same machine.

Usage: .venv/bin/python bench/ecu_cycle4w.py [--rounds 3] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from ecu.app import EcuApplication  # noqa: E402
from ecu.app4w import FourWheelEcuApplication  # noqa: E402
from ecu.build4w import four_wheel_ecu  # noqa: E402
from ecu.comms import dbc  # noqa: E402
from ecu.process_files import load_configs  # noqa: E402
from plant_hil.nodes.vehicle4w_node import VehicleNode4W  # noqa: E402
from plant_hil.nodes.vehicle_node import VehicleNode  # noqa: E402
from plant_hil.nodes.vehicle_runtime import run_lockstep  # noqa: E402
from plant_hil.runs.inprocess import LockstepBus  # noqa: E402
from plant_hil.vehicle.scenario import load_scenario, resolve_scenario_path  # noqa: E402
from plant_hil.vehicle.scenario4w import load_scenario4w  # noqa: E402

_perf = time.perf_counter_ns


class TimedBus(LockstepBus):
    """The in-process link, timing the application's work per period (frames in + one cycle)."""

    def __init__(self, app, ecu_frames, vehicle_frames, capacity: int) -> None:
        super().__init__(app, dbc.can_filters(*ecu_frames), dbc.can_filters(*vehicle_frames), channel="bench")
        app.status_frames = True  # the broadcasts are part of a cycle's work
        self.ns = np.zeros(capacity, dtype=np.int64)
        self.n = 0
        self._acc = 0

    def send(self, msg, timeout=None):
        fid = msg.arbitration_id
        if fid not in self._to_ecu:
            return
        if fid != self._tick_id:
            t0 = _perf()
            self.app.on_frame(msg)
            self._acc += _perf() - t0
            return
        t0 = _perf()
        outs = self.app.cycle()
        dt = _perf() - t0 + self._acc
        self._acc = 0
        if self.n < len(self.ns):
            self.ns[self.n] = dt
            self.n += 1
        for out in outs:
            if out.arbitration_id in self._to_vehicle_ids:
                self._inbox.append(out)


def quarter_car() -> np.ndarray:
    path = resolve_scenario_path("paper")
    sc = load_scenario(path)
    ctrl, safety = load_configs(path)
    app = EcuApplication(ctrl, "acm", safety)
    bus = TimedBus(app, ("WheelSpeed", "LockstepTick"), ("BrakeCmd",), 20_000)
    try:
        run_lockstep(VehicleNode(sc, bus), lambda: False)
    finally:
        bus.shutdown()
    return bus.ns[:bus.n]


def four_wheel() -> np.ndarray:
    path = resolve_scenario_path("paper_4w")
    sc = load_scenario4w(path)
    app = four_wheel_ecu(path, "acm")
    bus = TimedBus(app, (*FourWheelEcuApplication.rx_frames, "LockstepTick"), ("BrakePressureCmd",), 20_000)
    try:
        run_lockstep(VehicleNode4W(sc, bus), lambda: False)
    finally:
        bus.shutdown()
    return bus.ns[:bus.n]


def stats(ns: np.ndarray) -> dict:
    us = ns / 1e3
    return {"cycles": int(us.size), "p50_us": float(np.percentile(us, 50)), "p90_us": float(np.percentile(us, 90)),
            "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    print(f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; ECU work per period (frames in + cycle), us")
    rows = []
    for r in range(max(1, a.rounds)):
        q, f = stats(quarter_car()), stats(four_wheel())
        rows.append({"quarter_car": q, "four_wheel": f, "p50_ratio": f["p50_us"] / q["p50_us"]})
        print(f"round {r + 1}: single-wheel p50 {q['p50_us']:.1f} p99 {q['p99_us']:.1f}; four-channel p50 "
              f"{f['p50_us']:.1f} p99 {f['p99_us']:.1f}; p50 ratio {rows[-1]['p50_ratio']:.2f}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
