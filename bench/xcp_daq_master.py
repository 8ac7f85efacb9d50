"""A pyxcp DAQ master as a node of a rig run (bench/xcp_daq_impact.py): the acceptance measurement for as long
as the run lasts, every DAQ packet counted.

    python bench/xcp_daq_master.py --bus SPEC --scenario PATH --out stats.json [--ready-file F]

It connects as soon as the ECU answers, unlocks DAQ with the ECU's secret ($ABS_DIAG_SECRET_FILE, else the
default file), sets up 2 measurements on the 1 ms event and 8 on the 10 ms event (16-bit, ecu.xcp.bus_budget
.ISSUE_DAQ; the four-channel ECU: reference speed and mu-hat FL, then slip and pressure command per wheel; the
quarter car: slip and torque, then its other integer values), starts them, and on SIGTERM (or --duration-s)
stops them and writes the counts: samples per list, samples lost between the first and the last (from the ECU's
DAQ timestamps), samples out of order. ``--policy batch`` runs its threads at SCHED_BATCH, so that its wake-ups
do not preempt the ECU (and it loses DTOs under a foreign load: tests/xcp_master.yielding_cpu). ``--fd``: XCP on
CAN FD against an ECU with ``[can] fd = true`` (ecu.xcp.bus_budget.ISSUE_DAQ_FD: the 8 wheel measurements of the
four-channel ECU on the 1 ms event, reference speed and mu-hat FL on the 10 ms event).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for p in (str(REPO), str(REPO / "tests")):
    if p not in sys.path:
        sys.path.insert(0, p)


def measurements(scenario: Path, controller: str, fd: bool = False) -> tuple[list, list]:
    from ecu.diag.description import load_description
    from ecu.xcp.memory import MemoryImage
    from plant_hil.cli.a2l import build_ecu

    app = build_ecu(scenario, controller)
    q = {m.name: m for m in MemoryImage(app, load_description(), {}).measurements}
    if hasattr(app, "abs4"):
        wheels = ("fl", "fr", "rl", "rr")
        two = [q["reference_speed_mps"], q["mu_hat_fl"]]
        eight = [q[f"slip_{w}"] for w in wheels] + [q[f"pressure_cmd_{w}_bar"] for w in wheels]
        return (eight, two) if fd else (two, eight)
    return ([q["slip"], q["torque_cmd_nm"]],
            [q[n] for n in ("mu_hat", "slip_setpoint", "vehicle_speed_mps", "active_model", "ecu_mode")])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bus", required=True)
    p.add_argument("--scenario", type=Path, required=True)
    p.add_argument("--controller", default="acm")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--ready-file", type=Path, default=None)
    p.add_argument("--duration-s", type=float, default=600.0)
    p.add_argument("--policy", choices=("batch", "normal"), default="normal",
                   help="batch: the master's threads at SCHED_BATCH (tests/xcp_master.yielding_cpu), normal: as started")
    p.add_argument("--rx-poll-s", type=float, default=0.0,
                   help="> 0: the master's bus reader empties its socket this often (unixdgram rx_poll_s)")
    p.add_argument("--fd", action="store_true", help="XCP on CAN FD: the ECU runs with [can] fd = true")
    a = p.parse_args(argv)
    from pyxcp.types import XcpTimeoutError
    from xcp_master import Keep, daq_list, lost_and_late, master, yielding_cpu

    from ecu.diag.security import load_secret, secret_path
    from ecu.process_guard import StopFlag, die_with_parent

    die_with_parent()
    stop = StopFlag()
    fast, slow = measurements(a.scenario, a.controller, a.fd)
    lists = [daq_list("fast", 0, fast), daq_list("slow", 1, slow)]
    daq = Keep(lists)
    stats: dict = {"connected": False}
    if a.ready_file:
        a.ready_file.write_text(str(time.time()))
    t0 = time.monotonic()
    while not secret_path().exists() and time.monotonic() - t0 < 60:  # the ECU creates it at its start
        time.sleep(0.1)
    stats["policy"] = a.policy
    stats["rx_poll_s"] = a.rx_poll_s
    stats["fd"] = a.fd
    with yielding_cpu(a.policy == "batch"), master(a.bus, load_secret(), policy=daq, rx_poll_s=a.rx_poll_s,
                                                        fd=a.fd) as x:
        x.transport.timeout = 500_000_000  # ns: retry CONNECT every 0.5 s until the ECU is up
        while not stop() and time.monotonic() - t0 < 60:
            try:
                x.connect()
                stats["connected"] = True
                break
            except XcpTimeoutError:
                continue
        if stats["connected"]:
            x.transport.timeout = 2_000_000_000
            x.cond_unlock("daq")
            daq.setup()
            stats["odts"] = [len(d.measurements_opt) for d in lists]
            daq.start()
            t_start = time.monotonic()
            while not stop() and time.monotonic() - t_start < a.duration_s:
                time.sleep(0.05)
            stats["daq_s"] = round(time.monotonic() - t_start, 3)
            x.transport.timeout = 300_000_000  # the ECU may stop first at the run's end
            bus = x.transport.can_interface.can_interface  # pyxcp's python-can bus: what reached the master
            stats["master_bus"] = {k: v for k, v in bus.stats().items() if k.startswith("rx_")} \
                if hasattr(bus, "stats") else None
            try:
                daq.stop()
                x.disconnect()
            except Exception as exc:  # noqa: BLE001 - the ECU may be gone already at the run's end
                stats["stop_error"] = f"{type(exc).__name__}: {exc}"
    for i, (rows, period_ns) in enumerate(((daq.rows[0], 1_000_000), (daq.rows[1], 10_000_000))):
        lost, late = lost_and_late(rows, period_ns)
        stats[f"list{i}"] = {"samples": len(rows), "lost": lost, "late": late,
                             "dtos": len(rows) * stats.get("odts", [0, 0])[i]}  # one DTO per ODT per sample
    a.out.write_text(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
