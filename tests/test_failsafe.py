"""Fail-safe on both sides: the ECU's sensor supervision (WAITING / NORMAL / FAILSAFE, hysteresis), the vehicle's
conventional braking when the ECU dies (kill -9 mid-stop, restart), and every node's exit when the bus dies."""

from __future__ import annotations

import json
import random
import socket
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from proc_util import alive

from ecu.app import EcuApplication
from ecu.comms import codec, dbc
from ecu.comms.codec import EcuMode
from ecu.config import ControllerConfig
from ecu.safety import SafetyConfig, SensorSupervisor, SupervisorState
from ecu.typed_config import ConfigError, from_mapping
from plant_hil import data
from plant_hil.faults import mutate
from plant_hil.runs.results import read_trace
from plant_hil.runs.runner import RunOptions, run

REPO = Path(__file__).resolve().parents[1]
FAULTS = data.folder("faults")


# ------------------------------------------------------------------------------------ the state machine
def test_waiting_until_the_sensor_speaks():
    sup = SensorSupervisor(SafetyConfig(sensor_timeout_cycles=5))
    for _ in range(1000):
        assert sup.step(False) is False
    assert sup.state is SupervisorState.WAITING and sup.entered == 0
    sup.step(True)
    assert sup.state is SupervisorState.NORMAL


@pytest.mark.parametrize("timeout, recovery", [(1, 1), (3, 7), (10, 20), (25, 4)])
def test_failsafe_after_exactly_timeout_cycles_and_back_after_recovery(timeout, recovery):
    sup = SensorSupervisor(SafetyConfig(sensor_timeout_cycles=timeout, recovery_cycles=recovery,
                                        recovery_gap_cycles=0))
    for _ in range(5):
        sup.step(True)
    for i in range(timeout):
        assert sup.step(False) is False, f"fail-safe too early, after {i + 1} missing cycles"
    assert sup.step(False) is True and sup.state is SupervisorState.FAILSAFE and sup.entered == 1
    for _ in range(recovery - 1):
        assert sup.step(True) is True  # hysteresis: still fail-safe
    assert sup.step(True) is False and sup.recovered == 1 and sup.state is SupervisorState.NORMAL


def test_recovery_tolerates_phase_jitter_but_not_real_gaps():
    sup = SensorSupervisor(SafetyConfig(sensor_timeout_cycles=10, recovery_cycles=20, recovery_gap_cycles=2))
    sup.step(True)
    for _ in range(11):
        sup.step(False)
    assert sup.failsafe
    # valid, empty, valid, empty...: the frames land just after the ECU's read half the time (phase jitter)
    n = 0
    while sup.failsafe and n < 100:
        sup.step(n % 2 == 0)
        n += 1
    assert not sup.failsafe and n == 39  # the 20th valid cycle
    for _ in range(11):
        sup.step(False)
    assert sup.failsafe
    # a 3-cycle gap (> recovery_gap_cycles) restarts the count
    for _ in range(19):
        sup.step(True)
    for _ in range(3):
        sup.step(False)
    for _ in range(19):
        assert sup.step(True) is True
    assert sup.step(True) is False


def test_safety_config_rejects_impossible_values():
    for table, field in (({"sensor_timeout_cycles": 0}, "sensor_timeout_cycles"),
                         ({"recovery_cycles": "20"}, "recovery_cycles"),
                         ({"sensor_timeout_cycles": 3, "recovery_gap_cycles": 3}, "recovery_gap_cycles"),
                         ({"sensor_timeout": 3}, "sensor_timeout")):
        with pytest.raises(ConfigError) as err:
            from_mapping(SafetyConfig, table, source="x.toml [safety]")
        assert err.value.field_path == field


# ---------------------------------------------------------------------------------------- the ECU app
def _frame(k: int, demand: float = 1800.0, w: float = 100.0):
    return codec.encode_wheel_speed(w, 36.0, demand, True, k & 0x0F)


def _cycle(app):
    out = app.cycle()
    cmd = codec.decode_brake_cmd(out[0])
    status = next((codec.decode_ecu_status(m) for m in out if m.arbitration_id == dbc.frame_id("EcuStatus")), None)
    return cmd, status


def test_sensor_loss_puts_the_ecu_in_failsafe_within_the_configured_cycles_and_back():
    safety = SafetyConfig(sensor_timeout_cycles=8, recovery_cycles=15)
    app = EcuApplication(ControllerConfig(), "acm", safety)
    k = 0
    for _ in range(300):  # braking at 36 m/s with the wheel locking: the ABS regulates
        app.on_frame(_frame(k, w=60.0))
        k += 1
        cmd, _ = _cycle(app)
    assert cmd.ecu_mode is not EcuMode.FAIL_SAFE
    # sensor lost; a corrupted frame in the middle must not count as a sample
    modes = []
    for i in range(12):
        if i == 4:
            app.on_frame(mutate.bad_crc(_frame(k), random.Random(1)))
        k += 1  # the sensor keeps counting; its frames are lost
        cmd, _ = _cycle(app)
        modes.append(cmd.ecu_mode)
    assert not any(m is EcuMode.FAIL_SAFE for m in modes[:8])  # sensor_timeout_cycles = 8 missing: not yet
    assert all(m is EcuMode.FAIL_SAFE for m in modes[8:])
    # in fail-safe: ABS passive, the driver's demand passed through, warning flag in EcuStatus
    assert cmd.abs_active is False and abs(cmd.brake_torque_cmd_nm - 1800.0) <= 0.05
    statuses = []
    for _ in range(10):
        c, st = _cycle(app)
        if st is not None:
            statuses.append(st)
    assert statuses and all(s.ecu_mode is EcuMode.FAIL_SAFE for s in statuses)
    assert all(s.fault_flags & codec.FaultFlag.SENSOR_TIMEOUT for s in statuses)
    assert statuses[-1].rejected_frames == 1  # the corrupted frame, counted (rolling total)
    # valid frames again (counter resynchronises after the gap): fail-safe for recovery_cycles - 1 more cycles
    back = []
    for _ in range(40):
        app.on_frame(_frame(k, w=60.0))
        k += 1
        c, _ = _cycle(app)
        back.append(c.ecu_mode is EcuMode.FAIL_SAFE)
    first_ok = back.index(False)
    # the counter jumped over the gap: the check follows the new sequence after resync_frames frames in it
    # (ecu.rx_guard), so the first resync_frames - 1 frames are rejected, then recovery_cycles valid cycles
    n_skipped = safety.resync_frames - 1
    assert first_ok == safety.recovery_cycles + n_skipped - 1
    assert not any(back[first_ok:])
    assert app.counters()["failsafe_entered"] == 1 and app.counters()["failsafe_recovered"] == 1
    assert app.counters()["rejected_by_cause"] == {"BAD_CRC": 1, "COUNTER_SKIPPED": n_skipped}


def test_bad_frames_flag_marks_the_status_window_with_rejects():
    app = EcuApplication(ControllerConfig(), "acm")
    every = round(dbc.cycle_time_s("EcuStatus") / dbc.cycle_time_s("WheelSpeed"))
    statuses = []
    for k in range(6 * every):
        app.on_frame(_frame(k))
        if k in (2 * every + 3, 2 * every + 4):
            app.on_frame(mutate.duplicate(_frame(k)))  # repeated counter: rejected
        _, st = _cycle(app)
        if st is not None:
            statuses.append(st)
    flagged = [bool(st.fault_flags & codec.FaultFlag.BAD_FRAMES) for st in statuses]
    assert flagged == [False, False, False, True, False, False]
    assert [st.rejected_frames for st in statuses] == [0, 0, 0, 2, 2, 2]


def test_sensor_status_invalid_is_a_missing_sample():
    app = EcuApplication(ControllerConfig(), "acs", SafetyConfig(sensor_timeout_cycles=3))
    for k in range(20):
        app.on_frame(_frame(k))
        _cycle(app)
    for k in range(20, 30):
        app.on_frame(codec.encode_wheel_speed(100.0, 36.0, 1500.0, False, k & 0x0F))
        cmd, _ = _cycle(app)
    assert cmd.ecu_mode is EcuMode.FAIL_SAFE and app.sensor_invalid == 10


def test_failsafe_settings_come_from_the_scenario_file(tmp_path):
    from ecu.process_files import load_configs

    f = tmp_path / "s.toml"
    f.write_text((data.folder("scenario") / "paper.toml").read_text()
                 + "\n[safety]\nsensor_timeout_cycles = 4\nrecovery_cycles = 9\n")
    _, safety = load_configs(f)
    assert (safety.sensor_timeout_cycles, safety.recovery_cycles) == (4, 9)
    f.write_text((data.folder("scenario") / "paper.toml").read_text() + "\n[safety]\nrecovery_cycles = -1\n")
    with pytest.raises(ConfigError, match=r"\[safety\].*recovery_cycles"):
        load_configs(f)


# ------------------------------------------------------------------------------ kill -9 the ECU mid-stop
def _log_is_readable_to_the_end(path: Path) -> list[can.Message]:
    """Every line of a bus log parses as a frame (a log cut by a crash must still read to its last line)."""
    frames = list(can.LogReader(str(path)))
    if path.suffix == ".log":
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
        assert len(frames) == len(lines), (len(frames), len(lines))
    return frames


def _check_ecu_kill(out: Path, s: dict, max_fallback_s: float = 0.010):
    f = s["faults"]
    kill = f["ecu_kills"][0]
    ev = f["events"][0]
    assert ev["action"] == "kill_ecu" and f["ecu_instances"][0]["exit_code"] == -9
    # conventional braking within 10 ms of simulated time after the dead ECU's last command in force
    assert kill["fallback_after_last_command_s"] is not None
    plant = json.loads((out / "vehicle" / "vehicle_report.json").read_text())
    # Periods the vehicle integrated after a stall of its own (a loaded machine) hold the command in force and
    # do not age it (plant_hil.nodes.vehicle_runtime), so they may stand between the last command and the
    # fallback; none in lockstep. (+1e-9: simulated times are sums of 1 ms periods, so "exactly 10 periods"
    # reads 0.010000000000000231.)
    held_s = plant["held_command_periods"] * 0.001
    assert 0 < kill["fallback_after_last_command_s"] <= max_fallback_s + held_s + 1e-9, (kill, held_s)
    # ... and it holds: every period after it is conventional braking at the driver's demand
    tr = read_trace(out / "vehicle", "vehicle_trace.csv")
    i = int(np.searchsorted(tr["time_s"], kill["first_fallback_s"] - 1e-9))
    assert np.all(tr["fallback_active"][i:] == 1.0)
    assert np.allclose(tr["torque_cmd_rx_nm"][i:], 2000.0)  # the paper scenario: driver demand 2000 N m
    assert np.all(tr["abs_active"][i:] == 0.0)
    # the run completed: the car stopped, and the bus log reads to its last frame
    assert s["stop_distance_m"] is not None and s["vehicle_outcome"] == "finished"
    for name in ("bus.log", "bus.asc"):
        frames = _log_is_readable_to_the_end(out / name)
        wheel = [m for m in frames if m.arbitration_id == dbc.frame_id("WheelSpeed")]
        assert len(wheel) == plant["frames"]["wheel_speed_sent"], name
        truth = [codec.decode_plant_truth(m) for m in frames if m.arbitration_id == dbc.frame_id("VehicleTruth")]
        assert truth[-1].fallback_active and truth[-1].sim_time_s > kill["first_fallback_s"]
        cmds = [m for m in frames if m.arbitration_id == dbc.frame_id("BrakeCmd")]
        assert cmds and cmds[-1].timestamp < wheel[-1].timestamp  # nothing from the ECU after its death


def test_kill_ecu_mid_stop_realtime(tmp_path):
    s = run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path, bus="remote",
                       mode="realtime", figures=False, progress=False, faults=FAULTS / "kill_ecu.toml"))
    assert s["faults"]["events"][0]["sim_s"] >= 2.0
    _check_ecu_kill(tmp_path, s)
    assert not (tmp_path / "ecu" / "ecu_report.json").exists()  # SIGKILL: no goodbye, no report


def test_kill_ecu_mid_stop_lockstep(tmp_path):
    s = run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path, bus="remote",
                       mode="lockstep", figures=False, progress=False, faults=FAULTS / "kill_ecu.toml"))
    # lockstep: the vehicle waits for the answer (lockstep_timeout_s of wall time), then brakes
    # conventionally at once, so simulated time shows a single period between the last command and the fallback
    _check_ecu_kill(tmp_path, s, max_fallback_s=0.001 + 1e-9)


def test_ecu_restart_brings_abs_back(tmp_path):
    s = run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path, bus="remote",
                       mode="realtime", figures=False, progress=False, faults=FAULTS / "kill_restart_ecu.toml"))
    f = s["faults"]
    assert [e["action"] for e in f["events"]] == ["kill_ecu", "restart_ecu"]
    assert len(f["ecu_instances"]) == 2 and f["ecu_instances"][0]["exit_code"] == -9
    held_s = json.loads((tmp_path / "vehicle" / "vehicle_report.json").read_text())["held_command_periods"] * 0.001
    assert 0 < f["ecu_kills"][0]["fallback_after_last_command_s"] <= 0.010 + held_s + 1e-9  # see _check_ecu_kill
    tr = read_trace(tmp_path / "vehicle", "vehicle_trace.csv")
    restart_s = f["events"][1]["sim_s"]
    after = tr["time_s"] > restart_s
    # the new ECU starts WAITING, sees the sensor, and the vehicle takes its commands again: ABS regulates
    assert np.any(tr["abs_active"][after] == 1.0) and np.any(tr["fallback_active"][after] == 0.0)
    # the restarted ECU's own report (the first, killed with -9, wrote none): it used sensor samples and ended
    # with the run; how many depends on how long its process took to start (seconds on a loaded machine), not
    # on the ECU, so the trace above is what shows that ABS came back
    rep = json.loads((tmp_path / "ecu" / "ecu_report.json").read_text())
    assert rep["counters"]["samples_used"] > 0 and rep["outcome"] in ("stopped", "duration")
    assert s["stop_distance_m"] is not None


# ---------------------------------------------------------------------------------- the bus server dies
@pytest.mark.parametrize("sig", ["KILL", "TERM"])
@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_bus_server_death_every_node_reports_and_exits_nonzero(tmp_path, sig, mode):
    faults = tmp_path / "stop.toml"
    faults.write_text(f'node_exit_timeout_s = 5.0\n[[events]]\nat_s = 0.5\naction = "stop_bus_server"\n'
                      f'signal = "{sig}"\n')
    s = run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path / "run", bus="remote",
                       mode=mode, figures=False, progress=False, faults=faults))
    stop = s["faults"]["bus_stop"]
    assert set(stop["nodes"]) == {"recorder", "ecu", "vehicle"}
    for name, e in stop["nodes"].items():
        assert e["exit_code"] == 3, (name, e)  # bus lost
        assert e["exit_after_s"] is not None and e["exit_after_s"] <= 5.0, (name, e)
        assert "bus lost" in e["said"], (name, e)
    assert s["vehicle_outcome"] == "bus_lost" and s["ecu_outcome"] == "bus_lost"
    # no orphan: every process of the run is gone, and nothing listens on the server's port any more
    pids = [p["pid"] for p in s["faults"]["ecu_instances"]] + [s["faults"]["events"][0]["pid"]]
    assert not any(alive(p) for p in pids)
    port = None
    log = (tmp_path / "run" / "bus_server.log").read_text(errors="replace")
    for tok in log.replace("'", " ").split():
        if tok.startswith("127.0.0.1:"):
            port = int(tok.split(":")[1].strip("/,"))
    if port:
        with socket.socket() as sock:
            assert sock.connect_ex(("127.0.0.1", port)) != 0
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(tmp_path) not in ps


def test_cli_reports_the_bus_stop(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "run", "dry", "--faults",
                           str(FAULTS / "stop_bus_server.toml"), "--out", str(tmp_path), "--no-figures"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("bus stop:") == 3 and "exit 3" in proc.stdout


def test_a_bus_stop_reports_a_node_that_exits_before_the_runner_looks_again(tmp_path, monkeypatch):
    """The nodes running when the bus stops are the ones listed in the report, even one that sees the loss and
    exits while the runner's thread is descheduled right after the signal (CI once reported 2 of 3 nodes)."""
    from types import SimpleNamespace

    import plant_hil.runs.fault_schedule as fs
    from plant_hil.runs.processes import Child

    err = tmp_path / "n.stderr.log"
    err.write_text("abs-bus-recorder: error: bus lost after 9 frames: gone\n")
    quick = Child("recorder", subprocess.Popen([sys.executable, "-c", "import sys, time; time.sleep(60)"]), err)
    slow = Child("plant", subprocess.Popen([sys.executable, "-c", "import sys, time; time.sleep(0.3); sys.exit(3)"]),
                 err)
    server = SimpleNamespace(pid=-1, stop=lambda: None)

    real_kill = fs.os.kill

    def kill(pid, sig):  # the bus server "dies" and the quick node exits before _stop_bus looks at its children
        if pid != -1:
            return real_kill(pid, sig)
        quick.proc.kill()
        quick.proc.wait(10)
        return None

    monkeypatch.setattr(fs.os, "kill", kill)
    clock = SimpleNamespace(sim_s=1.0, wall_s=lambda: 1.0, clock="sim")
    plan = SimpleNamespace(events=[], node_exit_timeout_s=10.0, clock="sim")
    procs = SimpleNamespace(children=[quick, slow])
    sched = fs.Schedule(plan, procs, slow, [], server, clock, lambda m: None)
    sched._stop_bus(SimpleNamespace(action="stop_bus_server", at_s=1.0, signal="KILL"), 1.0)
    nodes = sched.bus_stop["nodes"]
    assert set(nodes) == {"recorder", "plant"}, nodes
    assert nodes["recorder"]["exit_code"] == -9 and nodes["plant"]["exit_code"] == 3
    assert "bus lost" in nodes["recorder"]["said"]
