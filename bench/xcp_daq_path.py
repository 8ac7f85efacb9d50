"""The Python work XCP DAQ adds to one four-channel ECU cycle, measured so that a shared machine's load hardly moves
it: the XCP slave's ``end_cycle`` (the acceptance DAQ's sampling, ecu.xcp.bus_budget.ISSUE_DAQ: 2 x 16 bit on
the 1 ms event, 8 x 16 bit on the 10 ms event, timestamps on) and the ``unixdgram`` send of its DTOs, over blocks
of 10 cycles (13 DTOs), the best of ``--repeat`` timings of ``--blocks`` blocks each, without DAQ, with DAQ as
the ECU process runs it (one frame per ODT, refilled in place) and with a fresh frame per DTO, alternating. The receiver is a real participant (its published filter takes XcpRes, as pyxcp's does); only its
socket's ``send`` is replaced by one that returns at once, so the kernel's part of a send (a few us on this VM,
``bench/bus_wire.py``) is left out and what is left is the code this process runs.

Usage: .venv/bin/python bench/xcp_daq_path.py [--blocks 200] [--repeat 7] [--rounds 2]

What it does not show: the socket send, cache and scheduler effects of a real cycle (bench/xcp_daq_cycle.py,
bench/xcp_daq_impact.py measure those, with the noise of the machine).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import timeit
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
for _p in (str(_REPO), str(_REPO / "bench")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from xcp_daq_cycle import start_daq  # noqa: E402

from ecu.build4w import four_wheel_ecu  # noqa: E402
from ecu.comms import dbc  # noqa: E402
from ecu.comms.bus import open_bus, shutdown_quietly  # noqa: E402
from ecu.comms.codec import _new_message  # noqa: E402
from ecu.diag.config import DiagConfig  # noqa: E402
from ecu.diag.node import DiagNode  # noqa: E402
from ecu.diag.nvm import NvmStore  # noqa: E402
from plant_hil.vehicle.scenario import resolve_scenario_path  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--blocks", type=int, default=200, help="blocks of 10 cycles per timing")
    p.add_argument("--repeat", type=int, default=7, help="timings per kind and round; the best counts")
    p.add_argument("--rounds", type=int, default=2, help="rounds of (without, with) DAQ")
    a = p.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix="xcp_daq_path"))
    spec = f"unixdgram:{folder / 'bus'}"
    master = open_bus(spec, can_filters=dbc.can_filters("XcpRes"))  # never read: its socket send is replaced
    ecu_bus = open_bus(spec)
    try:
        res_id = dbc.frame_id("XcpRes")
        ecu_bus.send(_new_message(res_id, False, False, 1, bytearray(1)))  # the route to the master, cached
        peers = ecu_bus._routes[res_id][0]
        assert len(peers) == 1, "one participant takes XcpRes: the master"
        peers[0].send = len  # the kernel's part left out (see the module doc)
        app = four_wheel_ecu(resolve_scenario_path("paper_4w"), "acm")
        app.attach_diagnostics(DiagNode(nvm=NvmStore(folder / "nvm"), secret=b"bench" * 4, config=DiagConfig(),
                                        clock=time.monotonic))
        slave, send = app.diag.xcp, ecu_bus.send
        out: list = []

        def block() -> None:
            for i in range(10):
                app.cycle_count = i
                out.clear()
                slave.end_cycle(app, out)
                for m in out:
                    send(m)

        kinds = ("off", "fresh", "reused")  # without DAQ; a fresh frame per DTO; one per ODT (the ECU process)
        best = dict.fromkeys(kinds, float("inf"))
        dtos = 0
        for _ in range(max(1, a.rounds)):
            for kind in kinds:
                if kind == "off":
                    slave.daq.free()
                else:
                    start_daq(app, reuse=kind == "reused")
                before = slave.daq.dtos_sent
                t = min(timeit.repeat(block, number=a.blocks, repeat=a.repeat)) / (10 * a.blocks)
                best[kind] = min(best[kind], t)
                if kind != "off":
                    dtos = slave.daq.dtos_sent - before
        per_cycle = dtos / (10 * a.blocks * a.repeat)
        us = {k: v * 1e6 for k, v in best.items()}
        print(f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; per ECU cycle, best of {a.repeat} x "
              f"{a.blocks} blocks of 10 cycles: XCP end_cycle + DTO sends without DAQ {us['off']:.2f} us, "
              f"with DAQ {us['reused']:.2f} us ({per_cycle:.2f} DTOs a cycle; {us['fresh']:.2f} us with a fresh "
              f"frame per DTO): DAQ adds {us['reused'] - us['off']:.2f} us of Python ({us['fresh'] - us['off']:.2f} "
              f"fresh; the socket send left out)")
    finally:
        shutdown_quietly(ecu_bus)
        shutdown_quietly(master)
    return 0


if __name__ == "__main__":
    sys.exit(main())
