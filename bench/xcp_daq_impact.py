"""What XCP DAQ costs the ECU: the acceptance measurement (2 measurements on the 1 ms event, 8 on the 10 ms event)
for a whole real-time run of the four-channel rig, against the same run without it.

N pairs of real-time bus runs (`abs-hil run` on the rig's default bus, a long ice stop: the ABS regulates all
the time), without and with an extra node (bench/xcp_daq_master.py: pyxcp, the DAQ lists started as soon as the
ECU answers), the two kinds alternating so that slow drifts of the machine's load hit both alike. Per run: the
ECU cycle's execution time p50 / p99 and wake lateness p99 (timing.json), the DAQ samples lost or out of order
at the master (whose bus reader empties its socket every 2 ms, ``--master-rx-poll-s``, as a USB CAN adapter
hands over its frames); per kind the median over the runs and the ratio with/without DAQ (the issue's target:
p50 at most +15 %). Then one run with DAQ on the timed bus at the DBC's bit rate (`unixdgram:?bitrate=1000000`): the measured
bus load and the frames over their response-time bound, beside the analysis' worst case (ecu.xcp.bus_budget).

    .venv/bin/python bench/xcp_daq_impact.py                         # 2 pairs of 60 s + the timed run
    .venv/bin/python bench/xcp_daq_impact.py --pairs 3 --seconds 60 --json /tmp/xcp_daq.json
    .venv/bin/python bench/xcp_daq_impact.py --fd          # XCP on CAN FD: [can] fd = true, all 8 at 1 ms

``--fd``: the scenario with ``[can] fd = true`` and the master on XCP on CAN FD (bench/xcp_daq_master.py --fd:
ecu.xcp.bus_budget.ISSUE_DAQ_FD), the timed run on an FD bus (data phase at ``FD_DATA_BITRATE_BPS``).

Bounded by the runner's own timeout per run. Shared 2-core machine: compare only within one invocation.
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

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def scenario(folder: Path, seconds: float, speed_mps: float, fd: bool = False) -> Path:
    """ice_4w at its 1 kHz for ``seconds`` s, from ``speed_mps`` (at about 1 m/s^2 on ice: a stop that long)."""
    from ecu.typed_config import load_toml
    from plant_hil.jitter.measure import dump_toml
    from plant_hil.vehicle.scenario4w import load_scenario4w, resolve_scenario4w_path

    data = load_toml(resolve_scenario4w_path("ice_4w"))
    run = dict(data["run"])
    run.update(initial_speed_mps=speed_mps, max_time_s=seconds, window_s=max(float(run.get("window_s", 0)), seconds))
    data["run"] = run
    if fd:
        data["can"] = {"fd": True}
    path = folder / ("ice_long_4w_fd.toml" if fd else "ice_long_4w.toml")
    path.write_text(dump_toml(data))
    load_scenario4w(path)  # ConfigError naming the file if the copy is not valid
    return path


def one_run(scen: Path, out: Path, daq: bool, bus: str, policy: str = "normal", rx_poll_s: float = 0.0,
            fd: bool = False) -> dict:
    from plant_hil.runs.runner import RunOptions, run

    out.mkdir(parents=True, exist_ok=True)
    stats_path = out / "xcp_daq.json"
    extra = [("xcp_daq", [str(REPO / "bench" / "xcp_daq_master.py"), "--bus", "{bus}", "--scenario", str(scen),
                          "--out", str(stats_path), "--policy", policy,
                          "--rx-poll-s", str(rx_poll_s)] + (["--fd"] if fd else []))] if daq else []
    t0 = time.monotonic()
    summary = run(RunOptions(scenario_path=scen, out=out, mode="realtime", bus=bus, figures=False, progress=False,
                             record=False, extra_nodes=extra))
    ecu = json.loads((out / "timing.json").read_text())["ecu"]
    row = {"daq": daq, "exec_p50_us": ecu["execution"]["p50_ns"] / 1e3, "exec_p99_us": ecu["execution"]["p99_ns"] / 1e3,
           "late_p99_us": ecu["lateness"]["p99_ns"] / 1e3, "cycles": ecu["cycles"],
           "wall_s": round(time.monotonic() - t0, 1), "load_1min": os.getloadavg()[0],
           "fallback_periods": summary.get("fallback_periods")}
    if daq:
        row["xcp"] = json.loads(stats_path.read_text()) if stats_path.exists() else None
    wire = summary.get("bus_wire")
    if wire:
        row["bus_load"] = wire.get("load")
        row["over_rta_bound"] = wire.get("over_rta_bound")
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairs", type=int, default=2)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--speed-mps", type=float, default=55.0)
    p.add_argument("--no-timed", action="store_true", help="skip the run on the timed bus")
    p.add_argument("--bus", default="unixdgram",
                   help="the runs' bus (e.g. 'unixdgram:?tx_backlog=0': no transmit backlog, a full queue drops)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--master-policy", choices=("batch", "normal"), default="normal",
                   help="the DAQ master's scheduling policy (bench/xcp_daq_master.py --policy)")
    p.add_argument("--master-rx-poll-s", type=float, default=0.002,
                   help="the master's bus reader empties its socket this often (a USB CAN adapter's poll) instead "
                        "of waking for each DTO; 0: it waits on its socket")
    p.add_argument("--fd", action="store_true", help="XCP on CAN FD: [can] fd = true, all 8 at 1 ms")
    a = p.parse_args(argv)
    from ecu.xcp.bus_budget import FD_DATA_BITRATE_BPS, fd_daq_load, worst_load_with_daq

    work = Path(tempfile.mkdtemp(prefix="xcp_daq_impact"))
    os.environ["ABS_DIAG_SECRET_FILE"] = str(work / "diag_secret")  # the ECUs create it, the master reads it
    scen = scenario(work, a.seconds, a.speed_mps, a.fd)
    rows = []
    for i in range(a.pairs):
        for daq in ((False, True) if i % 2 == 0 else (True, False)):
            rows.append(one_run(scen, work / f"run{len(rows)}", daq, a.bus, a.master_policy, a.master_rx_poll_s,
                                a.fd))
            print(json.dumps(rows[-1]), flush=True)
    timed_bus = "unixdgram:?bitrate=1000000" + (f"&data_bitrate={FD_DATA_BITRATE_BPS}" if a.fd else "")
    timed = None if a.no_timed else one_run(scen, work / "timed", True, timed_bus, a.master_policy,
                                            a.master_rx_poll_s, a.fd)
    if timed:
        print(json.dumps(timed), flush=True)

    def med(daq: bool, key: str) -> float:
        return statistics.median(r[key] for r in rows if r["daq"] == daq)

    if rows:
        print(f"\n{'ECU cycle (us)':<22} {'without DAQ':>12} {'with DAQ':>10} {'ratio':>7}")
        for key in ("exec_p50_us", "exec_p99_us", "late_p99_us"):
            print(f"{key:<22} {med(False, key):>12.1f} {med(True, key):>10.1f} "
                  f"{med(True, key) / med(False, key):>7.2f}")
    for r in rows + ([timed] if timed else []):
        if r["daq"]:
            x = r["xcp"] or {}
            print(f"DAQ {x.get('daq_s', 0):.1f} s (odts {x.get('odts')}): 1 ms list {x.get('list0')}, "
                  f"10 ms list {x.get('list1')}"
                  + (f", bus load {100 * r['bus_load']:.1f} %, over RTA bound {r['over_rta_bound']}"
                     if r.get("bus_load") is not None else ""))
    if a.fd:  # the DTOs alone: the FD rig's cyclic frames are the timed run's measured load
        worst = fd_daq_load()
        print(f"analysis: the FD DAQ's DTOs at worst-case stuffing = {100 * worst:.1f} % of the bus")
    else:
        rig, worst = worst_load_with_daq()
        print(f"analysis: worst case on the {rig} rig with a tester transfer and this DAQ = {100 * worst:.1f} %")
    if a.json:
        a.json.write_text(json.dumps({"rows": rows, "timed": timed, "analysis_worst_load": worst}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
