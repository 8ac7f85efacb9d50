"""plant_hil.testing: the rig's lockstep waits are deterministic, monitors count exactly, the interaction layer
fills in counter and CRC and disturbs as asked, replay reproduces a run bit for bit, and teardown leaves nothing
behind (after a failing and after an interrupted test)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
from proc_util import alive
from test_listeners_loopback import _descendants, _socket_inodes, bound_sockets

from ecu.comms import codec, dbc
from plant_hil.testing import EcuMode, Rig, RigConfig, RigError, SignalError, sig
from plant_hil.testing.interaction import InteractionLayer, PeriodicFrame
from plant_hil.testing.monitors import CycleTimeMonitor
from plant_hil.testing.replay import read_log, replay
from plant_hil.testing.watch import ParticipantFailure

REPO = Path(__file__).resolve().parents[1]
BUILDS = REPO / "tests" / "hil_broken" / "builds.py"
ICE_PATCH = REPO / "examples" / "hil_tests" / "scenarios" / "ice_patch.toml"
PANIC = REPO / "examples" / "hil_tests" / "scenarios" / "panic_dry.toml"


# ---------------------------------------------------------------------------------------------- signals, IL
def test_unknown_signal_names_the_frame_and_its_signals():
    with pytest.raises(SignalError, match=r"frame BrakeCmd \(0x0C8\) has no signal 'Torque'.*BrakeTorqueCmd_Nm"):
        sig("BrakeCmd.Torque")
    with pytest.raises(SignalError, match="expected 'Frame.Signal'"):
        sig("AbsActive")


def test_interaction_layer_fills_counter_and_crc_and_disturbs():
    pf = PeriodicFrame("WheelSpeed", {"SensorStatus": 1, "WheelSpeed_radps": 40.0, "VehicleSpeed_mps": 14.0})
    rx = codec.Receiver(["WheelSpeed"])
    got = [rx.decode(pf.build(i * 1e-3)) for i in range(20)]  # counter wraps 15 -> 0: all accepted
    assert all(type(g) is codec.WheelSpeed for g in got)
    assert [g.alive_counter for g in got] == [i % 16 for i in range(20)]
    assert got[0].wheel_speed_radps == pytest.approx(40.0)
    pf.set("WheelSpeed_radps", 10.0)  # while it runs
    assert rx.decode(pf.build(0.02)).wheel_speed_radps == pytest.approx(10.0)
    pf.wrong_crc(3)
    assert [rx.decode(pf.build(0.0)) for _ in range(4)][:3] == [codec.RejectReason.BAD_CRC] * 3
    pf.freeze_counter()
    assert [rx.decode(pf.build(0.0)) for _ in range(3)] == [codec.RejectReason.COUNTER_REPEATED] * 3
    pf.freeze_counter(False)
    pf.stop()
    assert pf.build(0.0) is None
    with pytest.raises(ValueError, match=r"outside the DBC range \[0, 300\]"):
        pf.set("WheelSpeed_radps", 301.0)
    # a frame with no E2E: sent as encoded from the DBC
    truth = PeriodicFrame("VehicleTruth", {"SimTime_s": 1.5})
    assert codec.decode_plant_truth(truth.build(0.0)).sim_time_s == pytest.approx(1.5)
    assert truth.cycle_s == dbc.cycle_time_s("VehicleTruth")


def test_every_dbc_frame_can_be_sent_by_the_interaction_layer():
    rx = codec.Receiver()
    for name, m in dbc.messages().items():
        if not m.cycle_time:
            continue  # not periodic (no GenMsgCycleTime): nothing to schedule
        pf = PeriodicFrame(name)
        frames = [pf.build(0.0) for _ in range(3)]
        assert all(m.decode(bytes(f.data)) is not None for f in frames)
        if name in codec.frame_names():  # the codec's frames also pass its E2E and range checks
            got = [rx.decode(f) for f in frames]
            assert all(type(g).__name__ == name for g in got), (name, got)
        assert pf.cycle_s == dbc.cycle_time_s(name)


def test_rewrite_passes_genuine_frames_bit_for_bit():
    il = InteractionLayer()
    msg = codec.encode_wheel_speed(50.0, 17.0, 2000.0, True, 5)
    assert il.rewrite(msg, 0.0) is msg
    il.rewriter("WheelSpeed").set("SensorStatus", 0, override=True)
    out = il.rewrite(msg, 0.0)
    dec = codec.decode_wheel_speed(out)
    assert dec.sensor_valid is False and dec.alive_counter == 5 and dec.wheel_speed_radps == pytest.approx(50.0)


# ---------------------------------------------------------------------------------------------- monitors
def _sent_violations(times: list[float], period: float, tol: float) -> int:
    """Independent count from the node's own send record: consecutive intervals outside period +- tol."""
    return sum(1 for a, b in zip(times, times[1:]) if abs((b - a) - period) > tol * period + 1e-9)


def test_cycle_time_monitor_counts_jittered_and_stopped_frames_exactly(tmp_path):
    """A stimulus node sends VehicleTruth (10 ms) jittered by up to 3 ms, then stops for 50 ms: the monitor on the
    bus counts exactly the violations of the node's own send record (lockstep: simulated time)."""
    cfg = RigConfig(PANIC, bus="virtual", plant="stimulus")
    with Rig(cfg, workdir=tmp_path) as rig:
        truth = rig.send_periodic("VehicleTruth", {"SimTime_s": 0.0})
        mon = rig.monitor_cycle_time("VehicleTruth", tolerance=0.1)
        rig.run_for(0.1)  # clean: no violation
        assert mon.count == 0 and mon.frames_seen == 10
        truth.jitter(0.003, seed=7)
        rig.run_for(0.2)
        truth.jitter(0.0)
        rig.run_for(0.05)
        truth.stop()
        rig.run_for(0.05)
        truth.resume()
        rig.run_for(0.1)
        sent = [s.time_s for s in truth.sent]
        expected = _sent_violations(sent, 0.010, 0.1)
        assert mon.count == expected
        assert 5 <= expected  # the jitter did produce violations
        gaps = [v for v in mon.violations if "> 11.000 ms" in v.what and float(v.what.split()[1]) > 50]
        assert len(gaps) == 1  # the stop: one violation, when the frame comes back
        with pytest.raises(AssertionError, match=r"cycle time of VehicleTruth \(0x700, period 10 ms"):
            rig.check_monitors()


def test_cycle_time_monitor_timeout_at_the_end():
    m = CycleTimeMonitor("BrakeCmd")
    for k in range(5):
        m.on_frame(codec.encode_brake_cmd(0, False, 0, k), k * 1e-3)
    m.finish(0.010)
    assert m.count == 1 and "timeout" in m.violations[0].what


def test_e2e_monitor_covers_the_frames_bus_stamps_not_the_cycle_times_net_ones():
    """Real time hands a BrakeCmd to the monitors at its net-of-lateness time and at its bus stamp: a command
    timed earlier than it was stamped (two sensor frames 1.5 ms late released their cycles) is no gap on the bus,
    so no NO_DATA (timed at the net times, the 3 ms from frame 9 to frame 12 would be one)."""
    from plant_hil.testing.monitors import E2EMonitor

    m = E2EMonitor("BrakeCmd")
    for k in range(20):
        stamp = k * 1e-3 + 1e-4
        net = stamp - (1.5e-3 if k in (10, 11) else 0.0)
        m.on_frame(codec.encode_brake_cmd(0, False, 0, k & 0x0F), net, stamp)
    m.finish(0.0201)
    assert m.frames_seen == 20 and m.ok, m.violations


def test_a_stimulus_value_is_laid_over_the_default_wheel_speed_frame(tmp_path):
    """``stimulus={"WheelSpeed": {"BrakeDemand_Nm": 0.0}}`` changes the driver's demand alone: the sensor stays
    valid at the scenario's speed, so the ECU stays PASSIVE (unbraked) rather than failing safe on a frame whose
    other signals fell back to the DBC's initial values."""
    with Rig(RigConfig(PANIC, bus="virtual", plant="stimulus", stimulus={"WheelSpeed": {"BrakeDemand_Nm": 0.0}}),
             workdir=tmp_path) as rig:
        rig.assert_always(sig("BrakeCmd.EcuMode") == EcuMode.PASSIVE, for_s=0.1)
        assert rig.value("WheelSpeed.SensorStatus") == 1 and rig.value("WheelSpeed.BrakeDemand_Nm") == 0
        assert rig.value("WheelSpeed.VehicleSpeed_mps") == pytest.approx(rig.scenario.run.initial_speed_mps)


def test_e2e_monitor_counts_the_injected_bad_frames(tmp_path):
    """7 WheelSpeed frames with a wrong CRC, then a frozen counter for 4: the E2E monitor counts 7 BAD_CRC and 4
    COUNTER_REPEATED at the right times, and the ECU's own RxDiag agrees on the CRCs."""
    with Rig(RigConfig(PANIC, bus="virtual", plant="stimulus"), workdir=tmp_path) as rig:
        rig.run_until(0.1)
        mon = rig.monitor_e2e("WheelSpeed")
        before = rig.value("EcuRxDiag.RxBadCrc")
        ws = rig.frame("WheelSpeed")
        ws.wrong_crc(7)
        rig.run_for(0.02)
        ws.freeze_counter()
        rig.run_for(0.004)
        ws.freeze_counter(False)
        rig.run_for(0.2)
        assert mon.by_reason == {"BAD_CRC": 7, "COUNTER_REPEATED": 4}
        assert [round(v.time_s, 3) for v in mon.violations][:7] == [round(0.1 + i * 0.001, 3) for i in range(7)]
        assert rig.value("EcuRxDiag.RxBadCrc") == before + 7


# ---------------------------------------------------------------------------------------------- determinism
def _activation(tmp_path: Path, bus: str | None):
    with Rig(RigConfig(ICE_PATCH, bus=bus), workdir=tmp_path) as rig:
        rig.run_until(0.3)
        hit = rig.wait_for(sig("BrakeCmd.BrakeTorqueCmd_Nm") < 590, within_s=0.05)
        rig.set("WheelSpeed.SensorStatus", 0)  # set after the wait: takes effect at a defined period
        fs = rig.wait_for(sig("BrakeCmd.EcuMode") == EcuMode.FAIL_SAFE, within_s=0.05)
        return hit.time_s, hit.values, fs.time_s, rig.now_s, rig.value("EcuStatus.MuHat")


def test_lockstep_wait_is_deterministic(tmp_path):
    """The same waits give the same simulated times and values every run, on the default bus and in-process."""
    runs = [_activation(tmp_path / "a", None), _activation(tmp_path / "b", None), _activation(tmp_path / "c", "virtual")]
    assert runs[0] == runs[1] == runs[2]
    t_hit, _, t_fs, _, _ = runs[0]
    assert 0.3 <= t_hit <= 0.35 and t_hit < t_fs <= t_hit + 0.05


def test_schedule_at_sim_time(tmp_path):
    with Rig(RigConfig(PANIC, bus="virtual"), workdir=tmp_path) as rig:
        rig.set("WheelSpeed.SensorStatus", 0, at_s=0.25)
        hit = rig.wait_for(sig("WheelSpeed.SensorStatus") == 0, within_s=0.5)
        assert hit.time_s == pytest.approx(0.25)
        with pytest.raises(RigError, match="in the past"):
            rig.set("WheelSpeed.SensorStatus", 1, at_s=0.1)


def test_stopping_the_vehicles_wheelspeed_in_lockstep_is_an_empty_ecu_cycle(tmp_path):
    """The ECU cycles on the LockstepTick, not on WheelSpeed: a stopped sensor stream in lockstep is what it is in
    real time, cycles without a sample, and the sensor supervision fails safe by its rule (> 10 empty cycles)."""
    with Rig(RigConfig(PANIC, bus="virtual"), workdir=tmp_path) as rig:
        rig.run_until(0.2)
        rig.wait_for(sig("BrakeCmd.EcuMode") == EcuMode.ACTIVE, within_s=0.5)
        t_stop = rig.now_s
        rig.frame("WheelSpeed").stop()
        fs = rig.wait_for(sig("BrakeCmd.EcuMode") == EcuMode.FAIL_SAFE, within_s=0.05)
        periods = round((fs.time_s - t_stop) / rig.period_s)
        assert 10 <= periods <= 11, f"fail-safe {periods} periods after the sensor stopped"  # timeout 10 cycles
        # the ECU answered every period meanwhile: BrakeCmd never missed its 1 ms cycle
        rig.assert_always(sig("BrakeCmd.EcuMode") == EcuMode.FAIL_SAFE, for_s=0.02)


# ---------------------------------------------------------------------------------------------- the watch
def test_a_killed_ecu_process_fails_the_check_naming_it_within_a_second(tmp_path):
    """The ECU process SIGKILLed 20 ms into a 0.5 s window on the default bus: the check fails as the ECU's
    death (pid, signal), not as a pass on the vehicle's fallback, and within the window plus 1 s of wall."""
    with Rig(RigConfig(PANIC), workdir=tmp_path) as rig:
        rig.run_until(0.02)
        pid = rig.ecu_child.proc.pid
        os.kill(pid, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(ParticipantFailure, match=rf"ECU process \(pid {pid}\) was killed by signal 9"):
            rig.assert_never(sig("BrakeCmd.AbsActive") == 5, for_s=0.5)
        assert time.monotonic() - t0 < 1.0


@pytest.mark.parametrize("plant", ["vehicle", "stimulus"])
def test_a_silent_ecu_fails_within_a_second_with_either_node(tmp_path, plant):
    """An ECU build that sends nothing after 20 cycles: the lockstep clock gives up after one answer timeout and
    the check fails naming the silence, on the vehicle and on the stimulus node alike."""
    cfg = RigConfig(PANIC, bus="virtual", plant=plant, ecu_build=f"{BUILDS}:SilentEcu")
    with Rig(cfg, workdir=tmp_path) as rig:
        t0 = time.monotonic()
        with pytest.raises(ParticipantFailure, match=r"ECU fell silent: it ran its cycle of period 2[01] "
                                                     r"\(0\.02\d s\) but sent no BrakeCmd"):
            rig.assert_always(sig("BrakeCmd.EcuMode") != EcuMode.FAIL_SAFE, for_s=0.5)
        assert time.monotonic() - t0 < 0.5 + 1.0
        assert rig.now_s == pytest.approx(0.02, abs=0.0015)
    if plant == "vehicle":  # the vehicle's fallback is an event of its own
        assert any(e.who == "vehicle" and "fallback" in e.what for e in rig.events), rig.events


def test_a_silent_ecu_fails_a_replay_within_a_second(tmp_path):
    with Rig(RigConfig(ICE_PATCH, bus="virtual"), workdir=tmp_path / "ref") as rig:
        rig.run_for(0.3)
        log = rig.write_log(tmp_path / "ref.log")
    t0 = time.monotonic()
    with pytest.raises(ParticipantFailure, match=r"ECU fell silent: it ran its cycle of period 20 \(0\.020 s\) "
                                                 r"but sent no BrakeCmd .*last BrakeCmd at 0\.019 s"):
        replay(log, config=ICE_PATCH, bus="virtual", ecu_build=f"{BUILDS}:SilentEcu", workdir=tmp_path / "rep")
    assert time.monotonic() - t0 < 1.0 + 1.0  # one answer timeout, and the ECU's start


def test_a_gap_in_the_checked_frame_is_no_data(tmp_path):
    """assert_always over a window in which the checked frame stops: not a pass on its last value, a failure
    naming the frame and the gap."""
    with Rig(RigConfig(PANIC, bus="virtual"), workdir=tmp_path) as rig:
        rig.run_until(0.1)
        rig.frame("VehicleTruth").stop()
        with pytest.raises(AssertionError, match=r"not judged: no data from VehicleTruth between 0\.100 and "
                                                 r"0\.200 s \(simulated time, lockstep\): \d+\.\d ms without a "
                                                 r"frame, more than 2 cycles of 10 ms"):
            rig.assert_always(sig("VehicleTruth.TorqueApplied_Nm") >= 0, for_s=0.1)


def test_a_monitor_that_saw_nothing_fails(tmp_path):
    with Rig(RigConfig(PANIC, bus="virtual"), workdir=tmp_path) as rig:
        rig.frame("WheelSpeed").stop()
        rig.monitor_e2e("WheelSpeed")
        rig.run_for(0.05)
        with pytest.raises(AssertionError, match=r"E2E errors on WheelSpeed .*NO_DATA 1.*no frame seen in "
                                                 r"0\.000\.\.0\.0\d\d s"):
            rig.check_monitors()


# ---------------------------------------------------------------------------------------------- replay
def _recorded(tmp_path_factory, *mode: str):
    out = tmp_path_factory.mktemp("run")
    scen = out / "short.toml"
    scen.write_text(ICE_PATCH.read_text().replace("initial_speed_mps = 15.0", "initial_speed_mps = 5.0")
                    .replace("max_time_s = 10.0", "max_time_s = 1.2"))
    proc = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "run", str(scen), *mode, "--out",
                           str(out / "run"), "--no-figures"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return scen, out / "run" / "bus.log"


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """A short lockstep run of `abs-hil run` on the default bus, with its bus.log."""
    return _recorded(tmp_path_factory, "--lockstep")


@pytest.fixture(scope="module")
def recorded_realtime_run(tmp_path_factory):
    """The same run in real time: its bus.log has the 1 ms timing a real-time replay reproduces (a lockstep log's
    timestamps are those of a run many times faster than real time)."""
    return _recorded(tmp_path_factory)


def test_replay_of_a_runs_own_log_is_bit_identical(recorded_run):
    scen, log = recorded_run
    rec = read_log(log)
    assert rec.wheel and all(a is not None for a in rec.answers)
    res = replay(log, config=scen, bus="virtual")
    assert res.bit_identical and res.ok, res.summary()
    assert [bytes(m.data) for m in res.replayed] == [bytes(rec.brake[a].data) for a in rec.answers]


def test_read_log_takes_asc_and_blf_alike(recorded_run, tmp_path):
    """The run's bus.asc, and a BLF written from it, give the same WheelSpeed/BrakeCmd streams as bus.log."""
    import can

    _, log = recorded_run
    ref = read_log(log)
    asc = read_log(log.with_suffix(".asc"))
    blf_path = tmp_path / "bus.blf"
    with can.BLFWriter(str(blf_path)) as w, can.LogReader(str(log)) as r:
        for msg in r:
            w.on_message_received(msg)
    blf = read_log(blf_path)
    for other in (asc, blf):
        assert [bytes(m.data) for m in other.wheel] == [bytes(m.data) for m in ref.wheel]
        assert [bytes(m.data) for m in other.brake] == [bytes(m.data) for m in ref.brake]
        assert other.answers == ref.answers


def test_replay_into_a_changed_calibration_reports_frame_by_frame(recorded_run, tmp_path):
    scen, log = recorded_run
    res = replay(log, config=scen, bus="virtual", ecu_overrides={"controller": {"target_slip": 0.3}})
    assert not res.bit_identical and not res.ok
    rec = read_log(log)
    # independent check: decode both streams and list the frames whose torque differs
    m = dbc.message("BrakeCmd")
    differ = [i for i, a in enumerate(rec.answers) if m.decode(bytes(rec.brake[a].data))["BrakeTorqueCmd_Nm"]
              != m.decode(bytes(res.replayed[i].data))["BrakeTorqueCmd_Nm"]]
    listed = sorted({d.index for d in res.differences if d.signal == "BrakeTorqueCmd_Nm"})
    assert listed == differ and differ
    d0 = next(d for d in res.differences if d.signal == "BrakeTorqueCmd_Nm")
    assert f"frame {d0.index} at {d0.index * 0.001:.3f} s: BrakeTorqueCmd_Nm recorded" in res.summary()
    # a tolerance wide enough for the change accepts it
    wide = replay(log, config=scen, bus="virtual", ecu_overrides={"controller": {"target_slip": 0.3}},
                  tolerances=__import__("plant_hil.testing.replay", fromlist=["Tolerances"]).Tolerances(
                      {"BrakeTorqueCmd_Nm": 4000.0}))
    assert wide.ok


def test_replay_cli_exit_codes(recorded_run, tmp_path):
    scen, log = recorded_run
    base = [sys.executable, "-m", "plant_hil.cli.main", "replay", str(log), "--config", str(scen), "--bus", "virtual"]
    same = subprocess.run(base + ["--report", str(tmp_path / "r.json")], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert same.returncode == 0 and "bit-identical" in same.stdout, same.stdout + same.stderr
    assert json.loads((tmp_path / "r.json").read_text())["bit_identical"] is True
    ov = tmp_path / "ov.toml"
    ov.write_text("[controller]\ntarget_slip = 0.3\n")
    diff = subprocess.run(base + ["--ecu-override", str(ov), "--show", "2"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert diff.returncode == 1 and "BrakeTorqueCmd_Nm recorded" in diff.stdout, diff.stdout + diff.stderr
    bad = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "replay", str(tmp_path / "none.log")],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no such log file" in bad.stderr


# ---------------------------------------------------------------------------------------------- real time
def test_realtime_rig_with_the_vehicle_and_a_stimulus(tmp_path):
    """Real time on the default bus: waits on wall time (functional; no timing asserted on this shared VM)."""
    with Rig(RigConfig(PANIC, mode="realtime"), workdir=tmp_path / "v") as rig:
        hit = rig.wait_for(sig("BrakeCmd.AbsActive") == 1, within_s=10.0)
        assert hit.time_s > 0  # not in the pre-roll (negative rig time), which cruises without a brake demand
        rig.wait_for(sig("VehicleTruth.SimTime_s") > 0.05, within_s=10.0)
    with Rig(RigConfig(PANIC, mode="realtime", plant="stimulus"), workdir=tmp_path / "s") as rig:
        rig.wait_for(sig("BrakeCmd.EcuMode") == EcuMode.ACTIVE, within_s=10.0)
        rig.set("WheelSpeed.SensorStatus", 0)
        rig.wait_for(sig("BrakeCmd.EcuMode") == EcuMode.FAIL_SAFE, within_s=10.0)


# ---------------------------------------------------------------------------------------------- teardown
INNER = '''
import json, os, time
from pathlib import Path
from plant_hil.testing import sig

OUT = Path(os.environ["ABS_TEARDOWN_OUT"])
SCEN = {scen!r}


def _record(rig, host):
    OUT.write_text(json.dumps({{"pids": rig.pids() + host.pids(), "pytest": os.getpid()}}))


def test_fails(abs_rig, abs_bus):
    rig = abs_rig(SCEN)
    _record(rig, abs_bus)
    go = Path(os.environ["ABS_TEARDOWN_GO"])
    for _ in range(600):  # the outer test looks at the live rig first
        if go.exists():
            break
        time.sleep(0.1)
    rig.wait_for(sig("BrakeCmd.AbsActive") == 5, within_s=0.02)


def test_interrupted(abs_rig, abs_bus):
    rig = abs_rig(SCEN)
    _record(rig, abs_bus)
    rig.run_for(0.5)
    for _ in range(600):  # the outer test looks at the live rig, then interrupts us here (Ctrl-C)
        time.sleep(0.1)
'''


def _tree_listeners(pid: int) -> set[tuple]:
    socks = bound_sockets()
    return {socks[i] for p in _descendants(pid) for i in _socket_inodes(p) if i in socks}


def _bus_sockets(bus_dir: Path) -> set[str]:
    return {p.name for p in bus_dir.rglob("*") if p.is_socket()} if bus_dir.exists() else set()


@pytest.mark.parametrize("bus", ["unixdgram", "remote"])
@pytest.mark.parametrize("how", ["fails", "interrupted"])
def test_teardown_leaves_no_process_and_no_socket(tmp_path, how, bus):
    """After a failing or an interrupted test: no rig process left, nothing bound -- on the default bus (Unix
    datagram sockets in the bus directory) and on the remote bus (a TCP server)."""
    test_file = tmp_path / "test_inner.py"
    test_file.write_text(textwrap.dedent(INNER.format(scen=str(PANIC))))
    out = tmp_path / "rig.json"
    go = tmp_path / "go"
    bus_dir = Path(tempfile.mkdtemp(prefix="abs-cb-", dir="/tmp"))  # short: a socket path holds 107 bytes
    env = dict(os.environ, ABS_TEARDOWN_OUT=str(out), ABS_TEARDOWN_GO=str(go), PYTHONDONTWRITEBYTECODE="1",
               ABS_CANBUS_DIR=str(bus_dir))
    proc = subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(test_file),
                             "-k", f"test_{how}", "--abs-bus", bus, "--basetemp", str(tmp_path / "base")],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert out.exists(), proc.communicate(timeout=30)[0]
        time.sleep(0.3)
        listening = _tree_listeners(proc.pid)
        rec = json.loads(out.read_text())
        assert rec["pids"] and all(alive(p) for p in rec["pids"])  # the ECU process (and the remote bus server)
        if bus == "remote":
            assert len(rec["pids"]) >= 2, "the remote bus has a server process"
            assert listening, "the remote bus should have a server listening while the rig runs"
        else:
            assert _bus_sockets(bus_dir), "the rig's participants bind their sockets in the bus directory"
        if how == "interrupted":
            proc.send_signal(signal.SIGINT)
        go.touch()
        text = proc.communicate(timeout=60)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == (1 if how == "fails" else 2), text
    assert ("BrakeCmd.AbsActive == 5: expected within 0.020 s" in text) if how == "fails" else ("KeyboardInterrupt" in text)
    deadline = time.monotonic() + 5
    while any(alive(p) for p in rec["pids"]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in rec["pids"] if alive(p)]
    still = set(bound_sockets().values()) & listening
    assert not still, f"still bound after the test: {still}"
    left = _bus_sockets(bus_dir)
    shutil.rmtree(bus_dir, ignore_errors=True)
    assert not left, f"sockets left in the bus directory: {left}"


def test_replay_in_real_time_at_the_logs_timing(recorded_realtime_run):
    """Real time: the frames leave at the log's own relative times; answers are paired by their counter echo
    (functional: the ECU's asynchronous answers differ from lockstep's, so no equality is asserted)."""
    scen, log = recorded_realtime_run
    rec = read_log(log, by_echo=True)
    t = time.monotonic()
    res = replay(log, config=scen, mode="realtime")
    wall = time.monotonic() - t
    assert res.mode == "realtime" and res.wheel_frames == len(rec.wheel)
    # an ECU cycle answers only the newest of the frames it drained: on this shared VM 40-60 % were answered
    assert res.replayed_answers >= 0.2 * res.wheel_frames, res.summary(3)
    assert wall >= rec.duration_s  # it did not go faster than the log


def test_cycle_time_monitor_counts_the_fault_units_dropped_and_delayed_frames_exactly(tmp_path):
    """The rig's fault-insertion unit (plant_hil.nodes.link_faults, seeded) drops and jitters the vehicle's WheelSpeed
    frames in lockstep: the monitor's count equals the one predicted from the path's own per-frame record
    (delay drawn per frame in whole periods, -1 = dropped; FIFO: never before the frame sent before it)."""
    from plant_hil.nodes.link_faults import delay_periods

    faults = {"sensor_path": {"delay_ms": 1.0, "jitter": "uniform", "jitter_ms": 1.0, "drop_probability": 0.05,
                              "seed": 11}}
    with Rig(RigConfig(PANIC, bus="virtual", link_faults=faults), workdir=tmp_path) as rig:
        mon = rig.monitor_cycle_time("WheelSpeed", tolerance=0.1)
        rig.run_for(0.3)
        path = rig.node.links.sensor
        period_ns = round(rig.period_s * 1e9)
        released, last = [], -1
        for i in range(min(path.pushed, len(path.delays_ns))):
            d = path.delays_ns[i]
            if d < 0:
                continue  # dropped
            last = max(i + delay_periods(d, period_ns), last)
            released.append(last)
        released = [k for k in released if k < round(rig.now_s / rig.period_s)]  # on the wire by now
        expected = sum(1 for a, b in zip(released, released[1:]) if b - a != 1)
        assert path.dropped >= 5 and expected >= 10
        assert mon.count == expected
        assert mon.frames_seen == len(released)
