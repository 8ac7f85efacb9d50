"""The bus contract (dbc/abs.dbc) against what the vehicle and the ECU need."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from ecu.comms import codec, dbc, e2e

# Vehicle figures the contract must carry (docs/sources.md: CommonRoad vehicle 2, MathWorks limits).
V0_MPS = 40.0
WHEEL_RADIUS_M = 0.344
BRAKE_LIMIT_NM = 2000.0
G_MPS2 = 9.81
MU_MIN_BANK = 0.2  # smallest road of the model bank {0.2, 0.5, 0.7, 0.9}

# Four-wheel figures: the same vehicle's wheel at v0, a brake line's pressure (reference/FACTS.md), the
# accelerometer and yaw-rate spans an ESC cluster reports on a split-mu stop.
MAX_PRESSURE_BAR = 200.0
ACCEL_SPAN_MPS2 = 15.0
YAW_SPAN_RADPS = 1.5

QUARTER_CONTROL = ("WheelSpeed", "BrakeCmd")
FOUR_WHEEL_CONTROL = ("WheelSpeedFront", "WheelSpeedRear", "BrakePressureCmd", "Inertial")
CONTROL_FRAMES = QUARTER_CONTROL + FOUR_WHEEL_CONTROL
ONE_MS_FRAMES = ("WheelSpeed", "BrakeCmd", "WheelSpeedFront", "WheelSpeedRear", "BrakePressureCmd")
QUARTER_FRAMES = {"WheelSpeed", "BrakeCmd", "EcuStatus", "EcuModelDebug", "VehicleTruth", "EcuSwitchEvent"}
FOUR_WHEEL_FRAMES = {"WheelSpeedFront", "WheelSpeedRear", "BrakePressureCmd", "Inertial", "AbsWheelSpeeds",
                     "AbsVehicleState", "AbsWheelStatus", "VehicleTruth4W"}
FD_FRAMES = {"AbsWheelStatusFd"}  # CAN FD (VFrameFormat StandardCAN_FD): four-wheel rig on an FD bus only
EXPECTED_FRAMES = QUARTER_FRAMES | FOUR_WHEEL_FRAMES | FD_FRAMES | {"EcuTiming", "EcuRxDiag", "LockstepTick"}
TRUTH_FRAMES = ("VehicleTruth", "VehicleTruth4W")
MAX_LOAD = 0.80  # worst case per rig configuration, with a diagnostic transfer running
RIG_ONLY_FRAMES = {"LockstepTick"}  # lockstep runs only, never on a vehicle bus: not in the bus load
DIAG_FRAMES = {"EcuRxDiag": 0.100}  # slow diagnostics
ISOTP_FRAMES = {"DiagReqPhys", "DiagResp", "DiagReqFunc"}  # UDS over ISO-TP, on request (can-isotp packs them)
ISOTP_FD_FRAMES = {"DiagReqPhysFd", "DiagRespFd"}  # the same on a CAN FD bus (64-byte FD frames), any rig
XCP_FRAMES = {"XcpCmd", "XcpRes"}  # XCP on CAN, on request (ecu/xcp; DAQ packets counted in ecu/xcp/bus_budget.py)
XCP_FD_FRAMES = {"XcpCmdFd", "XcpResFd"}  # XCP on CAN FD (MAX_CTO = MAX_DTO = 64), on a CAN FD bus, any rig
ON_REQUEST_FD_FRAMES = ISOTP_FD_FRAMES | XCP_FD_FRAMES
ON_REQUEST_FRAMES = ISOTP_FRAMES | XCP_FRAMES
EVENT_FRAMES = {"EcuSwitchEvent"}  # sent on event; GenMsgCycleTime is their minimum interval
UNIT_BY_SUFFIX = {"_radps": "rad/s", "_mps": "m/s", "_mps2": "m/s^2", "_Nm": "Nm", "_us": "us", "_s": "s",
                  "_m": "m", "_bar": "bar", "_rad": "rad"}


@pytest.fixture(scope="module")
def db():
    return dbc.load_db()


def sig(frame: str, name: str):
    return dbc.message(frame).get_signal_by_name(name)


def test_frames_and_nodes(db):
    assert {m.name for m in db.messages} == EXPECTED_FRAMES | ON_REQUEST_FRAMES | ON_REQUEST_FD_FRAMES
    assert set(codec.frame_names()) == EXPECTED_FRAMES, "every DBC frame but the ISO-TP/XCP ones needs a codec layout"
    assert {n.name for n in db.nodes} == {"ECU", "VEHICLE", "DASH", "FAULT", "TESTER"}
    assert set(dbc.on_request_frames()) == ON_REQUEST_FRAMES
    assert set(dbc.on_request_frames(fd=True)) == ON_REQUEST_FRAMES | ON_REQUEST_FD_FRAMES
    assert dbc.message("XcpRes").senders == ["ECU"] and dbc.message("XcpCmd").senders == ["TESTER"]
    assert dbc.message("DiagResp").senders == ["ECU"]
    assert dbc.message("DiagReqPhys").senders == dbc.message("DiagReqFunc").senders == ["TESTER"]
    assert dbc.message("WheelSpeed").senders == ["VEHICLE"] and "ECU" in dbc.message("WheelSpeed").receivers
    assert dbc.message("BrakeCmd").senders == ["ECU"] and "VEHICLE" in dbc.message("BrakeCmd").receivers
    assert dbc.message("VehicleTruth").senders == ["VEHICLE"]
    for name in ("WheelSpeedFront", "WheelSpeedRear", "Inertial"):
        assert dbc.message(name).senders == ["VEHICLE"] and "ECU" in dbc.message(name).receivers, name
    # The four-wheel ECU never reads a true speed: the rig's truth frame is not addressed to it.
    assert dbc.message("VehicleTruth4W").senders == ["VEHICLE"] and "ECU" not in dbc.message("VehicleTruth4W").receivers
    for name in ("BrakePressureCmd", "AbsWheelSpeeds", "AbsVehicleState", "AbsWheelStatus", "AbsWheelStatusFd"):
        assert dbc.message(name).senders == ["ECU"] and {"VEHICLE", "DASH"} <= dbc.message(name).receivers, name
    assert dbc.message("LockstepTick").senders == ["VEHICLE"] and "ECU" in dbc.message("LockstepTick").receivers
    for name in ("EcuStatus", "EcuModelDebug", "EcuTiming", "EcuSwitchEvent", "EcuRxDiag"):
        assert dbc.message(name).senders == ["ECU"]
        assert {"VEHICLE", "DASH"} <= dbc.message(name).receivers


def test_classic_can_8_bytes_11_bit(db):
    for m in db.messages:
        assert not m.is_extended_frame and m.is_fd == (m.name in FD_FRAMES | ON_REQUEST_FD_FRAMES), m.name
        assert m.length == 8 or m.name in FD_FRAMES | ON_REQUEST_FD_FRAMES, m.name
        assert 0 <= m.frame_id <= 0x7FF, m.name
        assert m.comment, f"{m.name} has no comment"


def test_every_frame_has_a_cycle_time(db):
    for m in db.messages:
        assert m.cycle_time and m.cycle_time > 0, f"{m.name}: no GenMsgCycleTime"
        expected = ("OnEvent" if m.name in EVENT_FRAMES else "OnRequest" if m.name in ON_REQUEST_FRAMES | ON_REQUEST_FD_FRAMES
                    else "NoMsgSendType" if m.name in RIG_ONLY_FRAMES else "Cyclic")
        assert m.send_type == expected, m.name
    for name in ONE_MS_FRAMES:
        assert dbc.cycle_time_s(name) == 0.001, name
    for name in ISOTP_FRAMES | ISOTP_FD_FRAMES:
        assert dbc.cycle_time_s(name) == 0.001, name  # minimum interval within one transfer
    for name in XCP_FRAMES | XCP_FD_FRAMES:  # a command and its response every 2 ms: one frame per ms, as a transfer
        assert dbc.cycle_time_s(name) == 0.002, name
    for name in EXPECTED_FRAMES - set(ONE_MS_FRAMES) - set(DIAG_FRAMES) - RIG_ONLY_FRAMES:
        assert dbc.cycle_time_s(name) == 0.010, name
    assert dbc.cycle_time_s("LockstepTick") == dbc.cycle_time_s("WheelSpeed")  # one per vehicle period
    for name, cycle_s in DIAG_FRAMES.items():
        assert dbc.cycle_time_s(name) == cycle_s, name


def test_control_frames_have_the_lowest_ids(db):
    control = max(dbc.frame_id(n) for n in CONTROL_FRAMES)
    others = min(m.frame_id for m in db.messages if m.name not in CONTROL_FRAMES)
    assert control < others
    # Within a rig, a 1 ms frame out-prioritises the 10 ms inertial frame (rate monotonic), sensors before commands.
    assert max(dbc.frame_id(n) for n in ("WheelSpeedFront", "WheelSpeedRear")) < dbc.frame_id("BrakePressureCmd") \
        < dbc.frame_id("Inertial")
    # Rig-only truth must never out-prioritise anything the ECU sends.
    others = max(m.frame_id for m in db.messages if m.name not in TRUTH_FRAMES)
    assert min(dbc.frame_id(n) for n in TRUTH_FRAMES) > others


def test_existing_ids_are_kept():
    ids = {"WheelSpeed": 0x0C0, "BrakeCmd": 0x0C8, "EcuStatus": 0x300, "EcuSwitchEvent": 0x301, "EcuRxDiag": 0x310,
           "EcuModelDebug": 0x600, "EcuTiming": 0x610, "LockstepTick": 0x6E0, "DiagReqPhys": 0x6F0,
           "DiagResp": 0x6F8, "DiagReqFunc": 0x6FF, "VehicleTruth": 0x700}
    assert {n: dbc.frame_id(n) for n in ids} == ids


def test_rig_vehicle_attribute_names_each_frames_rig(db):
    assert dbc.rig_configurations() == ("QuarterCar", "FourWheel")
    rigs = {m.name: dbc.rig_vehicle(m.name) for m in db.messages}
    assert {n for n, r in rigs.items() if r == "QuarterCar"} == QUARTER_FRAMES
    assert {n for n, r in rigs.items() if r == "FourWheel"} == FOUR_WHEEL_FRAMES | FD_FRAMES
    shared = set(rigs) - QUARTER_FRAMES - FOUR_WHEEL_FRAMES - FD_FRAMES
    assert ON_REQUEST_FD_FRAMES <= shared  # the diagnostic and XCP links of every rig
    assert set(dbc.rig_frames("FourWheel")) == FOUR_WHEEL_FRAMES | shared - ON_REQUEST_FD_FRAMES  # Classical CAN
    assert set(dbc.rig_frames("FourWheel", fd=True)) == FOUR_WHEEL_FRAMES | FD_FRAMES | shared
    with pytest.raises(dbc.DbcError, match="Tractor"):
        dbc.rig_frames("Tractor")


def test_units_on_physical_signals(db):
    for m in db.messages:
        for s in m.signals:
            physical = s.is_float or s.scale != 1 or s.offset != 0
            if physical:
                assert s.unit, f"{m.name}.{s.name}: physical signal without unit"
            for suffix, unit in UNIT_BY_SUFFIX.items():
                if s.name.endswith(suffix):
                    assert s.unit == unit, f"{m.name}.{s.name}: unit {s.unit!r}, name says {unit!r}"
                    break


def raw_span(s):
    """Physical values the raw field can hold."""
    if s.is_float:
        return -3.4e38, 3.4e38
    lo_raw, hi_raw = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
    a, b = lo_raw * s.scale + s.offset, hi_raw * s.scale + s.offset
    return min(a, b), max(a, b)


def test_declared_ranges_fit_their_bit_fields(db):
    for m in db.messages:
        for s in m.signals:
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}: no [min|max]"
            lo, hi = raw_span(s)
            assert lo - 1e-9 <= s.minimum < s.maximum <= hi + 1e-9, f"{m.name}.{s.name}: [{s.minimum}|{s.maximum}] vs {lo}..{hi}"


def covers(frame, name, lo, hi, resolution=None):
    s = sig(frame, name)
    assert s.minimum <= lo and s.maximum >= hi, f"{frame}.{name} [{s.minimum}|{s.maximum}] must cover {lo}..{hi}"
    if resolution is not None:
        assert s.scale <= resolution + 1e-12, f"{frame}.{name}: resolution {s.scale} > {resolution}"


def test_ranges_cover_the_vehicle():
    covers("WheelSpeed", "VehicleSpeed_mps", 0, max(70.0, V0_MPS), 0.002)
    covers("WheelSpeed", "WheelSpeed_radps", 0, max(250.0, V0_MPS / WHEEL_RADIUS_M), 0.005)
    covers("WheelSpeed", "BrakeDemand_Nm", 0, 4000, 0.1)
    covers("BrakeCmd", "BrakeTorqueCmd_Nm", 0, 4000, 0.1)
    covers("VehicleTruth", "TorqueApplied_Nm", 0, BRAKE_LIMIT_NM)
    covers("VehicleTruth", "SimTime_s", 0, 600, 0.001)
    # Stop from v0 on the slipperiest road of the bank: v0^2 / (2 mu g) = 408 m.
    covers("VehicleTruth", "StopDistance_m", 0, max(500.0, V0_MPS**2 / (2 * MU_MIN_BANK * G_MPS2)), 0.01)
    covers("EcuStatus", "Slip", -0.5, 1.2, 1e-3)
    covers("EcuStatus", "SlipTarget", 0, 1.0, 1e-3)
    covers("EcuStatus", "MuHat", 0, 1.5)
    covers("VehicleTruth", "MuTrue", 0, 1.5)
    covers("VehicleTruth", "SlipTrue", -0.5, 1.2)
    covers("EcuModelDebug", "ThetaErr_est", -2, 2)
    covers("EcuStatus", "ActiveModel", 0, 4)
    covers("EcuModelDebug", "ModelIndex", 0, 4)
    for w in ("FL", "FR", "RL", "RR"):
        covers(f"WheelSpeed{'Front' if w[0] == 'F' else 'Rear'}", f"WheelSpeed{w}_radps",
               0, max(250.0, V0_MPS / WHEEL_RADIUS_M), 0.005)
        covers("BrakePressureCmd", f"PressureCmd{w}_bar", 0, MAX_PRESSURE_BAR, 0.1)
        covers("AbsWheelSpeeds", f"WheelSpeed{w}_mps", 0, 70.0, 0.01)
    covers("WheelSpeedFront", "MasterCylPressure_bar", 0, MAX_PRESSURE_BAR, 0.1)
    covers("Inertial", "AccelX_mps2", -ACCEL_SPAN_MPS2, ACCEL_SPAN_MPS2, 0.005)  # offset 0.05 m/s^2 resolvable
    covers("Inertial", "AccelY_mps2", -ACCEL_SPAN_MPS2, ACCEL_SPAN_MPS2, 0.005)
    covers("Inertial", "YawRate_radps", -YAW_SPAN_RADPS, YAW_SPAN_RADPS, 0.001)
    # The reference speed and its error target (1 % RMS from 5 m/s) must be resolvable on the bus.
    covers("AbsVehicleState", "RefSpeed_mps", 0, 70.0, 0.01 * 5.0 / 5)
    covers("AbsVehicleState", "RefAccel_mps2", -ACCEL_SPAN_MPS2, ACCEL_SPAN_MPS2, 0.01)
    covers("AbsVehicleState", "AccelOffset_mps2", -0.05, 0.05, 0.001)
    covers("AbsWheelStatus", "Slip", -0.5, 1.2, 1e-3)
    covers("AbsWheelStatus", "MuHat", 0, 1.5)
    covers("AbsWheelStatus", "ActiveModel", 0, 4)
    covers("AbsWheelStatus", "RadiusScale", 0.97, 1.03)  # +-3 % tyre tolerance
    covers("VehicleTruth4W", "VehicleSpeed_mps", 0, 70.0, 0.01)
    covers("VehicleTruth4W", "SimTime_s", 0, 600, 0.001)
    covers("VehicleTruth4W", "YawRate_radps", -YAW_SPAN_RADPS, YAW_SPAN_RADPS)


def test_v_est_has_the_dynamic_range():
    s = sig("EcuModelDebug", "V_est")
    if s.is_float:
        assert s.length == 32
        float32_spacing_at_10 = 2.0 ** (math.floor(math.log2(10.0)) - 23)  # 9.5e-7
        assert float32_spacing_at_10 <= 1e-6
    else:
        covers("EcuModelDebug", "V_est", 0, 10, 1e-6)
    mux = {x.name: x for x in dbc.message("EcuModelDebug").signals}
    assert mux["ModelIndex"].is_multiplexer
    assert mux["V_est"].multiplexer_ids == [0, 1, 2, 3, 4]
    assert mux["ThetaErr_est"].multiplexer_ids == [0, 1, 2, 3, 4]


def test_enums_match_the_value_tables():
    degraded = {int(v): str(n) for v, n in sig("AbsVehicleState", "DegradedMode").choices.items()}
    assert degraded == {m.value: m.name.title().replace("_", "") for m in codec.DegradedMode}
    for name in ("AbsActive", "SensorFault"):
        bits = {int(v): str(n) for v, n in sig("AbsVehicleState", name).choices.items()}
        assert bits == {f.value: f.name.title() for f in codec.WheelFlag.__members__.values()}, name
        assert sig("AbsVehicleState", name).length == 4  # one bit per wheel
    wheels = {int(v): str(n) for v, n in sig("AbsWheelStatus", "WheelIndex").choices.items()}
    assert wheels == {0: "FL", 1: "FR", 2: "RL", 3: "RR"}
    for frame in ("BrakeCmd", "EcuStatus", "BrakePressureCmd", "AbsVehicleState"):
        choices = {int(v): str(n) for v, n in sig(frame, "EcuMode").choices.items()}
        assert choices == {m.value: m.name.title().replace("_", "") for m in codec.EcuMode}, frame
    flags = {int(v): str(n) for v, n in sig("EcuStatus", "FaultFlags").choices.items()}
    members = codec.FaultFlag.__members__.values()
    assert flags == {f.value: f.name.title().replace("_", "") for f in members}
    assert sig("EcuStatus", "FaultFlags").length == sum(1 for f in members if f.value)  # one bit per flag
    assert str(sig("EcuStatus", "ActiveModel").choices[codec.ADAPTIVE_MODEL]) == "Adaptive"


def test_e2e_profile_2_on_the_control_frames():
    assert set(e2e.protected_frames()) == set(CONTROL_FRAMES)
    ids = []
    for name in CONTROL_FRAMES:
        cfg = e2e.config(name)
        assert cfg.profile == "P02" and len(cfg.data_ids) == 16 and cfg.counter_modulus == 16
        assert 1 <= cfg.max_delta_counter < 16
        ids.append(set(cfg.data_ids))
    for i in range(len(ids)):
        for j in range(i):
            assert not ids[i] & ids[j], (f"data IDs shared between {CONTROL_FRAMES[i]} and {CONTROL_FRAMES[j]}: "
                                         "one's payload could pass as the other's")


def test_wheel_status_is_multiplexed_per_wheel():
    mux = {x.name: x for x in dbc.message("AbsWheelStatus").signals}
    assert mux["WheelIndex"].is_multiplexer
    for name, s in mux.items():
        if name != "WheelIndex":
            assert s.multiplexer_ids == [0, 1, 2, 3], name


def test_worst_case_frame_length_and_bus_load(capsys):
    assert dbc.frame_bits_worst_case(8) == 135
    assert dbc.frame_bits_worst_case(0) == 34 + 13 + 8
    assert dbc.frame_bits_worst_case(8, extended_id=True) == 160
    assert dbc.bitrate_bps() == 1_000_000
    load = dbc.bus_load(500_000)
    expected = sum(135 / dbc.cycle_time_s(n) for n in EXPECTED_FRAMES - RIG_ONLY_FRAMES - FD_FRAMES) / 500_000
    assert load.load == pytest.approx(expected)
    diag = 135 / 0.001 / 1_000_000
    assert dbc.diagnostic_load() == pytest.approx(diag)
    loads = dbc.bus_loads_per_rig()
    assert set(loads) == {"QuarterCar", "FourWheel"}
    for rig, rig_load in loads.items():
        frames = set(dbc.rig_frames(rig)) - RIG_ONLY_FRAMES - ON_REQUEST_FRAMES
        assert {f.name for f in rig_load.frames} == frames, rig
        assert rig_load.load == pytest.approx(sum(135 / dbc.cycle_time_s(n) for n in frames) / 1_000_000), rig
        assert rig_load.load + diag <= MAX_LOAD, f"{rig}: {100 * (rig_load.load + diag):.1f} % with diagnostics"
    rig, worst = dbc.worst_rig_load()
    assert worst == pytest.approx(max(x.load for x in loads.values()) + diag) and loads[rig].load + diag == worst
    print(dbc.format_rig_loads())
    out = capsys.readouterr().out
    assert "total" in out and "FourWheel" in out and "worst case" in out


def test_cantools_cli_parses_the_file():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc.dbc_path())],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "WheelSpeed" in out.stdout and "Cycle time:     1 ms" in out.stdout


def test_missing_dbc_names_the_path(monkeypatch, tmp_path):
    missing = tmp_path / "nope.dbc"
    monkeypatch.setenv(dbc.ENV_DBC, str(missing))
    with pytest.raises(dbc.DbcError, match="nope.dbc") as info:
        dbc.load_db()
    assert dbc.ENV_DBC in str(info.value)


def test_dbc_override(monkeypatch, tmp_path):
    copy = tmp_path / "copy.dbc"
    copy.write_text(dbc.DEFAULT_DBC_PATH.read_text().replace('BA_ "GenMsgCycleTime" BO_ 1792 10;',
                                                              'BA_ "GenMsgCycleTime" BO_ 1792 20;'))
    monkeypatch.setenv(dbc.ENV_DBC, str(copy))
    assert dbc.dbc_path() == copy.resolve()
    assert dbc.cycle_time_s("VehicleTruth") == 0.020
    monkeypatch.delenv(dbc.ENV_DBC)
    assert dbc.cycle_time_s("VehicleTruth") == 0.010
