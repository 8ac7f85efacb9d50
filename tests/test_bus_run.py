"""Two processes on one CAN bus: lockstep equals offline, the bus log decodes with the DBC at its cycle times."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys

import can
import numpy as np
import pytest

from ecu.comms import codec, dbc
from plant_hil import data
from plant_hil.runs.dbc_link import DbcLink
from plant_hil.runs.offline import simulate
from plant_hil.runs.runner import RunOptions, run


def _same(a, b, tol=1e-9):
    if a is None or b is None:
        return a is b
    return abs(a - b) <= tol * max(1.0, abs(a), abs(b))


@pytest.fixture(scope="module")
def offline_dbc(paper_scenario):
    return simulate(paper_scenario, "acm", link=DbcLink())


@pytest.fixture(scope="module")
def lockstep_remote(repo, tmp_path_factory, paper_scenario):
    out = tmp_path_factory.mktemp("lockstep_remote")
    summary = run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=out, bus="remote",
                             mode="lockstep", figures=False, progress=False))
    return out, summary


def test_lockstep_remote_equals_offline(lockstep_remote, offline_dbc):
    out, bus = lockstep_remote
    off = offline_dbc.summary
    for key in ("iae", "stop_time_s", "stop_distance_m", "final_speed_mps", "steps"):
        assert _same(bus[key], off[key]), (key, bus[key], off[key])
    assert len(bus["switches"]) == len(off["switches"]) > 0
    for (tb, jb), (to, jo) in zip(bus["switches"], off["switches"]):
        assert jb == jo and abs(tb - to) < 1e-9
    on_disk = json.loads((out / "summary.json").read_text())
    assert _same(on_disk["iae"], off["iae"])
    assert bus["fallback_periods"] == 0
    # the loop's own speed beside the whole run's (start-up and stop included): the loop is a part of the run
    assert 0 < on_disk["loop_wall_s"] < on_disk["wall_time_s"]
    assert on_disk["loop_real_time_factor"] == pytest.approx(on_disk["simulated_s"] / on_disk["loop_wall_s"])
    assert on_disk["loop_real_time_factor"] > on_disk["real_time_factor"]
    req = on_disk["cpu_latency_request"]  # the runner's PM QoS request for the lockstep hand-overs
    assert req["requested"] and req["value"] == 0 and req["granted"] == (req["error"] is None)


def test_lockstep_virtual_equals_offline(repo, tmp_path, offline_dbc):
    s = run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path, bus="virtual",
                       mode="lockstep", figures=False, progress=False, record=False))
    assert _same(s["iae"], offline_dbc.summary["iae"])
    assert _same(s["stop_distance_m"], offline_dbc.summary["stop_distance_m"])


def test_dbc_link_changes_the_numbers_a_little(paper_scenario, offline_dbc):
    """The quantisation is real (else the equality above would prove nothing about the link)."""
    ideal = simulate(paper_scenario, "acm").summary
    assert ideal["iae"] != offline_dbc.summary["iae"]
    assert abs(ideal["iae"] - offline_dbc.summary["iae"]) / ideal["iae"] < 0.05


@pytest.mark.parametrize("name", ["bus.asc", "bus.log"])
def test_bus_log_decodes_and_cycle_times_hold(lockstep_remote, name):
    out, summary = lockstep_remote
    path = out / name
    frames = {}
    for msg in can.LogReader(str(path)):
        res = codec.decode(msg)
        assert not isinstance(res, codec.RejectReason), (msg, res)
        frames.setdefault(type(res).__name__, []).append(res)
    steps = summary["steps"]
    # One WheelSpeed and one BrakeCmd per 1 ms period; 10 ms frames once per ten (simulated time).
    assert len(frames["WheelSpeed"]) == steps
    assert len(frames["BrakeCmd"]) == steps
    for n10 in ("EcuStatus", "EcuModelDebug", "EcuTiming", "VehicleTruth"):
        expected = steps * dbc.cycle_time_s("WheelSpeed") / dbc.cycle_time_s(n10)
        assert abs(len(frames[n10]) - expected) <= 2, (n10, len(frames[n10]), expected)
    # VehicleTruth carries simulated time: consecutive frames 10 ms apart (its DBC cycle time), within 1 ms.
    t = np.array([f.sim_time_s for f in frames["VehicleTruth"]])
    assert np.all(np.abs(np.diff(t) - dbc.cycle_time_s("VehicleTruth")) <= 1e-3 + 1e-9)
    # alive counters step by one, frame after frame
    ctr = np.array([f.alive_counter for f in frames["WheelSpeed"]])
    assert np.all(np.diff(ctr) % 16 == 1)


def test_cantools_decodes_the_candump_log(lockstep_remote):
    out, _ = lockstep_remote
    lines = (out / "bus.log").read_text().splitlines()[:50]
    proc = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc.dbc_path())],
                          input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("WheelSpeed(") >= 10 and "BrakeTorqueCmd_Nm" in proc.stdout


def test_run_leaves_no_process_and_no_port(lockstep_remote):
    """No process of this run (its output folder is in every child's command line) survives it."""
    out, _ = lockstep_remote
    ps = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    mine = [line for line in ps.splitlines() if str(out) in line and "pytest" not in line]
    assert not mine, mine
    server_log = (out / "bus_server.log").read_text(errors="replace")
    ports = {int(tok.rsplit(":", 1)[1].strip("/,")) for tok in server_log.split()
             if tok.startswith(("127.0.0.1:", "ws://127.0.0.1:")) and tok.rsplit(":", 1)[1].strip("/,").isdigit()}
    for port in ports:
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", port)) != 0, f"port {port} still bound"


def test_realtime_smoke_on_remote(repo, tmp_path):
    """A short real-time run completes and writes timing.json (no tail assertions: the VM stalls)."""
    s = run(RunOptions(scenario_path=data.folder("scenario") / "dry.toml", out=tmp_path, bus="remote",
                       mode="realtime", figures=False, progress=False))
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["ecu"]["cycles"] > 1000
    assert timing["ecu"]["lateness"]["p50_ns"] > 0
    assert s["stop_distance_m"] is not None and math.isfinite(s["iae"])
    assert (tmp_path / "bus.asc").stat().st_size > 0


def test_realtime_rt_run_reports_each_rt_option_of_both_loops(repo, tmp_path):
    """--rt (the real-time default): ECU and vehicle each report what they asked for and what was granted, the
    CPU latency request included; where the PM QoS device is writable (root) it is granted."""
    run(RunOptions(scenario_path=data.folder("scenario") / "dry.toml", out=tmp_path, mode="realtime", rt=True,
                   figures=False, progress=False, record=False))
    ecu = json.loads((tmp_path / "ecu" / "ecu_report.json").read_text())["rt_options"]
    plant = json.loads((tmp_path / "vehicle" / "vehicle_report.json").read_text())["rt_options"]
    writable = os.access("/dev/cpu_dma_latency", os.W_OK)
    for rep in (ecu, plant):
        opt = rep["options"]["cpu_dma_latency"]
        assert opt["requested"] and opt["value"] == 0 and opt["granted"] == (opt["error"] is None)
        assert opt["granted"] == writable
        assert rep["options"]["sched_fifo"]["requested"]
