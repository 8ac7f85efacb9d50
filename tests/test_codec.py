"""Frame encoding/decoding, E2E protection and reject reasons (ecu.comms.codec / e2e)."""

from __future__ import annotations

import math
import struct

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu.comms import codec, dbc, e2e
from ecu.comms.codec import RejectReason

R = RejectReason

ENCODERS = {
    "WheelSpeed": codec.encode_wheel_speed,
    "BrakeCmd": codec.encode_brake_cmd,
    "EcuStatus": codec.encode_ecu_status,
    "EcuModelDebug": codec.encode_ecu_model_debug,
    "EcuTiming": codec.encode_ecu_timing,
    "PlantTruth": codec.encode_plant_truth,
    "EcuSwitchEvent": codec.encode_ecu_switch_event,
    "EcuRxDiag": codec.encode_ecu_rx_diag,
    "LockstepTick": codec.encode_lockstep_tick,
}
DECODERS = {
    "WheelSpeed": codec.decode_wheel_speed,
    "BrakeCmd": codec.decode_brake_cmd,
    "EcuStatus": codec.decode_ecu_status,
    "EcuModelDebug": codec.decode_ecu_model_debug,
    "EcuTiming": codec.decode_ecu_timing,
    "PlantTruth": codec.decode_plant_truth,
    "EcuSwitchEvent": codec.decode_ecu_switch_event,
    "EcuRxDiag": codec.decode_ecu_rx_diag,
    "LockstepTick": codec.decode_lockstep_tick,
}
TYPICAL = {
    "WheelSpeed": (110.5, 38.2, 1500.0, True, 5),
    "BrakeCmd": (987.6, True, codec.EcuMode.ACTIVE, 9),
    "EcuStatus": (0.153, 0.18, 0.87, 2, codec.EcuMode.ACTIVE, codec.FaultFlag.OVERRUN, 12, 3),
    "EcuModelDebug": (3, 1.25e-4, -0.42),
    "EcuTiming": (37, 12, 1004, 4321),
    "PlantTruth": (6.85, 151.23, 0.2, 0.12, 1200, False),
    "EcuSwitchEvent": (8150, 2, 1, 11, -5.2e-4),
    "EcuRxDiag": (0, 3, 250, 1, 7, 0, 0, 2),
    "LockstepTick": (123456,),
    "WheelSpeedFront": (110.5, 109.8, 85.37, True, False, True, 5),
    "WheelSpeedRear": (111.2, 0.0, True, True, 4321, 6),
    "BrakePressureCmd": (85.3, 120.0, 40.1, 0.0, True, codec.EcuMode.ACTIVE, 9, 5, True),
    "Inertial": (-8.123, 0.456, -0.0123, True, 3),
    "AbsWheelSpeeds": (37.995, 38.0, 36.5, 0.0),
    "AbsVehicleState": (38.125, -8.5, codec.WheelFlag.FL | codec.WheelFlag.RL, False, True, False,
                        codec.DegradedMode.REDUCED_ABS, codec.EcuMode.ACTIVE, True, codec.WheelFlag.RL, False, 0.043,
                        17),
    "AbsWheelStatus": (2, 0.153, 0.18, 0.87, 3, True, False, 12, 1.024),
    "PlantTruth4W": (6.85, 38.21, -0.123, 0.031, -0.45, False),
}


def _frame_encoder(name):
    return lambda *values: codec.frame_codec(name).encode(values)


def _frame_decoder(name):
    return lambda msg, tracker=None: codec.frame_codec(name).decode(msg, tracker)


# The four-wheel frames go through the same generated codec (no per-frame helper functions).
FOUR_WHEEL = ("WheelSpeedFront", "WheelSpeedRear", "BrakePressureCmd", "Inertial", "AbsWheelSpeeds",
              "AbsVehicleState", "AbsWheelStatus", "PlantTruth4W")
ENCODERS.update({n: _frame_encoder(n) for n in FOUR_WHEEL})
DECODERS.update({n: _frame_decoder(n) for n in FOUR_WHEEL})
E2E_FRAMES = ("WheelSpeed", "BrakeCmd", "WheelSpeedFront", "WheelSpeedRear", "BrakePressureCmd", "Inertial")


def test_every_codec_frame_is_covered_here():
    # the CAN FD frames (longer than 8 bytes) have their own tests: tests/test_codec_fd.py
    assert set(ENCODERS) == set(DECODERS) == set(TYPICAL) == set(codec.frame_names()) - set(dbc.fd_frames())
    assert set(e2e.protected_frames()) == set(E2E_FRAMES)


def field_signals(name):
    """(field, DBC signal, policy) for frame ``name``, in encoder argument order."""
    return [(f, s, kind) for f, s, kind, _ in codec.layouts()[name][1]]


def with_valid_crc(name: str, payload: bytes) -> can.Message:
    """A frame with arbitrary content but a correct E2E CRC (to reach the checks after the CRC)."""
    cfg = e2e.config(name)
    data = e2e.protect(cfg, payload) if cfg else bytes(payload)
    return can.Message(arbitration_id=dbc.frame_id(name), is_extended_id=False, data=data)


def test_ids_come_from_the_dbc():
    for name, enc in ENCODERS.items():
        msg = enc(*TYPICAL[name])
        assert msg.arbitration_id == dbc.frame_id(name) and not msg.is_extended_id
        assert msg.dlc == 8 and len(msg.data) == 8


@pytest.mark.parametrize("name", list(ENCODERS))
def test_typical_round_trip(name):
    out = DECODERS[name](ENCODERS[name](*TYPICAL[name]))
    assert type(out).__name__ == name, out
    for (field, sig_name, _kind), sent, got in zip(field_signals(name), TYPICAL[name], out):
        s = dbc.message(name).get_signal_by_name(sig_name)
        if s.is_float:
            assert got == pytest.approx(sent, rel=2**-23), field
        else:
            assert abs(got - sent) <= s.scale / 2 + 1e-9, field


def signal_value_strategy(name, sig_name, kind):
    s = dbc.message(name).get_signal_by_name(sig_name)
    if kind == codec.BOOL:
        return st.booleans()
    if kind == codec.ROLL:
        return st.integers(0, 10**6)
    if kind == codec.ENUM:
        return st.integers(int(s.minimum), int(s.maximum))
    return st.floats(s.minimum, s.maximum, allow_nan=False, allow_infinity=False)


@pytest.mark.parametrize("name", list(ENCODERS))
def test_round_trip_within_half_a_step(name):
    fields = field_signals(name)
    strategy = st.tuples(*(signal_value_strategy(name, s, k) for _, s, k in fields))

    @settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(strategy)
    def check(values):
        out = DECODERS[name](ENCODERS[name](*values))
        assert not isinstance(out, RejectReason), (values, out)
        for (field, sig_name, kind), sent, got in zip(fields, values, out):
            s = dbc.message(name).get_signal_by_name(sig_name)
            if kind == codec.ROLL:
                assert got == sent % (1 << s.length), field
            elif kind in (codec.BOOL, codec.ENUM):
                assert got == sent, field
            elif s.is_float:
                f32 = struct.unpack("<f", struct.pack("<f", sent))[0]
                assert got == f32, field
            else:
                assert abs(got - sent) <= s.scale / 2 * (1 + 1e-9) + 1e-12, (field, sent, got)

    check()


def test_physical_values_saturate_at_the_dbc_range():
    out = codec.decode_wheel_speed(codec.encode_wheel_speed(1e9, -5.0, 4000.04, True, 0))
    s = dbc.message("WheelSpeed")
    assert out.wheel_speed_radps == s.get_signal_by_name("WheelSpeed_radps").maximum
    assert out.vehicle_speed_mps == 0.0
    assert out.brake_demand_nm == 4000.0
    truth = codec.decode_plant_truth(codec.encode_plant_truth(-1, 900, 0.9, -0.7, 2100, True))
    assert truth.sim_time_s == 0 and truth.stop_distance_m == 500 and truth.slip_true == pytest.approx(-0.5)


def test_counts_roll_and_alive_counter_wraps():
    st_ = codec.decode_ecu_status(codec.encode_ecu_status(0.1, 0.1, 0.5, 0, 0, 0, 300, 256 + 7))
    assert (st_.loop_overruns, st_.rejected_frames) == (300 % 256, 7)
    assert codec.decode_wheel_speed(codec.encode_wheel_speed(1, 1, 0, True, 17)).alive_counter == 1
    assert codec.decode_ecu_timing(codec.encode_ecu_timing(1, 1, 1, 8192 + 5)).cycle_count == 5


@pytest.mark.parametrize("name", list(ENCODERS))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_raises_a_clear_value_error(name, bad):
    for i in range(len(TYPICAL[name])):
        values = list(TYPICAL[name])
        values[i] = bad
        field, sig_name, kind = field_signals(name)[i]
        if kind == codec.BOOL:
            continue  # a bool has no NaN: truthiness is the contract
        with pytest.raises(ValueError, match=rf"{name}\.{sig_name}"):
            ENCODERS[name](*values)


def test_enumerations_out_of_range_raise():
    with pytest.raises(ValueError, match="BrakeCmd.EcuMode"):
        codec.encode_brake_cmd(0, False, 3, 0)
    with pytest.raises(ValueError, match="EcuModelDebug.ModelIndex"):
        codec.encode_ecu_model_debug(5, 0.0, 0.0)
    with pytest.raises(ValueError, match="WheelSpeed.AliveCounter"):
        codec.encode_wheel_speed(1, 1, 0, True, -1)
    with pytest.raises(ValueError, match="EcuStatus.ActiveModel"):
        codec.encode_ecu_status(0, 0, 0, 1.5, 0, 0, 0, 0)


@pytest.mark.parametrize("name", E2E_FRAMES)
def test_every_single_bit_flip_is_bad_crc(name):
    good = ENCODERS[name](*TYPICAL[name])
    assert not isinstance(DECODERS[name](good), RejectReason)
    for bit in range(64):
        data = bytearray(good.data)
        data[bit // 8] ^= 1 << (bit % 8)
        bad = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=data)
        assert DECODERS[name](bad) is R.BAD_CRC, f"bit {bit}"


def test_payload_of_the_other_control_frame_fails_crc():
    cmd = codec.encode_brake_cmd(*TYPICAL["BrakeCmd"])
    forged = can.Message(arbitration_id=dbc.frame_id("WheelSpeed"), is_extended_id=False, data=cmd.data)
    assert codec.decode_wheel_speed(forged) is R.BAD_CRC


def test_counter_repeated_skipped_resync_and_wrap():
    tracker = codec.CounterTracker.for_frame("WheelSpeed")
    assert tracker.max_delta == e2e.config("WheelSpeed").max_delta_counter == 2

    def frame(counter):
        return codec.encode_wheel_speed(100, 34, 0, True, counter)

    def dec(counter):
        return codec.decode_wheel_speed(frame(counter), tracker)

    assert not isinstance(dec(14), RejectReason)  # first frame: accepted whatever its counter
    assert dec(14) is R.COUNTER_REPEATED
    assert not isinstance(dec(15), RejectReason)
    assert not isinstance(dec(0), RejectReason)  # wrap 15 -> 0
    assert not isinstance(dec(2), RejectReason) and tracker.lost == 1  # one lost, within max_delta
    assert dec(6) is R.COUNTER_SKIPPED  # delta 4 > 2: rejected ...
    assert not isinstance(dec(7), RejectReason)  # ... but resynchronised
    assert (tracker.repeated, tracker.skipped, tracker.accepted) == (1, 1, 5)
    tracker.reset()
    assert not isinstance(dec(7), RejectReason)  # after reset the same counter is a "first" frame
    # Without a tracker the counter is not checked.
    assert not isinstance(codec.decode_wheel_speed(frame(7)), RejectReason)
    with pytest.raises(ValueError):
        codec.CounterTracker(max_delta=16)


def test_payload_of_any_other_control_frame_fails_crc():
    for name in E2E_FRAMES:
        good = ENCODERS[name](*TYPICAL[name])
        for other in E2E_FRAMES:
            if other != name:
                forged = can.Message(arbitration_id=dbc.frame_id(other), is_extended_id=False, data=good.data)
                assert DECODERS[other](forged) is R.BAD_CRC, (name, other)


def test_inertial_out_of_range_is_rejected():
    raw = bytearray(dbc.message("Inertial").encode({"CRC": 0, "AliveCounter": 1, "InertialStatus": 1,
                                                    "AccelX_mps2": 0.0, "AccelY_mps2": 0.0, "YawRate_radps": 0.0}))
    raw[2:4] = (25_000).to_bytes(2, "little")  # AccelX 25 m/s^2 > 20
    assert DECODERS["Inertial"](with_valid_crc("Inertial", raw)) is R.OUT_OF_RANGE


def test_bad_dlc_and_unknown_id():
    good = codec.encode_wheel_speed(*TYPICAL["WheelSpeed"])
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=good.data[:7])
    assert codec.decode_wheel_speed(short) is R.BAD_DLC
    lying = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=good.data, dlc=6,
                        check=False)
    assert codec.decode_wheel_speed(lying) is R.BAD_DLC
    assert codec.decode(short) is R.BAD_DLC
    unknown = can.Message(arbitration_id=0x123, is_extended_id=False, data=good.data)
    assert codec.decode(unknown) is R.UNKNOWN_ID
    assert codec.decode_wheel_speed(unknown) is R.UNKNOWN_ID
    extended = can.Message(arbitration_id=good.arbitration_id, is_extended_id=True, data=good.data)
    assert codec.decode_wheel_speed(extended) is R.UNKNOWN_ID
    other = codec.encode_brake_cmd(*TYPICAL["BrakeCmd"])
    assert codec.decode_wheel_speed(other) is R.UNKNOWN_ID
    remote = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, is_remote_frame=True, dlc=8)
    assert codec.decode_wheel_speed(remote) is R.DECODE_ERROR
    assert codec.decode("not a frame") is R.DECODE_ERROR
    assert codec.decode_wheel_speed(None) is R.DECODE_ERROR


def test_out_of_range_non_finite_and_decode_error():
    ws = dbc.message("WheelSpeed")
    raw = bytearray(ws.encode({"CRC": 0, "AliveCounter": 1, "SensorStatus": 1, "WheelSpeed_radps": 10,
                               "VehicleSpeed_mps": 3, "BrakeDemand_Nm": 0}))
    raw[6:8] = b"\xff\xff"  # BrakeDemand raw 65535 = 6553.5 N m > 4000
    assert codec.decode_wheel_speed(with_valid_crc("WheelSpeed", raw)) is R.OUT_OF_RANGE
    bc = dbc.message("BrakeCmd")
    raw = bc.encode({"CRC": 0, "AliveCounter": 1, "AbsActive": 0, "EcuMode": 3, "BrakeTorqueCmd_Nm": 0,
                    "SensorCounterEcho": 0, "SensorEchoValid": 0}, strict=False)
    assert codec.decode_brake_cmd(with_valid_crc("BrakeCmd", raw)) is R.OUT_OF_RANGE
    dbg = dbc.message("EcuModelDebug")
    for bad in (math.nan, math.inf):
        raw = dbg.encode({"ModelIndex": 1, "V_est": bad, "ThetaErr_est": 0.0}, strict=False)
        assert codec.decode_ecu_model_debug(with_valid_crc("EcuModelDebug", raw)) is R.NON_FINITE
    raw = bytearray(dbg.encode({"ModelIndex": 1, "V_est": 1.0, "ThetaErr_est": 0.0}))
    raw[0] = 7  # no such multiplexer value
    assert codec.decode_ecu_model_debug(with_valid_crc("EcuModelDebug", raw)) is R.DECODE_ERROR


def test_receiver_counts_rejects_and_limits_frames():
    rx = codec.Receiver(["WheelSpeed"])
    ok = codec.encode_wheel_speed(*TYPICAL["WheelSpeed"])
    assert isinstance(rx.decode(ok), codec.WheelSpeed)
    assert rx.decode(ok) is R.COUNTER_REPEATED
    assert rx.decode(codec.encode_brake_cmd(*TYPICAL["BrakeCmd"])) is R.UNKNOWN_ID
    assert (rx.accepted, rx.rejected) == (1, 2)
    assert rx.reject_counts[R.COUNTER_REPEATED] == 1 and rx.reject_counts[R.UNKNOWN_ID] == 1


def test_data_ids_come_from_the_dbc(monkeypatch, tmp_path):
    before = codec.encode_wheel_speed(*TYPICAL["WheelSpeed"]).data
    text = dbc.DEFAULT_DBC_PATH.read_text()
    ids = e2e.config("WheelSpeed").data_ids
    new_ids = ",".join(f"0x{(d + 1) & 0xFF:02X}" for d in ids)
    changed = tmp_path / "abs.dbc"
    changed.write_text(text.replace(",".join(f"0x{d:02X}" for d in ids), new_ids))
    monkeypatch.setenv(dbc.ENV_DBC, str(changed))
    codec.reset_cache()
    try:
        after = codec.encode_wheel_speed(*TYPICAL["WheelSpeed"]).data
        assert after[1:] == before[1:] and after[0] != before[0]
    finally:
        monkeypatch.delenv(dbc.ENV_DBC)
        codec.reset_cache()
    assert codec.encode_wheel_speed(*TYPICAL["WheelSpeed"]).data == before


# ------------------------------------------------------------------------------------------ fuzzing
CONTRACT_IDS = sorted(m.frame_id for m in dbc.load_db().messages)

random_frames = st.builds(
    lambda arb, ext, data, dlc_delta, remote, error: can.Message(
        arbitration_id=arb if ext else arb & 0x7FF, is_extended_id=ext, data=data,
        dlc=max(0, min(15, len(data) + dlc_delta)), is_remote_frame=remote, is_error_frame=error, check=False),
    st.one_of(st.sampled_from(CONTRACT_IDS), st.integers(0, 0x1FFFFFFF)),
    st.booleans(), st.binary(min_size=0, max_size=12), st.sampled_from([0, 0, 0, -1, 1, 7]),
    st.booleans(), st.booleans(),
)
# Frames that pass ID, DLC and CRC, so the decode, finiteness and range checks see random content.
crc_valid_frames = st.builds(lambda name, body: with_valid_crc(name, bytes(1) + body),
                             st.sampled_from(sorted(ENCODERS)), st.binary(min_size=7, max_size=7))


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(random_frames, crc_valid_frames))
def test_random_frames_never_raise(msg):
    trackers = {n: codec.CounterTracker.for_frame(n) for n in e2e.protected_frames()}
    results = [DECODERS["WheelSpeed"](msg, trackers["WheelSpeed"]), DECODERS["BrakeCmd"](msg, trackers["BrakeCmd"])]
    results += [DECODERS[n](msg) for n in ("EcuStatus", "EcuModelDebug", "EcuTiming", "PlantTruth")]
    results += [codec.decode(msg), codec.decode(msg, trackers), codec.Receiver().decode(msg)]
    for r in results:
        assert isinstance(r, RejectReason) or type(r).__name__ in ENCODERS, r
        if not isinstance(r, RejectReason):
            for v in r:
                assert math.isfinite(v)
