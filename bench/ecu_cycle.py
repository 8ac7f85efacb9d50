"""ECU cycle execution (drain + decode, controller cycle, send) on the default unixdgram bus vs the remote bus.

    .venv/bin/python bench/ecu_cycle.py [--cycles 5000] [--no-remote]

One process plays both sides, without the real-time loop: the vehicle side sends a WheelSpeed; once it is
readable at the ECU side, that side does exactly what ``ecu.runtime`` does in a cycle (non-blocking drain -> ``app.on_frame``, ``app.cycle()``,
send every output) and is timed with perf_counter_ns. Same filters as the real nodes. Prints p50/p99 per part.
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import tempfile
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from ecu.app import EcuApplication  # noqa: E402
from ecu.comms import codec, dbc  # noqa: E402
from ecu.comms.bus import open_bus  # noqa: E402
from ecu.process_files import load_configs  # noqa: E402
from plant_hil import data  # noqa: E402


def measure(spec: str, cycles: int) -> dict:
    ctrl_cfg, safety = load_configs(data.folder("scenario") / "paper.toml")
    app = EcuApplication(ctrl_cfg, "acm", safety, trace_capacity=cycles + 16)
    ecu = open_bus(spec, can_filters=dbc.can_filters("WheelSpeed"))
    veh = open_bus(spec, can_filters=dbc.can_filters("BrakeCmd"))
    perf = time.perf_counter_ns
    total, drain, step, send = [], [], [], []
    v = 30.0
    try:
        for k in range(cycles):
            veh.send(codec.encode_wheel_speed(v / 0.3 * 0.9, v, 1500.0, True, k))
            select.select([ecu.fileno()], [], [], 2.0)  # the frame has arrived (not read yet), as at a wake-up
            t0 = perf()
            while (m := ecu.recv(0)) is not None:  # the runtime's non-blocking drain
                app.on_frame(m)
            t1 = perf()
            outs = app.cycle()
            t2 = perf()
            for o in outs:
                ecu.send(o)
            t3 = perf()
            total.append(t3 - t0)
            drain.append(t1 - t0)
            step.append(t2 - t1)
            send.append(t3 - t2)
            while veh.recv(0) is not None:
                pass
            v = max(5.0, v - 0.002)
    finally:
        ecu.shutdown()
        veh.shutdown()

    def q(a, p):
        a = sorted(a)
        return a[int(p * (len(a) - 1))] / 1e3

    return {name: (q(a, 0.5), q(a, 0.99)) for name, a in
            (("cycle execution", total), ("drain + decode", drain), ("app.cycle", step), ("send", send))}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cycles", type=int, default=5000)
    p.add_argument("--no-remote", action="store_true")
    a = p.parse_args()
    print(f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; {a.cycles} cycles; us p50 / p99")
    with tempfile.TemporaryDirectory() as d:
        rows = {"unixdgram": measure(f"unixdgram:{d}/bus", a.cycles)}
    if not a.no_remote:
        from plant_hil.nodes.bus_server import BusServer

        with BusServer() as server:
            rows["remote"] = measure(f"remote:{server.url}", a.cycles)
    for bus, r in rows.items():
        print(f"  {bus:<10} " + "   ".join(f"{k} {p50:6.1f} / {p99:6.1f}" for k, (p50, p99) in r.items()))
    print(f"load at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
