"""UDS services of the ECU, driven by udsoncan through real ISO-TP on both sides, in one process on simulated
time (tests/diag_util.py): every service's positive path and its negative responses, DTC memory behaviour,
calibration reaching the controller on the next cycle. The cross-process versions are in test_diag_bus.py."""

from __future__ import annotations

import json

import pytest
from diag_util import DESC, SteppedEcu, make_client, write_secret
from udsoncan.exceptions import NegativeResponseException

from ecu.config import ControllerConfig
from ecu.diag import dtc as D
from ecu.diag.config import DiagConfig
from ecu.diag.security import compute_key
from plant_hil.nodes.diag_tester import dtc_details, read_dids, read_dtcs, unlock, write_calibration

SENSOR_LOST = DESC.dtc_by_name("wheel_speed_signal_lost").number
CRC = DESC.dtc_by_name("e2e_crc_error").number
BAD_CAL = DESC.dtc_by_name("invalid_calibration").number
TARGET = DESC.did_by_name("target_slip").id
RAMP = 0xF001


@pytest.fixture
def secret(tmp_path):
    return write_secret(tmp_path / "secret")


@pytest.fixture
def ecu(tmp_path, secret):
    e = SteppedEcu(tmp_path / "nvm", secret, diag=DiagConfig(security_delay_s=2.0, aging_threshold_cycles=2))
    e.step(5)
    return e


@pytest.fixture
def client(ecu, secret):
    return make_client(ecu, secret)


def nrc(fn, *args, **kw) -> int:
    with pytest.raises(NegativeResponseException) as exc:
        fn(*args, **kw)
    return exc.value.response.code


def raw(client, payload: bytes, cycles: int = 50) -> bytes | None:
    """Send raw request bytes; the response bytes (None if nothing came within ``cycles`` ECU cycles)."""
    conn = client.conn
    conn.empty_rxqueue()
    conn.send(payload)
    old = conn.max_cycles
    conn.max_cycles = cycles
    try:
        while True:
            resp = conn.wait_frame(exception=False)
            if resp is None or resp[:3] != bytes((0x7F, payload[0], 0x78)):
                return resp
            conn.max_cycles = 2000
    finally:
        conn.max_cycles = old


def functional(ecu, payload: bytes, cycles: int = 50) -> list[bytes]:
    """A functional single-frame request; the single-frame responses the ECU sends within ``cycles``."""
    import can

    from ecu.comms import dbc

    data = bytes((len(payload),)) + payload
    ecu.app.on_frame(can.Message(arbitration_id=dbc.frame_id(DESC.functional_request),
                                 data=data.ljust(8, b"\xcc"), is_extended_id=False))
    got = []
    for _ in range(cycles):
        ecu.step()
        while ecu.to_tester:
            m = ecu.to_tester.popleft()
            got.append(bytes(m.data[1:1 + m.data[0]]))
    return got


# ------------------------------------------------------------------------------------------------ 0x22
def test_read_identification_and_live_dids(ecu, client):
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 25.0, 0.12, 0.0  # no demand: passive, values hold still
    ecu.step(20)
    v = read_dids(client, DESC, ["part_number", "software_version", "serial_number", "slip", "mu_hat",
                                 "active_model", "ecu_mode", "vehicle_speed", "loop_timing", "reject_counts"])
    assert v["part_number"] == "ABS-MMAC-0001" and v["software_version"].startswith("abs-mmac-hil")
    assert len(v["serial_number"]) == 12
    assert v["slip"] == pytest.approx(ecu.app.ctrl.slip, abs=1e-4) and v["slip"] == pytest.approx(0.12, abs=2e-3)
    assert v["mu_hat"] == pytest.approx(ecu.app.ctrl.mu_hat, abs=1e-3)
    assert v["ecu_mode"] == int(ecu.app.mode) == 0 and v["vehicle_speed"] == pytest.approx(25.0)
    assert set(v["reject_counts"]) >= {"bad_crc", "counter_skipped"} and v["loop_timing"]["overruns"] == 0
    # the calibration DIDs read in the default session
    assert read_dids(client, DESC, ["target_slip", "lambda_1"]) == {"target_slip": pytest.approx(0.2),
                                                                    "lambda_1": pytest.approx(40.0)}


def test_read_did_negative_responses(client):
    assert raw(client, b"\x22\x12\x34") == b"\x7f\x22\x31"  # no supported DID
    assert raw(client, b"\x22\xf1") == b"\x7f\x22\x13"  # odd length
    assert raw(client, b"\x22") == b"\x7f\x22\x13"
    assert raw(client, b"\x22" + b"\xf1\x87" * 17) == b"\x7f\x22\x13"  # too many DIDs
    # a supported and an unsupported DID: the supported one is answered
    assert raw(client, b"\x22\x12\x34\xd1\x02") == b"\x62\xd1\x02\x00"


# ------------------------------------------------------------------------------------------------ 0x10 / 0x3E / S3
def test_sessions_tester_present_and_s3(ecu, client):
    resp = client.change_session(0x03)
    assert resp.service_data.p2_server_max == pytest.approx(0.050)
    assert resp.service_data.p2_star_server_max == pytest.approx(5.0)
    assert ecu.node.server.session == 0x03
    assert raw(client, b"\x10\x02") == b"\x7f\x10\x12"  # programming session not supported
    assert raw(client, b"\x10\x03\x00") == b"\x7f\x10\x13"
    client.tester_present()
    assert raw(client, b"\x3e\x80") is None  # suppressPosRspMsgIndicationBit
    assert raw(client, b"\x3e\x01") == b"\x7f\x3e\x12"
    assert raw(client, b"\x3e\x00\x00") == b"\x7f\x3e\x13"
    # S3: 4.9 s after the last request the session holds; past 5 s it falls back to default
    ecu.clock.t += 4.9
    ecu.step()
    assert ecu.node.server.session == 0x03
    client.tester_present()
    ecu.clock.t += 5.1
    ecu.step()
    assert ecu.node.server.session == 0x01
    client.change_session(0x01)


def test_functional_requests(ecu):
    assert functional(ecu, b"\x3e\x00") == [b"\x7e\x00"]
    assert functional(ecu, b"\x3e\x80") == []  # suppressed positive response
    assert functional(ecu, b"\xba\x01") == []  # serviceNotSupported is not sent to a functional request
    assert functional(ecu, b"\x10\x05") == []  # neither is subFunctionNotSupported
    assert functional(ecu, b"\x3e\x00\x00") == [b"\x7f\x3e\x13"]  # other NRCs are


def test_unknown_service(client):
    assert raw(client, b"\xba") == b"\x7f\xba\x11"
    assert raw(client, b"\x23\x00") == b"\x7f\x23\x11"


# ------------------------------------------------------------------------------------------------ 0x27
def test_security_access(ecu, client, secret):
    assert nrc(client.request_seed, 1) == 0x7E  # not in the default session
    client.change_session(0x03)
    assert nrc(client.send_key, 1, bytes(16)) == 0x24  # key before seed
    assert raw(client, b"\x27\x03") == b"\x7f\x27\x12"
    seed = client.request_seed(1).service_data.seed
    assert len(seed) == 16 and seed != bytes(16)
    assert client.request_seed(1).service_data.seed != seed  # a fresh seed every time
    assert raw(client, b"\x27\x02" + bytes(15)) == b"\x7f\x27\x13"
    client.unlock_security_access(1)
    assert ecu.node.server.unlocked
    assert client.request_seed(1).service_data.seed == bytes(16)  # already unlocked: zero seed
    client.change_session(0x01)
    assert not ecu.node.server.unlocked  # leaving the session locks again


def test_key_is_hmac_of_the_secret_not_guessable_from_the_seed(secret):
    seed = bytes(range(16))
    key = compute_key(secret, 1, seed, 16)
    assert key != compute_key(b"x" * 32, 1, seed, 16) and key != compute_key(secret, 1, bytes(16), 16)
    assert key != bytes(a ^ b for a, b in zip(seed, seed))  # not a function of the seed alone


def test_three_wrong_keys_start_the_delay_and_it_holds(ecu, client, secret, tmp_path):
    client.change_session(0x03)
    codes = []
    for _ in range(3):
        client.request_seed(1)
        codes.append(nrc(client.send_key, 1, bytes(16)))
    assert codes == [0x35, 0x35, 0x36]
    assert nrc(client.request_seed, 1) == 0x37
    ecu.clock.t += 1.5  # delay is 2 s in this fixture; keep the session alive
    ecu.step()
    assert nrc(client.request_seed, 1) == 0x37
    assert nrc(client.send_key, 1, bytes(16)) == 0x37
    # a restart does not reset the attempt counter: the delay runs again from power-up
    again = SteppedEcu(tmp_path / "nvm", secret, diag=DiagConfig(security_delay_s=2.0))
    c2 = make_client(again, secret)
    c2.change_session(0x03)
    assert nrc(c2.request_seed, 1) == 0x37
    ecu.clock.t += 0.6
    ecu.step()
    client.unlock_security_access(1)  # delay over, the right key unlocks and resets the counter
    assert ecu.node.server.failed_attempts == 0


# ------------------------------------------------------------------------------------------------ 0x2E calibration
def test_write_calibration_negative_responses(ecu, client):
    assert nrc(client.write_data_by_identifier, TARGET, 0.15) == 0x7F  # default session
    client.change_session(0x03)
    assert nrc(client.write_data_by_identifier, TARGET, 0.15) == 0x33  # no security
    client.unlock_security_access(1)
    assert raw(client, b"\x2e\x12\x34\x00\x01") == b"\x7f\x2e\x31"  # unknown DID
    assert raw(client, b"\x2e\xf1\x87" + b"A" * 16) == b"\x7f\x2e\x31"  # identification is read only
    assert raw(client, b"\x2e\xc1\x00\x07") == b"\x7f\x2e\x13"
    assert raw(client, b"\x2e\xc1") == b"\x7f\x2e\x13"
    # (not nvm.writes: the tester's ISO-TP waits STmin in wall time while the ECU steps, so how much simulated
    # time passes, and with it whether the DTC memory's periodic flush falls in here, depends on the machine)
    commits = list(ecu.node.calibration.writes)
    for did_name, bad in (("target_slip", 1.2), ("target_slip", 0.0), ("gamma", 0.0), ("torque_max", 0.0)):
        assert nrc(client.write_data_by_identifier, DESC.did_by_name(did_name).id, bad) == 0x31, (did_name, bad)
    assert ecu.app.config == ControllerConfig() and ecu.node.calibration.writes == commits  # nothing changed
    assert not (ecu.node.nvm.folder / "calibration.json").exists()  # and nothing stored
    assert read_dids(client, DESC, ["target_slip"])["target_slip"] == pytest.approx(0.2)


def test_write_calibration_answers_0x78_then_applies_between_cycles_and_persists(ecu, client, tmp_path, secret):
    pending = []
    client.config["nrc78_callback"] = lambda: pending.append(ecu.app.cycle_count)
    assert write_calibration(client, DESC, "target_slip", 0.15) == pytest.approx(0.15)
    assert len(pending) == 1  # responsePending first: the write goes to NVM
    assert ecu.app.config.target_slip == pytest.approx(0.15) and ecu.app.ctrl.config.target_slip == pytest.approx(0.15)
    assert ecu.node.calibration.writes[-1]["field"] == "target_slip"
    stored = json.loads((tmp_path / "nvm" / "calibration.json").read_text())
    assert stored["data"]["values"] == {"target_slip": pytest.approx(0.15)}
    again = SteppedEcu(tmp_path / "nvm", secret)
    assert again.app.config.target_slip == pytest.approx(0.15)
    assert not again.node.dtc.records[BAD_CAL].status & D.CDTC


def test_written_gain_changes_the_controller_on_the_next_cycle(tmp_path, secret):
    """Two identical ECUs fed the same samples; a target-slip write in one: the commands are equal up to the
    cycle before the write is applied and differ from the cycle that applies it (between two cycles) on."""
    a = SteppedEcu(tmp_path / "a", secret)
    b = SteppedEcu(tmp_path / "b", secret)
    for e in (a, b):
        e.speed_mps, e.slip, e.demand_nm = 30.0, 0.15, 1800.0
    client = make_client(a, secret)
    unlock(client, DESC)
    applied = []
    commit = a.node.calibration.commit
    a.node.calibration.commit = lambda f, v, k: (applied.append(k), commit(f, v, k))
    client.write_data_by_identifier(TARGET, 0.10)
    a.step(5)
    b.step(a.app.cycle_count - b.app.cycle_count)
    k = applied[0]  # the cycle whose begin_cycle applied the write
    assert a.torques[:k] == b.torques[:k]
    assert a.torques[k] < b.torques[k]  # e = lambda_d - lambda turned from +0.05 to -0.05: release torque
    assert all(x != y for x, y in zip(a.torques[k:], b.torques[k:]))
    from ecu.comms import codec

    status_id = codec.frame_codec("EcuStatus").frame_id
    st = []
    for _ in range(10):  # EcuStatus every 10 ms carries the new target
        a.step()
        st += [codec.decode_ecu_status(m) for m in a.frames if m.arbitration_id == status_id]
    assert st and st[0].slip_target == pytest.approx(0.10)


def test_stored_calibration_that_fails_its_check_raises_the_dtc_and_defaults_are_used(tmp_path, secret):
    e = SteppedEcu(tmp_path / "nvm", secret)
    client = make_client(e, secret)
    write_calibration(client, DESC, "lambda_1", 55.0)
    path = tmp_path / "nvm" / "calibration.json"
    doc = json.loads(path.read_text())
    doc["data"]["values"]["lambda_1"] = 99.0  # content changed behind the CRC's back
    path.write_text(json.dumps(doc))
    again = SteppedEcu(tmp_path / "nvm", secret)
    assert again.app.config.lambda_1 == 40.0
    rec = again.node.dtc.records[BAD_CAL]
    assert rec.status & D.CDTC and rec.status & D.TF
    c2 = make_client(again, secret)
    assert (BAD_CAL, rec.status) in read_dtcs(c2, D.CDTC)
    write_calibration(c2, DESC, "lambda_1", 45.0)  # a good write passes the test again
    assert not again.node.dtc.records[BAD_CAL].status & D.TF


# ------------------------------------------------------------------------------------------------ 0x31
def test_actuator_test_routine(ecu, client):
    assert nrc(client.start_routine, RAMP, b"\x00\x64\x00\x64") == 0x7F  # default session
    client.change_session(0x03)
    assert nrc(client.start_routine, RAMP, b"\x00\x64\x00\x64") == 0x33  # locked
    client.unlock_security_access(1)
    ecu.speed_mps, ecu.demand_nm = 10.0, 500.0
    ecu.step(5)
    assert nrc(client.start_routine, RAMP, b"\x27\x10\x00\xc8") == 0x22  # vehicle moving
    ecu.speed_mps, ecu.demand_nm = 0.0, 0.0
    ecu.step(5)
    assert raw(client, b"\x31\x01\x12\x34") == b"\x7f\x31\x31"  # unknown routine
    assert raw(client, b"\x31\x04\xf0\x01") == b"\x7f\x31\x12"
    assert raw(client, b"\x31\x01\xf0\x01\x00") == b"\x7f\x31\x13"
    assert nrc(client.get_routine_result, RAMP) == 0x24  # never started
    assert nrc(client.stop_routine, RAMP) == 0x24
    assert nrc(client.start_routine, RAMP, b"\xff\xff\x00\xc8") == 0x31  # 6553.5 N m > 2000
    client.start_routine(RAMP, b"\x27\x10\x00\xc8")  # 1000 N m peak, 200 ms
    assert nrc(client.start_routine, RAMP, b"\x27\x10\x00\xc8") == 0x24  # already running
    torques, active = [], []
    for _ in range(220):
        ecu.step()
        cmd = ecu.brake_cmd()
        torques.append(cmd.brake_torque_cmd_nm)
        active.append(cmd.abs_active)
    peak = max(torques)
    assert peak == pytest.approx(1000.0, abs=15.0)
    rising = torques[:torques.index(peak)]
    assert all(d == pytest.approx(10.0, abs=0.2) for d in (y - x for x, y in zip(rising, rising[1:])))  # 10 N m/ms
    assert torques[-1] == 0.0 and any(active) and not active[-1]
    res = client.get_routine_result(RAMP).service_data.routine_status_record
    assert res[0] == 2  # completed
    # stop and abort
    client.start_routine(RAMP, b"\x27\x10\x03\xe8")
    ecu.step(20)
    client.stop_routine(RAMP)
    assert client.get_routine_result(RAMP).service_data.routine_status_record[0] == 3
    client.start_routine(RAMP, b"\x27\x10\x03\xe8")
    ecu.speed_mps = 2.0
    ecu.step(3)
    assert client.get_routine_result(RAMP).service_data.routine_status_record[0] == 4  # aborted: vehicle moved
    assert ecu.node.actuator_torque_nm is None


# ------------------------------------------------------------------------------------------------ 0x11
def test_ecu_reset(ecu, client):
    cycles = ecu.node.dtc.operation_cycles
    client.ecu_reset(0x01)
    ecu.step(2)
    assert ecu.node.dtc.operation_cycles == cycles + 1 and ecu.node.resets == 1
    client.ecu_reset(0x03)
    ecu.step(2)
    assert ecu.node.dtc.operation_cycles == cycles + 1 and ecu.node.resets == 2
    assert raw(client, b"\x11\x04") == b"\x7f\x11\x12"
    assert raw(client, b"\x11\x01\x00") == b"\x7f\x11\x13"
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 30.0, 0.1, 1500.0
    ecu.step(20)
    assert nrc(client.ecu_reset, 0x01) == 0x22  # not while the ABS regulates


# ------------------------------------------------------------------------------------------------ DTCs: 0x19 0x14 0x85
def test_sensor_dropout_confirms_the_dtc_within_the_stated_cycles_with_snapshot(ecu, client):
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 20.0, 0.1, 1500.0
    ecu.step(50)
    assert read_dtcs(client, D.CDTC) == []
    ecu.sensor = False
    bound = ecu.app.safety.sensor_timeout_cycles + 1  # supervisor timeout, then the FDC step of 127: at once
    for n in range(1, bound + 1):  # noqa: B007  (n is read after the loop)
        ecu.step()
        if ecu.node.dtc.records[SENSOR_LOST].status & D.CDTC:
            break
    assert ecu.node.dtc.records[SENSOR_LOST].status & D.CDTC, f"not confirmed within {bound} cycles"
    assert n == bound
    det = dtc_details(client, DESC, SENSOR_LOST)
    assert det["status"] & (D.TF | D.CDTC | D.PDTC | D.TFSLC | D.WIR) == D.TF | D.CDTC | D.PDTC | D.TFSLC | D.WIR
    assert det["snapshot"]["vehicle_speed"] == pytest.approx(20.0)
    assert det["snapshot"]["slip"] == pytest.approx(0.1, abs=2e-3)
    assert det["snapshot"]["ecu_mode"] == 2  # fail-safe when it failed
    assert det["extended"] == {"occurrence_counter": 1, "aging_counter": 0, "fault_detection_counter": 127}
    assert client.get_number_of_dtc_by_status_mask(D.CDTC).service_data.dtc_count == 1
    assert {d.id for d in client.get_supported_dtc().service_data.dtcs} == set(DESC.dtcs)
    # sensor back: testFailed clears, confirmed stays until cleared
    ecu.sensor = True
    ecu.step(40)
    st = ecu.node.dtc.records[SENSOR_LOST].status
    assert not st & D.TF and st & D.CDTC
    pending = []
    client.config["nrc78_callback"] = lambda: pending.append(1)
    client.clear_dtc(0xFFFFFF)
    assert pending == [1]
    assert read_dtcs(client, D.CDTC) == [] and read_dtcs(client, 0x2F) == []  # 0x50 (not completed) remains
    assert ecu.node.dtc.records[SENSOR_LOST].status == 0  # cleared, then tested and passed
    assert client.get_dtc_snapshot_by_dtc_number(SENSOR_LOST, 1).service_data.dtcs[0].snapshots == []


def test_crc_errors_confirm_after_the_fdc_steps(ecu, client):
    ecu.speed_mps, ecu.demand_nm = 20.0, 0.0
    ecu.step(10)
    ecu.corrupt_crc = True
    need = -(-127 // DESC.dtcs[CRC].fdc_fail_step)  # ceil(127 / fail step) failing cycles
    ecu.step(need - 1)
    assert not ecu.node.dtc.records[CRC].status & D.CDTC
    ecu.step(1)
    assert ecu.node.dtc.records[CRC].status & D.CDTC
    assert (CRC, ecu.node.dtc.records[CRC].status) in read_dtcs(client, D.CDTC)
    assert dtc_details(client, DESC, CRC)["extended"]["occurrence_counter"] == 1


def test_read_dtc_information_negative_responses(client):
    assert raw(client, b"\x19") == b"\x7f\x19\x13"
    assert raw(client, b"\x19\x02") == b"\x7f\x19\x13"
    assert raw(client, b"\x19\x03") == b"\x7f\x19\x12"
    assert raw(client, b"\x19\x14") == b"\x7f\x19\x12"
    assert raw(client, b"\x19\x04\x12\x34\x56\x01") == b"\x7f\x19\x31"  # unknown DTC
    assert raw(client, b"\x19\x04" + SENSOR_LOST.to_bytes(3, "big") + b"\x07") == b"\x7f\x19\x31"
    assert raw(client, b"\x19\x06" + SENSOR_LOST.to_bytes(3, "big") + b"\x09") == b"\x7f\x19\x31"
    assert raw(client, b"\x19\x06" + SENSOR_LOST.to_bytes(3, "big")) == b"\x7f\x19\x13"
    # a multi-frame answer: can-isotp paces consecutive frames by STmin on the wall clock, and a stepped ECU cycle
    # takes far less than 1 ms of wall time, so allow more cycles than for a single frame
    supported = raw(client, b"\x19\x0a", cycles=5000)
    assert supported[:3] == b"\x59\x0a\xff" and len(supported) == 3 + 4 * len(DESC.dtcs)
    assert {int.from_bytes(supported[i:i + 3], "big") for i in range(3, len(supported), 4)} == set(DESC.dtcs)


def test_clear_and_dtc_setting_negative_responses(ecu, client):
    assert raw(client, b"\x14\x12\x34\x56") == b"\x7f\x14\x31"
    assert raw(client, b"\x14\xff\xff") == b"\x7f\x14\x13"
    assert nrc(client.control_dtc_setting, 0x02) == 0x7F  # default session
    client.change_session(0x03)
    assert raw(client, b"\x85\x03") == b"\x7f\x85\x12"
    assert raw(client, b"\x85\x02\x00") == b"\x7f\x85\x13"
    client.control_dtc_setting(0x02)  # off: a dropout is not recorded
    ecu.speed_mps, ecu.demand_nm = 20.0, 0.0
    ecu.step(5)
    ecu.sensor = False
    ecu.step(30)
    assert not ecu.node.dtc.records[SENSOR_LOST].status & D.CDTC
    client.control_dtc_setting(0x01)
    ecu.step(2)
    assert ecu.node.dtc.records[SENSOR_LOST].status & D.CDTC
    assert raw(client, b"\x85\x82") is None  # suppressed positive response
    ecu.clock.t += 6.0  # S3 expiry turns the setting back on
    ecu.step()
    assert ecu.node.dtc.setting_enabled and ecu.node.server.session == 0x01


def test_pending_and_aging_over_operation_cycles(ecu, client):
    ecu.speed_mps = 20.0
    ecu.step(5)
    ecu.sensor = False
    ecu.step(15)
    ecu.sensor = True
    ecu.step(40)
    rec = ecu.node.dtc.records[SENSOR_LOST]
    assert rec.status & D.PDTC and rec.status & D.CDTC
    client.ecu_reset(0x01)  # end of a cycle in which it failed: pending stays, aging 0
    ecu.step(40)
    assert rec.status & D.PDTC and rec.aging == 0 and not rec.status & D.TFTOC
    client.ecu_reset(0x01)  # a whole cycle passed: pending clears, aging 1
    ecu.step(40)
    assert not rec.status & D.PDTC and rec.status & D.CDTC and rec.aging == 1
    client.ecu_reset(0x01)  # aging threshold 2 in this fixture: confirmed clears, the DTC has aged out
    ecu.step(2)
    assert not rec.status & D.CDTC and not rec.status & D.WIR and rec.status & D.TFSLC
    assert read_dtcs(client, D.CDTC) == []


# ------------------------------------------------------------------ final responses after the NVM write (ecu.diag.nvm)
class GatedStore:
    """The ECU process's store (a writer thread), whose writes wait for ``gate`` and fail while ``fail``."""

    def __new__(cls, folder):
        import threading

        from ecu.diag.nvm import NvmStore

        class _Gated(NvmStore):
            def _write_file(self, name, data):
                assert self.gate.wait(20)
                if self.fail:
                    raise OSError(28, "No space left on device")
                super()._write_file(name, data)

        store = _Gated(folder, background=True)
        store.gate, store.fail = threading.Event(), False
        store.gate.set()
        return store


def _wdbi(value: float) -> bytes:
    return b"\x2e" + TARGET.to_bytes(2, "big") + DESC.did_by_name("target_slip").encode(value)


def test_calibration_final_response_waits_for_the_nvm_write_and_reports_its_failure(tmp_path, secret, monkeypatch):
    import diag_util

    monkeypatch.setattr(diag_util, "NvmStore", GatedStore)
    ecu = SteppedEcu(tmp_path / "nvm", secret)
    ecu.step(5)
    client = make_client(ecu, secret)
    client.change_session(0x03)
    client.unlock_security_access(1)
    store = ecu.node.nvm
    store.gate.clear()  # the disk is slow: the block waits in the writer thread
    assert raw(client, _wdbi(0.15), cycles=200) is None  # 200 cycles: only 0x78, no final response yet
    assert ecu.app.config.target_slip == pytest.approx(0.15)  # applied between two cycles
    assert raw(client, b"\x22" + TARGET.to_bytes(2, "big")) == b"\x7f\x22\x21"  # busy: its write is not done
    store.gate.set()
    conn = client.conn
    conn.max_cycles = 5000
    assert conn.wait_frame(exception=False) == b"\x6e" + TARGET.to_bytes(2, "big")  # then the final answer
    assert json.loads((tmp_path / "nvm" / "calibration.json").read_text())["data"]["values"] == {
        "target_slip": pytest.approx(0.15)}
    store.fail = True  # the next write fails: generalProgrammingFailure, and the ECU goes on
    assert _after_the_write(client, store, _wdbi(0.18)) == b"\x7f\x2e\x72"
    assert "calibration" in store.write_errors and store.failed_writes
    store.fail = False
    assert _after_the_write(client, store, _wdbi(0.17)) == b"\x6e" + TARGET.to_bytes(2, "big")
    assert store.close()


def _after_the_write(client, store, payload: bytes) -> bytes | None:
    """The final response to a write request, once the writer thread has done the block (its pace is the host's,
    not the stepped cycles': a burst of cycles holds the GIL it needs)."""
    conn = client.conn
    conn.empty_rxqueue()
    conn.send(payload)
    conn.max_cycles = 50
    assert conn.wait_frame(exception=False) == bytes((0x7F, payload[0], 0x78))
    client.conn.ecu.step(5)  # the write is applied between two cycles and handed to the store
    assert store.sync()
    return conn.wait_frame(exception=False)
