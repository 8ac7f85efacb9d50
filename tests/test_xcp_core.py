"""The ECU's XCP slave, command by command, against the byte layouts of ASAM MCD-1 XCP 1.x (parts 2 and 3, XCP on
CAN), parsed with pyxcp's own response structures (pyxcp.types) where pyxcp has one: what pyxcp sends and
expects is what the slave must speak. Stepped in process on simulated time (tests/xcp_util.py)."""

from __future__ import annotations

import struct
import zlib

import pytest
from pyxcp import types as xt

from ecu.xcp import protocol as p
from ecu.xcp.memory import CAL_BASE, MEAS_BASE
from tests.diag_util import SteppedEcu, write_secret
from tests.xcp_util import XcpStepper

INTEL = {"byteOrder": xt.ByteOrder.INTEL}


@pytest.fixture
def rig(tmp_path):
    secret = write_secret(tmp_path / "secret")
    ecu = SteppedEcu(tmp_path / "nvm", secret)
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 25.0, 0.12, 800.0
    ecu.step(5)
    return XcpStepper(ecu, secret)


def err(code: int) -> bytes:
    return bytes((p.PID_ERR, code))


def meas(rig, name):
    return next(q for q in rig.ecu.node.xcp.image.measurements if q.name == name)


def char(rig, name):
    return next(q for q in rig.ecu.node.xcp.image.characteristics if q.name == name)


def set_mta(rig, address):
    assert rig.cmd(bytes((p.SET_MTA, 0, 0, 0)) + struct.pack("<I", address)) == b"\xff"


def test_command_codes_are_pyxcps():
    for name in ("CONNECT", "DISCONNECT", "GET_STATUS", "SYNCH", "GET_COMM_MODE_INFO", "GET_ID", "GET_SEED",
                 "UNLOCK", "SET_MTA", "UPLOAD", "SHORT_UPLOAD", "BUILD_CHECKSUM", "DOWNLOAD", "SHORT_DOWNLOAD",
                 "SET_CAL_PAGE", "GET_CAL_PAGE", "COPY_CAL_PAGE", "SET_DAQ_PTR", "WRITE_DAQ", "SET_DAQ_LIST_MODE",
                 "GET_DAQ_LIST_MODE", "START_STOP_DAQ_LIST", "START_STOP_SYNCH", "GET_DAQ_CLOCK",
                 "GET_DAQ_PROCESSOR_INFO", "GET_DAQ_RESOLUTION_INFO", "GET_DAQ_EVENT_INFO", "FREE_DAQ",
                 "ALLOC_DAQ", "ALLOC_ODT", "ALLOC_ODT_ENTRY"):
        assert getattr(p, name) == int(getattr(xt.Command, name)), name
    for code in p.ERROR_CODES:
        assert xt.XcpError.parse(bytes((code,))) != code or code == 0  # pyxcp knows it by name


def test_silent_until_connect_then_connect_layout(rig):
    for cmd in (bytes((p.GET_STATUS,)), bytes((p.SYNCH,)), bytes((p.UPLOAD, 4)), b"\x00", b"\xab\xcd"):
        assert rig.cmd(cmd, ) is None
    r = rig.connect()
    assert r == bytes((0xFF, 0x05, 0xC0, 8, 8, 0, 1, 1))
    res = xt.ConnectResponse.parse(r[1:], byteOrder=xt.ByteOrder.INTEL)
    assert res.resource.calpag and res.resource.daq and not res.resource.pgm and not res.resource.stim
    assert res.commModeBasic.byteOrder == "INTEL" and res.commModeBasic.addressGranularity == "BYTE"
    assert res.commModeBasic.slaveBlockMode and res.commModeBasic.optional
    assert (res.maxCto, res.maxDto) == (8, 8)
    assert rig.connect() == r  # CONNECT while connected: positive again


def test_status_synch_comm_mode(rig):
    rig.connect()
    st = xt.GetStatusResponse.parse(rig.cmd(bytes((p.GET_STATUS,)))[1:], **INTEL)
    assert st.resourceProtectionStatus.calpag and st.resourceProtectionStatus.daq
    assert not st.sessionStatus.daqRunning
    assert rig.cmd(bytes((p.SYNCH,))) == err(p.ERR_CMD_SYNCH)
    cm = xt.GetCommModeInfoResponse.parse(rig.cmd(bytes((p.GET_COMM_MODE_INFO,)))[1:], **INTEL)
    assert not cm.commModeOptional.masterBlockMode and not cm.commModeOptional.interleavedMode
    assert rig.cmd(bytes((p.DISCONNECT,))) == b"\xff"
    assert rig.cmd(bytes((p.GET_STATUS,))) is None


def test_unknown_and_short_commands(rig):
    rig.connect()
    assert rig.cmd(bytes((0xC9,))) == err(p.ERR_CMD_UNKNOWN)  # PROGRAM_START: no PGM resource
    assert rig.cmd(bytes((p.SET_MTA, 0, 0))) == err(p.ERR_CMD_SYNTAX)
    assert rig.cmd(bytes((p.GET_ID,))) == err(p.ERR_CMD_SYNTAX)


def test_get_id_sets_the_mta_to_the_a2l_name(rig):
    rig.connect()
    r = rig.cmd(bytes((p.GET_ID, 1)))
    gid = xt.GetIDResponse.parse(r[1:], **INTEL)
    assert gid.mode == 0 and gid.length == len("abs_ecu")
    assert rig.cmd(bytes((p.UPLOAD, gid.length))) == b"\xffabs_ecu"
    r = rig.cmd(bytes((p.GET_ID, 0)))
    n = struct.unpack_from("<I", r, 4)[0]
    text = rig.cmd(bytes((p.UPLOAD, n)), frames=-(-n // 7))[1:]
    assert text.decode() == "ABS-MMAC-0001 abs-mmac-hil 0.1.0"
    assert struct.unpack_from("<I", rig.cmd(bytes((p.GET_ID, 3))), 4)[0] == 0  # not available: length 0


def test_short_upload_reads_what_the_ecu_holds(rig):
    rig.connect()
    app = rig.ecu.app
    q = meas(rig, "slip")
    raw = struct.unpack("<h", rig.short_upload(q.address, 2))[0]
    assert raw == round(app.ctrl.slip / 1e-4) and raw != 0
    q = meas(rig, "cycle_count")
    assert struct.unpack("<I", rig.short_upload(q.address, 4))[0] == app.cycle_count - 1  # the cycle that answered
    assert rig.cmd(bytes((p.SHORT_UPLOAD, 8, 0, 0)) + struct.pack("<I", q.address)) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.SHORT_UPLOAD, 2, 0, 0)) + struct.pack("<I", 0x0300_0000)) == err(p.ERR_ACCESS_DENIED)
    assert rig.cmd(bytes((p.SHORT_UPLOAD, 2, 0, 1)) + struct.pack("<I", q.address)) == err(p.ERR_OUT_OF_RANGE)


def test_block_upload_and_checksum(rig):
    rig.connect()
    size = rig.ecu.node.xcp.image.cal_size
    set_mta(rig, CAL_BASE)
    data = rig.cmd(bytes((p.UPLOAD, size)), frames=-(-size // 7))[1:]
    cfg = rig.ecu.app.config
    assert struct.unpack_from("<H", data, char(rig, "target_slip").address - CAL_BASE)[0] == round(
        cfg.target_slip / 1e-4)
    assert struct.unpack_from("<H", data, char(rig, "torque_max_nm").address - CAL_BASE)[0] == round(
        cfg.torque_max_nm / 0.1)
    set_mta(rig, CAL_BASE)
    r = rig.cmd(bytes((p.BUILD_CHECKSUM, 0, 0, 0)) + struct.pack("<I", size))
    cs = xt.BuildChecksumResponse.parse(r[1:], **INTEL)
    assert cs.checksumType == "XCP_CRC_32" and cs.checksum == zlib.crc32(data)
    set_mta(rig, MEAS_BASE + 10**6)
    assert rig.cmd(bytes((p.BUILD_CHECKSUM, 0, 0, 0)) + struct.pack("<I", 4)) == err(p.ERR_ACCESS_DENIED)


def test_calibration_and_daq_are_locked_until_unlocked(rig, tmp_path):
    rig.connect()
    assert rig.cmd(bytes((p.GET_CAL_PAGE, 1, 0))) == err(p.ERR_ACCESS_LOCKED)
    assert rig.cmd(bytes((p.DOWNLOAD, 2, 0, 0))) == err(p.ERR_ACCESS_LOCKED)
    assert rig.cmd(bytes((p.FREE_DAQ,))) == err(p.ERR_ACCESS_LOCKED)
    assert rig.cmd(bytes((p.GET_SEED, 0, p.RES_PGM))) == b"\xff\x00"  # not protected: no seed
    assert rig.cmd(bytes((p.GET_SEED, 0, 0x03))) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.UNLOCK, 16)) + bytes(6)) == err(p.ERR_SEQUENCE)
    assert rig.unlock(p.RES_CAL_PAG) == p.RES_DAQ
    assert rig.cmd(bytes((p.GET_CAL_PAGE, 1, 0))) == bytes((0xFF, 0, 0, 0))
    assert rig.cmd(bytes((p.FREE_DAQ,))) == err(p.ERR_ACCESS_LOCKED)
    assert rig.unlock(p.RES_DAQ) == 0
    assert rig.cmd(bytes((p.GET_SEED, 0, p.RES_DAQ))) == b"\xff\x00"  # unlocked: no seed
    assert rig.cmd(bytes((p.FREE_DAQ,))) == b"\xff"
    rig.cmd(bytes((p.DISCONNECT,)))
    rig.connect()
    assert rig.cmd(bytes((p.FREE_DAQ,))) == err(p.ERR_ACCESS_LOCKED)  # relocked by the new session


def test_seed_comes_in_two_parts_and_a_wrong_key_ends_the_session(rig):
    rig.connect()
    r = rig.cmd(bytes((p.GET_SEED, 0, p.RES_CAL_PAG)))
    assert r[1] == 12 and len(r) == 8
    r2 = rig.cmd(bytes((p.GET_SEED, 1, p.RES_CAL_PAG)))
    assert r2[1] == 6 and len(r2) == 8
    assert rig.cmd(bytes((p.GET_SEED, 1, p.RES_CAL_PAG))) == err(p.ERR_SEQUENCE)
    assert rig.cmd(bytes((p.UNLOCK, 16)) + bytes(6)) == bytes((0xFF, 0x05))
    assert rig.cmd(bytes((p.UNLOCK, 9)) + bytes(6)) == err(p.ERR_SEQUENCE)  # 10 remain, not 9
    for _ in range(3):
        rig.connect()
        rig.cmd(bytes((p.GET_SEED, 0, p.RES_CAL_PAG)))
        rig.cmd(bytes((p.UNLOCK, 16)) + bytes(6))
        rig.cmd(bytes((p.UNLOCK, 10)) + bytes(6))
        assert rig.cmd(bytes((p.UNLOCK, 4)) + bytes(4)) == err(p.ERR_ACCESS_LOCKED)
        assert rig.cmd(bytes((p.GET_STATUS,))) is None  # disconnected
    rig.connect()
    assert rig.cmd(bytes((p.GET_SEED, 0, p.RES_CAL_PAG))) == err(p.ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE)
    rig.ecu.clock.t += rig.ecu.node.cfg.security_delay_s
    assert rig.unlock(p.RES_CAL_PAG) == p.RES_DAQ


def download(rig, name, raw, fmt="<H"):
    set_mta(rig, char(rig, name).address)
    data = struct.pack(fmt, raw)
    return rig.cmd(bytes((p.DOWNLOAD, len(data))) + data)


def test_download_to_the_working_page_applies_between_cycles_and_is_not_persisted(rig):
    rig.connect()
    rig.unlock(p.RES_CAL_PAG)
    app, node = rig.ecu.app, rig.ecu.node
    set_mta(rig, char(rig, "target_slip").address)
    rig.send(bytes((p.DOWNLOAD, 2)) + struct.pack("<H", 1500))
    seen = []
    for _ in range(6):
        before = app.config.target_slip
        rig.ecu.step()
        got = [bytes(m.data) for m in rig.ecu.frames if m.arbitration_id == 0x2F1]
        seen.append((before, app.config.target_slip, got))
    changed = [i for i, (b, a, _) in enumerate(seen) if b != a]
    answered = [i for i, (_, _, g) in enumerate(seen) if g]
    assert len(changed) == 1 and answered == changed[1:] + [changed[0]] and seen[changed[0]][1] == 0.15
    assert seen[changed[0]][2] == [b"\xff"]  # answered in the cycle that applied it (at its start)
    assert node.nvm.read("calibration") is None  # working page: RAM only
    assert struct.unpack("<H", rig.short_upload(char(rig, "target_slip").address, 2))[0] == 1500


def test_download_errors(rig):
    rig.connect()
    rig.unlock(p.RES_CAL_PAG)
    before = rig.ecu.app.config
    assert download(rig, "target_slip", 0) == err(p.ERR_OUT_OF_RANGE)  # target_slip > 0 (typed config)
    assert download(rig, "target_slip", 10001) == err(p.ERR_OUT_OF_RANGE)  # < 1
    set_mta(rig, meas(rig, "slip").address)
    assert rig.cmd(bytes((p.DOWNLOAD, 2, 0, 0))) == err(p.ERR_WRITE_PROTECTED)
    set_mta(rig, 0x0500_0000)
    assert rig.cmd(bytes((p.DOWNLOAD, 2, 0, 0))) == err(p.ERR_ACCESS_DENIED)
    assert rig.cmd(bytes((p.DOWNLOAD, 7)) + bytes(6)) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.DOWNLOAD, 4, 0))) == err(p.ERR_CMD_SYNTAX)
    assert rig.cmd(bytes((p.SHORT_DOWNLOAD, 2, 0, 0)) + struct.pack("<I", CAL_BASE)) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.SET_CAL_PAGE, 0x02, 0, 1))) == b"\xff"
    assert download(rig, "target_slip", 1500) == err(p.ERR_WRITE_PROTECTED)  # the reference page is flash
    assert rig.ecu.app.config == before


def test_pages_copy_and_switch(rig):
    rig.connect()
    rig.unlock(p.RES_CAL_PAG)
    app, node = rig.ecu.app, rig.ecu.node
    reference = app.config.target_slip
    assert download(rig, "target_slip", 1500) == b"\xff"
    assert rig.cmd(bytes((p.GET_CAL_PAGE, 0x01, 0))) == bytes((0xFF, 0, 0, 0))
    assert rig.cmd(bytes((p.SET_CAL_PAGE, 0x01, 0, 1))) == b"\xff"  # the ECU on the reference page
    assert app.config.target_slip == reference
    assert rig.cmd(bytes((p.GET_CAL_PAGE, 0x01, 0))) == bytes((0xFF, 0, 0, 1))
    assert rig.cmd(bytes((p.GET_CAL_PAGE, 0x02, 0))) == bytes((0xFF, 0, 0, 0))
    assert struct.unpack("<H", rig.short_upload(char(rig, "target_slip").address, 2))[0] == 1500
    assert rig.cmd(bytes((p.SET_CAL_PAGE, 0x83, 0, 0))) == b"\xff"  # both back to the working page
    assert app.config.target_slip == 0.15
    assert rig.cmd(bytes((p.SET_CAL_PAGE, 0x00, 0, 0))) == err(p.ERR_MODE_NOT_VALID)
    assert rig.cmd(bytes((p.SET_CAL_PAGE, 0x01, 1, 0))) == err(p.ERR_SEGMENT_NOT_VALID)
    assert rig.cmd(bytes((p.SET_CAL_PAGE, 0x01, 0, 2))) == err(p.ERR_PAGE_NOT_VALID)
    assert rig.cmd(bytes((p.GET_CAL_PAGE, 0x03, 0))) == err(p.ERR_MODE_NOT_VALID)
    assert rig.cmd(bytes((p.COPY_CAL_PAGE, 0, 0, 0, 2))) == err(p.ERR_PAGE_NOT_VALID)
    assert rig.cmd(bytes((p.COPY_CAL_PAGE, 1, 0, 0, 1))) == err(p.ERR_SEGMENT_NOT_VALID)
    assert node.nvm.read("calibration") is None
    assert rig.cmd(bytes((p.COPY_CAL_PAGE, 0, 0, 0, 1))) == b"\xff"  # working -> reference: persisted
    assert node.nvm.read("calibration") == {"values": {"target_slip": 0.15}}
    assert download(rig, "target_slip", 1800) == b"\xff"
    assert rig.cmd(bytes((p.COPY_CAL_PAGE, 0, 1, 0, 0))) == b"\xff"  # reference -> working
    assert app.config.target_slip == 0.15


def test_ecu_reset_loses_the_working_page(rig):
    rig.connect()
    rig.unlock(p.RES_CAL_PAG)
    reference = rig.ecu.app.config.target_slip
    assert download(rig, "target_slip", 1500) == b"\xff" and rig.ecu.app.config.target_slip == 0.15
    rig.ecu.node.ecu_reset(0x01)
    assert rig.ecu.app.config.target_slip == reference


# ---------------------------------------------------------------------- DAQ
def daq_setup(rig, lists, *, timestamps=True, prescaler=1):
    """lists: [(event, [[measurement names of ODT 0], [... ODT 1]])]; returns the first PIDs."""
    ok = b"\xff"
    assert rig.cmd(bytes((p.FREE_DAQ,))) == ok
    assert rig.cmd(bytes((p.ALLOC_DAQ, 0)) + struct.pack("<H", len(lists))) == ok
    for i, (_, odts) in enumerate(lists):
        assert rig.cmd(bytes((p.ALLOC_ODT, 0)) + struct.pack("<H", i) + bytes((len(odts),))) == ok
    for i, (_, odts) in enumerate(lists):
        for j, names in enumerate(odts):
            assert rig.cmd(bytes((p.ALLOC_ODT_ENTRY, 0)) + struct.pack("<H", i) + bytes((j, len(names)))) == ok
    for i, (_, odts) in enumerate(lists):
        for j, names in enumerate(odts):
            assert rig.cmd(bytes((p.SET_DAQ_PTR, 0)) + struct.pack("<H", i) + bytes((j, 0))) == ok
            for n in names:
                q = meas(rig, n)
                assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, q.size, 0)) + struct.pack("<I", q.address)) == ok
    pids = []
    for i, (event, _) in enumerate(lists):
        mode = p.MODE_TIMESTAMP if timestamps else 0
        assert rig.cmd(bytes((p.SET_DAQ_LIST_MODE, mode)) + struct.pack("<HH", i, event)
                       + bytes((prescaler, 0))) == ok
        r = rig.cmd(bytes((p.START_STOP_DAQ_LIST, 2)) + struct.pack("<H", i))
        pids.append(xt.StartStopDaqListResponse.parse(r[1:]).firstPid)
    return pids


@pytest.fixture
def daq_rig(rig):
    rig.connect()
    rig.unlock(p.RES_DAQ)
    return rig


def test_daq_info_layouts(daq_rig):
    rig = daq_rig
    dpi = xt.GetDaqProcessorInfoResponse.parse(rig.cmd(bytes((p.GET_DAQ_PROCESSOR_INFO,)))[1:], **INTEL)
    assert dpi.daqProperties.daqConfigType == "DYNAMIC" and dpi.daqProperties.timestampSupported
    assert dpi.daqProperties.prescalerSupported and not dpi.daqProperties.pidOffSupported
    assert (dpi.maxDaq, dpi.maxEventChannel, dpi.minDaq) == (8, 2, 0)
    assert dpi.daqKeyByte.Identification_Field == "IDF_ABS_ODT_NUMBER"
    dri = xt.GetDaqResolutionInfoResponse.parse(rig.cmd(bytes((p.GET_DAQ_RESOLUTION_INFO,)))[1:], **INTEL)
    assert dri.timestampMode.size == "S2" and not dri.timestampMode.fixed
    assert dri.timestampMode.unit == "DAQ_TIMESTAMP_UNIT_1US" and dri.timestampTicks == 1000
    assert dri.maxOdtEntrySizeDaq == 7 and dri.granularityOdtEntrySizeDaq == 1
    for event, (name, cycle_ms) in enumerate((("1 ms cycle", 1), ("10 ms", 10))):
        r = rig.cmd(bytes((p.GET_DAQ_EVENT_INFO, 0)) + struct.pack("<H", event))
        eci = xt.GetEventChannelInfoResponse.parse(r[1:], **INTEL)
        assert eci.daqEventProperties.daq and eci.eventChannelTimeCycle == cycle_ms
        assert eci.eventChannelTimeUnit == "EVENT_CHANNEL_TIME_UNIT_1MS"
        n = eci.eventChannelNameLength
        assert rig.cmd(bytes((p.UPLOAD, n)), frames=-(-n // 7))[1:].decode() == name
    assert rig.cmd(bytes((p.GET_DAQ_EVENT_INFO, 0, 2, 0))) == err(p.ERR_OUT_OF_RANGE)


def test_daq_allocation_sequence_and_limits(daq_rig):
    rig = daq_rig
    assert rig.cmd(bytes((p.FREE_DAQ,))) == b"\xff"
    assert rig.cmd(bytes((p.ALLOC_ODT, 0, 0, 0, 1))) == err(p.ERR_SEQUENCE)
    assert rig.cmd(bytes((p.ALLOC_DAQ, 0, 9, 0))) == err(p.ERR_MEMORY_OVERFLOW)
    assert rig.cmd(bytes((p.ALLOC_DAQ, 0, 2, 0))) == b"\xff"
    assert rig.cmd(bytes((p.ALLOC_ODT_ENTRY, 0, 0, 0, 0, 1))) == err(p.ERR_SEQUENCE)
    assert rig.cmd(bytes((p.ALLOC_ODT, 0, 2, 0, 1))) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.ALLOC_ODT, 0, 0, 0, 33))) == err(p.ERR_MEMORY_OVERFLOW)
    assert rig.cmd(bytes((p.ALLOC_ODT, 0, 0, 0, 1))) == b"\xff"
    assert rig.cmd(bytes((p.ALLOC_ODT_ENTRY, 0, 0, 0, 0, 2))) == b"\xff"
    assert rig.cmd(bytes((p.ALLOC_DAQ, 0, 1, 0))) == err(p.ERR_SEQUENCE)
    assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, 2, 0)) + struct.pack("<I", MEAS_BASE)) == err(p.ERR_SEQUENCE)
    assert rig.cmd(bytes((p.SET_DAQ_PTR, 0, 0, 0, 0, 2))) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.SET_DAQ_PTR, 0, 0, 0, 0, 0))) == b"\xff"
    assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, 8, 0)) + struct.pack("<I", MEAS_BASE)) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.WRITE_DAQ, 3, 2, 0)) + struct.pack("<I", MEAS_BASE)) == err(p.ERR_OUT_OF_RANGE)
    assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, 2, 0)) + struct.pack("<I", 0x7000_0000)) == err(p.ERR_ACCESS_DENIED)
    # a list without its mode (no event) or with unwritten entries cannot start
    assert rig.cmd(bytes((p.START_STOP_DAQ_LIST, 1, 0, 0))) == err(p.ERR_DAQ_CONFIG)
    assert rig.cmd(bytes((p.SET_DAQ_LIST_MODE, 0x02, 0, 0, 0, 0, 1, 0))) == err(p.ERR_MODE_NOT_VALID)  # STIM
    assert rig.cmd(bytes((p.SET_DAQ_LIST_MODE, 0x10, 0, 0, 5, 0, 1, 0))) == err(p.ERR_OUT_OF_RANGE)  # event 5
    assert rig.cmd(bytes((p.START_STOP_SYNCH, 3))) == err(p.ERR_MODE_NOT_VALID)


def test_a_timestamp_and_six_bytes_do_not_fit_one_dto(daq_rig):
    rig = daq_rig
    rig.cmd(bytes((p.FREE_DAQ,)))
    rig.cmd(bytes((p.ALLOC_DAQ, 0, 1, 0)))
    rig.cmd(bytes((p.ALLOC_ODT, 0, 0, 0, 1)))
    rig.cmd(bytes((p.ALLOC_ODT_ENTRY, 0, 0, 0, 0, 1)))
    rig.cmd(bytes((p.SET_DAQ_PTR, 0, 0, 0, 0, 0)))
    assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, 6, 0)) + struct.pack("<I", MEAS_BASE)) == b"\xff"
    rig.cmd(bytes((p.SET_DAQ_LIST_MODE, 0x10, 0, 0, 0, 0, 1, 0)))
    assert rig.cmd(bytes((p.START_STOP_DAQ_LIST, 1, 0, 0))) == err(p.ERR_DAQ_CONFIG)
    rig.cmd(bytes((p.SET_DAQ_LIST_MODE, 0x00, 0, 0, 0, 0, 1, 0)))  # without the timestamp it fits
    assert rig.cmd(bytes((p.START_STOP_DAQ_LIST, 1, 0, 0))) == bytes((0xFF, 0))


def test_daq_run_two_events(daq_rig):
    rig = daq_rig
    fast = [["slip", "torque_cmd_nm"]]
    slow = [["mu_hat", "slip_setpoint", "active_model"], ["vehicle_speed_mps", "ecu_mode", "cycle_count"]]
    assert daq_setup(rig, [(0, fast), (1, slow)]) == [0, 1]
    mode = xt.GetDaqListModeResponse.parse(rig.cmd(bytes((p.GET_DAQ_LIST_MODE, 0, 1, 0)))[1:], **INTEL)
    assert mode.currentMode.selected and mode.currentMode.timestamp and not mode.currentMode.running
    assert mode.currentEventChannel == 1 and mode.currentPrescaler == 1
    assert rig.cmd(bytes((p.START_STOP_SYNCH, 1))) == b"\xff"
    st = xt.GetStatusResponse.parse(rig.cmd(bytes((p.GET_STATUS,)))[1:], **INTEL)
    assert st.sessionStatus.daqRunning
    rig.dtos.clear()
    rig.run(100)
    app = rig.ecu.app
    by_pid: dict[int, list] = {0: [], 1: [], 2: []}
    for cycle, d in rig.dtos:
        by_pid[d[0]].append((cycle, d))
    assert len(by_pid[0]) == 100 and len(by_pid[1]) == len(by_pid[2]) == 10
    stamps = [struct.unpack_from("<H", d, 1)[0] for _, d in by_pid[0]]
    assert stamps == [c & 0xFFFF for c, _ in by_pid[0]] and all(b - a == 1 for a, b in zip(stamps, stamps[1:]))
    slow_stamps = [struct.unpack_from("<H", d, 1)[0] for _, d in by_pid[1]]
    assert all(b - a == 10 for a, b in zip(slow_stamps, slow_stamps[1:]))
    assert all(len(d) == 1 + 2 + 4 for _, d in by_pid[0]) and all(len(d) == 1 + 2 + 1 + 4 for _, d in by_pid[2])
    cycle, last = by_pid[0][-1]
    slip, torque = struct.unpack_from("<hH", last, 3)
    assert slip == round(app.ctrl.slip / 1e-4) and torque == round(app.ctrl.torque_cmd_nm / 0.1) and torque > 0
    assert struct.unpack_from("<I", by_pid[2][-1][1], 4)[0] == by_pid[2][-1][0]  # cycle_count as sampled
    # GET_DAQ_CLOCK: the ECU cycle in DAQ timestamp ticks
    r = rig.cmd(bytes((p.GET_DAQ_CLOCK,)))
    assert abs(struct.unpack_from("<I", r, 4)[0] - app.cycle_count) <= 1
    assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, 2, 0)) + struct.pack("<I", MEAS_BASE)) == err(p.ERR_DAQ_ACTIVE)
    assert rig.cmd(bytes((p.ALLOC_DAQ, 0, 1, 0))) == err(p.ERR_DAQ_ACTIVE)
    assert rig.cmd(bytes((p.START_STOP_DAQ_LIST, 0, 0, 0))) == bytes((0xFF, 0))  # stop the fast list only
    rig.dtos.clear()
    rig.run(20)
    assert {d[0] for _, d in rig.dtos} == {1, 2}
    assert rig.cmd(bytes((p.START_STOP_SYNCH, 0))) == b"\xff"
    rig.dtos.clear()
    rig.run(20)
    assert rig.dtos == []


def test_daq_prescaler_and_no_timestamp(daq_rig):
    rig = daq_rig
    daq_setup(rig, [(0, [["slip"]])], timestamps=False, prescaler=4)
    rig.cmd(bytes((p.START_STOP_SYNCH, 1)))
    rig.dtos.clear()
    rig.run(40)
    assert len(rig.dtos) == 10 and all(len(d) == 3 for _, d in rig.dtos)
    cycles = [c for c, _ in rig.dtos]
    assert all(b - a == 4 for a, b in zip(cycles, cycles[1:]))
    rig.cmd(bytes((p.DISCONNECT,)))
    rig.dtos.clear()
    rig.run(10)
    assert rig.dtos == []  # DISCONNECT stops DAQ
