"""Fault files on the four-wheel rig: the injector on the four-channel ECU's frames (WheelSpeedFront,
WheelSpeedRear, Inertial, BrakePressureCmd; its clock on VehicleTruth4W), each corruption kind rejected by its
cause, lockstep runs whose every copy is rejected and whose stop is the clean one, a kill -9 of the ECU, and a
file written for the other vehicle's frames refused before anything starts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fault_util import EXPECTED, drive, reject_counts

from ecu.comms import codec
from plant_hil import data
from plant_hil.cli.main import main
from plant_hil.faults.config import load_fault_plan, plan_from_mapping
from plant_hil.faults.injector import Injector
from plant_hil.faults.vehicle_frames import FOUR_WHEEL, VehicleMismatch
from plant_hil.nodes.link_faults import link_faults_from_mapping
from plant_hil.runs.results import read_trace
from plant_hil.runs.runner import RunOptions, run

SCENARIO_4W = data.folder("scenario") / "paper_4w.toml"
SHIPPED_4W = data.folder("faults") / "corrupt_frames_4w.toml"
OUTAGE = data.folder("faults") / "sensor_outage.toml"


def _genuine(frame: str, k: int):
    c = k & 0x0F
    enc = codec.frame_codec(frame).encode
    if frame == "WheelSpeedFront":
        return enc((90.0 + 0.01 * k, 90.5, 80.0, True, True, True, c))
    if frame == "WheelSpeedRear":
        return enc((91.0, 91.5 - 0.01 * k, True, True, k & 0xFFFF, c))
    if frame == "Inertial":
        return enc((-7.5 + 0.001 * k, 0.02, 0.003, True, c))
    return enc((60.0 + k % 50, 61.0, 30.0, 31.0, True, 1, c, c, True))  # BrakePressureCmd


def _drive(table: dict, frame: str):
    """A genuine stream of ``frame`` and the injector's copies into one receiver, the sim clock on VehicleTruth4W."""
    truth = codec.frame_codec("VehicleTruth4W").encode
    return drive(table, frame, lambda k: _genuine(frame, k),
                 lambda k: truth((k * 1e-3, 25.0, 0.0, 0.0, 0.0, False)), vehicle="four_wheel")


@pytest.mark.parametrize("frame", FOUR_WHEEL.e2e)
@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_each_fault_kind_on_the_four_wheel_frames_is_rejected_by_its_cause(kind, frame):
    extra, per_copy = EXPECTED[kind]
    rx, inj, accepted, genuine = _drive({"seed": 3, "corrupt": [{"frame": frame, "kind": kind, "every_n": 10,
                                                                  **extra}]}, frame)
    sent = inj.report()["sent"][0]["sent"]
    assert inj.report()["vehicle"] == "four_wheel" and sent >= 190
    assert reject_counts(rx) == {cause: n * sent for cause, n in per_copy.items()}
    assert set(accepted) <= genuine  # no copy got through


def test_the_injectors_clock_on_the_four_wheel_rig_is_vehicle_truth_4w():
    inj = Injector(plan_from_mapping({"corrupt": [{"frame": "WheelSpeedFront", "kind": "bad_crc", "every_n": 1,
                                                   "start_s": 1.0, "stop_s": 1.1}]}, source="<test>"))
    assert inj.frames is FOUR_WHEEL  # the vehicle of the frames the plan names
    assert inj.listen_frames() == ["VehicleTruth4W", "WheelSpeedFront"]
    truth = codec.frame_codec("VehicleTruth4W").encode
    sent = 0
    for k in range(2000):
        t = k * 1e-3
        if k % 10 == 0:
            inj.on_frame(truth((t, 25.0, 0.0, 0.0, 0.0, False)), t)
        sent += len(inj.on_frame(_genuine("WheelSpeedFront", k), t))
    assert sent == 100  # the window 1.0..1.1 s of simulated time: one copy per 1 ms frame


def test_a_plan_mixing_the_two_vehicles_frames_is_refused_naming_both():
    with pytest.raises(ValueError, match=r"quarter car's \['WheelSpeed'\] and the four-wheel rig's "
                                         r"\['BrakePressureCmd'\]"):
        plan_from_mapping({"corrupt": [{"frame": "WheelSpeed", "kind": "bad_crc", "every_n": 3},
                                       {"frame": "BrakePressureCmd", "kind": "bad_crc", "every_n": 3}]},
                          source="<test>")
    with pytest.raises(VehicleMismatch, match="a quarter car scenario's loop is WheelSpeed, BrakeCmd"):
        Injector(load_fault_plan(SHIPPED_4W), "quarter_car")


@pytest.mark.parametrize("scenario,faults,names", [
    ("paper_4w", "corrupt_frames", "WheelSpeedFront, WheelSpeedRear, Inertial, BrakePressureCmd"),
    ("paper", "corrupt_frames_4w", "WheelSpeed, BrakeCmd")], ids=["quarter-car file", "four-wheel file"])
def test_a_fault_file_for_the_other_vehicle_exits_2_before_anything_starts(tmp_path, capsys, scenario, faults,
                                                                           names):
    out = tmp_path / "out"
    assert main(["run", scenario, "--lockstep", "--faults", faults, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "field 'frame'" in err and names in err, err
    assert not (out / "ecu").exists()


# ------------------------------------------------------------------------------------------ lockstep runs
@pytest.fixture(scope="module")
def short_4w(tmp_path_factory) -> Path:
    """paper_4w cut at 2.6 s: 1 s of unbraked rolling, then 1.6 s of ABS (every fault window below lies in it)."""
    path = tmp_path_factory.mktemp("sc4w") / "short_4w.toml"
    text = SCENARIO_4W.read_text()
    assert "max_time_s" not in text.split("[run]", 1)[1].split("[", 1)[0]
    path.write_text(text.replace("[run]\n", "[run]\nmax_time_s = 2.6\n", 1))
    return path


def _lockstep(scenario: Path, out: Path, faults: Path | None, record: bool = False) -> dict:
    return run(RunOptions(scenario_path=scenario, out=out, bus="unixdgram", mode="lockstep", figures=False,
                          progress=False, record=record, faults=faults))


@pytest.fixture(scope="module")
def clean_4w(short_4w, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean4w")
    s = _lockstep(short_4w, out, None)
    assert s["fallback_periods"] == 0 and s["vehicle"] == "four_wheel"
    s["out"] = out
    return s


def _reports(out: Path) -> tuple[dict, dict, dict]:
    ecu = json.loads((out / "ecu" / "ecu_report.json").read_text())["counters"]
    veh = json.loads((out / "vehicle" / "vehicle_report.json").read_text())["frames"]
    inj = json.loads((out / "injector" / "injector_report.json").read_text())
    return ecu, veh, inj


def test_every_copy_on_the_four_wheel_frames_is_rejected_and_the_stop_is_the_clean_one(short_4w, clean_4w,
                                                                                       tmp_path):
    """Every kind but stuck_counter (whose copies E2E cannot always tell from genuine ones) on all four frames,
    and a babbling node: the trace of the stop is the clean run's, bit for bit."""
    kinds = {k: e for k, (e, _) in EXPECTED.items()}
    tables = [{"frame": f, "kind": k, "every_n": n, **extra}
              for i, f in enumerate(FOUR_WHEEL.e2e) for n, (k, extra) in enumerate(kinds.items(), start=3 + i)]
    lines = ["seed = 5"]
    for t in tables:
        lines.append("[[corrupt]]")
        lines += [f"{key} = {json.dumps(v)}" for key, v in t.items()]
    lines += ["[[babble]]", 'frame = "WheelSpeedFront"', "rate_hz = 1000.0", "start_s = 1.5", "stop_s = 1.7"]
    f = tmp_path / "all_4w.toml"
    f.write_text("\n".join(lines) + "\n")
    s = _lockstep(short_4w, tmp_path / "run", f)
    ecu, veh, inj = _reports(tmp_path / "run")
    copies = {fr: sum(x["sent"] for x in inj["sent"] if x["frame"] == fr) for fr in FOUR_WHEEL.e2e}
    sensor_copies = copies["WheelSpeedFront"] + copies["WheelSpeedRear"] + copies["Inertial"]
    babble = [x["sent"] for x in inj["sent"] if x["kind"] == "babble"]
    assert min(copies.values()) > 30 and babble == [200]  # 1 kHz for 0.2 s of simulated time
    genuine = 2 * veh["wheel_speed_sent"] + inj["frames_seen"]["Inertial"]
    assert ecu["rejected_frames"] == sensor_copies and ecu["accepted_frames"] == genuine
    assert veh["command_rx_rejected"] == copies["BrakePressureCmd"]
    assert veh["command_rx_accepted"] == ecu["cycles"] and s["fallback_periods"] == 0
    assert all(t["lost"] == 0 for t in ecu["counter_tracker"].values())
    for key in ("final_speed_mps", "reference_speed_error_max", "switches_per_wheel"):
        assert s[key] == clean_4w[key], key
    ours, theirs = (read_trace(d / "vehicle", "vehicle_trace.csv") for d in (tmp_path / "run", clean_4w["out"]))
    assert ours.keys() == theirs.keys() and len(ours["time_s"]) > 2000
    for col in ours:  # the car's whole motion, every period
        assert (ours[col] == theirs[col]).all(), col


def test_the_shipped_four_wheel_file_runs_and_every_copy_is_counted(short_4w, clean_4w, tmp_path):
    s = _lockstep(short_4w, tmp_path / "run", SHIPPED_4W)
    ecu, veh, inj = _reports(tmp_path / "run")
    sensor_copies = sum(x["sent"] for x in inj["sent"] if x["frame"] != "BrakePressureCmd")
    # a stuck_counter copy may be taken in place of the genuine frame with its counter (then that one is
    # rejected): the sum holds either way, and no frame is used that the vehicle did not send
    assert ecu["accepted_frames"] + ecu["rejected_frames"] == (2 * veh["wheel_speed_sent"]
                                                               + inj["frames_seen"]["Inertial"] + sensor_copies)
    assert veh["command_rx_rejected"] == sum(x["sent"] for x in inj["sent"] if x["frame"] == "BrakePressureCmd")
    assert s["fallback_periods"] == 0 and abs(s["final_speed_mps"] - clean_4w["final_speed_mps"]) <= 0.05
    ours, theirs = (read_trace(d / "vehicle", "vehicle_trace.csv") for d in (tmp_path / "run", clean_4w["out"]))
    assert abs(ours["distance_m"][-1] - theirs["distance_m"][-1]) <= 0.05


def test_a_sensor_outage_is_fail_safe_while_it_lasts_then_abs_regulates_again(short_4w, clean_4w, tmp_path):
    """The shipped sensor_outage (every sensor frame lost for 30 ms from 2 s on): the ECU fails safe after its
    timeout and the vehicle brakes on the driver's pressure, until the frames are back and the receive check
    follows their counters again; then ABS regulates in normal mode. The frames' DTCs are stored, no sensor's
    (a missing frame is a comm fault that ends, not a broken sensor)."""
    s = _lockstep(short_4w, tmp_path / "run", OUTAGE)
    outage = link_faults_from_mapping(dict(load_fault_plan(OUTAGE).path_tables)).sensor_path
    start, end = outage.outage_start_s, outage.outage_start_s + outage.outage_s
    tr = read_trace(tmp_path / "run", "trace.csv")
    t = tr["time_s"]
    fb = tr["fallback_active"] > 0.5
    assert s["fallback_periods"] == int(fb.sum()) > 0 and start <= s["first_fallback_s"] < end
    # back within the resync (3 frames) and the supervision's recovery (20 cycles), with margin
    assert not fb[t >= end + 0.05].any()
    after = t >= end + 0.1
    assert (tr["degraded"][after] == 0).all() and (tr["ecu_mode"][after] == int(codec.EcuMode.ACTIVE)).all()
    assert s["degraded_max"] == 3 and not any(s["sensor_fault"].values()) and not s["inertial_fault"]
    dtcs = json.loads((tmp_path / "run" / "ecu_nvm" / "dtc_memory.json").read_text())["data"]["dtcs"]
    confirmed = {int(n) for n, d in dtcs.items() if d["status"] & 0x08}
    assert {0xD41587, 0xD41687, 0xD41787} <= confirmed  # U1415-87, U1416-87, U1417-87: the three frames missing
    # no sensor's DTC: C0035-31 .. C0050-31, C0196-29, and the quarter car's C0031-31 / -29
    assert not confirmed & {0x403531, 0x404031, 0x404531, 0x405031, 0x419629, 0x403131, 0x403129}
    assert not any(d["status"] & 0x01 for d in dtcs.values())  # none failed at the end: the frames are back
    # the stop goes on as the clean one's: 55 ms on the driver's pressure cost far less than a stop without ABS
    ours, theirs = (read_trace(d / "vehicle", "vehicle_trace.csv") for d in (tmp_path / "run", clean_4w["out"]))
    assert abs(ours["distance_m"][-1] - theirs["distance_m"][-1]) <= 0.01 * theirs["distance_m"][-1]


def test_kill_9_of_the_four_channel_ecu_leaves_the_vehicle_braking_conventionally(short_4w, clean_4w, tmp_path):
    f = tmp_path / "kill.toml"
    f.write_text('clock = "sim"\n[[events]]\nat_s = 2.0\naction = "kill_ecu"\n')
    s = _lockstep(short_4w, tmp_path / "run", f, record=True)
    tr = read_trace(tmp_path / "run" / "vehicle", "vehicle_trace.csv")
    fb = tr["fallback_active"] > 0.5
    assert s["fallback_periods"] == int(fb.sum()) > 0
    assert s["first_fallback_s"] >= 2.0 and not fb[tr["time_s"] < 2.0].any()
