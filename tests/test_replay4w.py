"""Log replay of the four-wheel rig: a recorded four-wheel run's sensor frames (WheelSpeedFront / Rear /
Inertial, period by period) into the four-channel ECU, its BrakePressureCmd answers against the recorded ones."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest

from ecu.comms import dbc
from plant_hil.testing.replay import Tolerances, replay
from plant_hil.testing.replay_log import FOUR_WHEEL, QUARTER_CAR, ReplayError, read_log

REPO = Path(__file__).resolve().parents[1]
SHORT_4W = """name = "short4w"
vehicle = "four_wheel"
[run]
initial_speed_mps = 8.0
max_time_s = 1.6
[road]
by = "time"
[[road.segments]]
start = 0.0
mu_peak = 0.2
surface = "dry"
"""


@pytest.fixture(scope="module")
def recorded_4w(tmp_path_factory):
    """A short four-wheel lockstep run of `abs-hil run` on the default bus (ABS regulating on mu 0.2)."""
    out = tmp_path_factory.mktemp("run4w")
    scen = out / "short4w.toml"
    scen.write_text(SHORT_4W)
    proc = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "run", str(scen), "--lockstep", "--out",
                           str(out / "run"), "--no-figures"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return scen, out / "run" / "bus.log"


def test_a_four_wheel_log_reads_as_periods_of_its_sensor_frames(recorded_4w):
    _, log = recorded_4w
    rec = read_log(log)
    assert rec.kind is FOUR_WHEEL and len(rec.wheel) == len(rec.periods) > 1000
    names = {dbc.frame_id(n): n for n in FOUR_WHEEL.sensors}
    with can.LogReader(str(log)) as r:
        sensors = [m for m in r if m.arbitration_id in names]
    # every sensor frame of the log is in exactly one period, in log order, each period led by WheelSpeedFront
    first = next(i for i, m in enumerate(sensors) if names[m.arbitration_id] == "WheelSpeedFront")
    assert [bytes(m.data) for p in rec.periods for m in p] == [bytes(m.data) for m in sensors[first:]]
    assert all(names[p[0].arbitration_id] == "WheelSpeedFront" for p in rec.periods)
    rear = dbc.message("WheelSpeedRear")
    periods = [rear.decode(bytes(m.data))["RigPeriod"] for p in rec.periods for m in p
               if names[m.arbitration_id] == "WheelSpeedRear"]
    assert periods == list(range(periods[0], periods[0] + len(periods)))  # one Rear frame per period, no gap
    inertial = sum(1 for p in rec.periods for m in p if names[m.arbitration_id] == "Inertial")
    assert abs(inertial - len(rec.periods) / 10) <= 1  # the inertial sensor's 10 ms
    assert all(a is not None for a in rec.answers)


def test_replay_of_a_four_wheel_runs_own_log_is_bit_identical(recorded_4w):
    scen, log = recorded_4w
    rec = read_log(log)
    res = replay(log, config=scen, bus="virtual")
    assert res.bit_identical and res.ok, res.summary()
    assert [bytes(m.data) for m in res.replayed] == [bytes(rec.brake[a].data) for a in rec.answers]
    assert "WheelSpeedFront frames" in res.summary() and "BrakePressureCmd stream bit-identical" in res.summary()


def test_replay_into_a_changed_four_channel_calibration_reports_frame_by_frame(recorded_4w):
    scen, log = recorded_4w
    res = replay(log, config=scen, bus="virtual", ecu_overrides={"abs": {"front_strategy": "select_low"}})
    assert not res.bit_identical and not res.ok
    rec = read_log(log)
    m = dbc.message("BrakePressureCmd")
    fields = FOUR_WHEEL.tolerance_signals
    differ = sorted({i for i, a in enumerate(rec.answers) for f in fields
                     if m.decode(bytes(rec.brake[a].data))[f] != m.decode(bytes(res.replayed[i].data))[f]})
    assert sorted({d.index for d in res.differences if d.signal in fields}) == differ and differ
    wide = replay(log, config=scen, bus="virtual", ecu_overrides={"abs": {"front_strategy": "select_low"}},
                  tolerances=Tolerances.exact(FOUR_WHEEL, 250.0))
    assert wide.ok, wide.summary(3)


def test_what_a_four_wheel_replay_refuses_it_says(recorded_4w, tmp_path):
    scen, log = recorded_4w
    with pytest.raises(ReplayError, match=r"a four_wheel log \(WheelSpeedFront frames\), but the calibration "
                                          r"paper is a quarter_car scenario"):
        replay(log, config="paper", bus="virtual")
    with pytest.raises(ReplayError, match=r"\['BrakeTorqueCmd_Nm'\] are not signals of BrakePressureCmd"):
        replay(log, config=scen, bus="virtual", tolerances=Tolerances.exact(QUARTER_CAR))
    mixed = tmp_path / "mixed.log"
    with can.LogReader(str(log)) as r, can.Logger(str(mixed)) as w:
        for i, msg in enumerate(r):
            w.on_message_received(msg)
            if i == 5:
                w.on_message_received(can.Message(arbitration_id=dbc.frame_id("WheelSpeed"), is_extended_id=False,
                                                  data=bytes(8), timestamp=msg.timestamp))
    with pytest.raises(ReplayError, match=r"holds both rigs' sensor frames \(WheelSpeed, WheelSpeedFront\)"):
        read_log(mixed)


def test_replay_cli_takes_a_four_wheel_log(recorded_4w, tmp_path):
    scen, log = recorded_4w
    base = [sys.executable, "-m", "plant_hil.cli.main", "replay", str(log), "--config", str(scen), "--bus", "virtual"]
    same = subprocess.run(base + ["--report", str(tmp_path / "r.json")], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert same.returncode == 0 and "BrakePressureCmd stream bit-identical" in same.stdout, same.stdout + same.stderr
    assert json.loads((tmp_path / "r.json").read_text())["bit_identical"] is True
    ov = tmp_path / "ov.toml"
    ov.write_text('[abs]\nfront_strategy = "select_low"\n')
    diff = subprocess.run(base + ["--ecu-override", str(ov), "--show", "2"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert diff.returncode == 1 and "_bar recorded" in diff.stdout, diff.stdout + diff.stderr
    tol = subprocess.run(base + ["--ecu-override", str(ov), "--pressure-tol-bar", "250"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert tol.returncode == 0, tol.stdout + tol.stderr
