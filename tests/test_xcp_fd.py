"""XCP on CAN FD (``[can] fd = true``): the slave on XcpCmdFd / XcpResFd with MAX_CTO = MAX_DTO = 64, its packets
FD frames with bit rate switch, padded to a CAN FD length past 8 bytes; uploads, downloads, seed and key and DTOs
in 64-byte packets; the Classical frames unanswered; an FD frame refused by a Classical CAN bus. Stepped in
process on simulated time (tests/xcp_util.py); pyxcp over the rig's bus: tests/test_xcp_bus_fd.py."""

from __future__ import annotations

import struct

import can
import pytest
from pyxcp import types as xt

from ecu.comms import dbc
from ecu.comms.unixbus import UnixDatagramBus
from ecu.xcp import protocol as p
from ecu.xcp.daq import FD_LENGTHS, fd_length
from tests.diag_util import SteppedEcu, write_secret
from tests.xcp_util import XcpStepper

INTEL = {"byteOrder": xt.ByteOrder.INTEL}
#: the slave's packets: any length up to 8, beyond it the CAN FD lengths (ISO 11898-1)
VALID_LENGTHS = set(range(1, 9)) | set(FD_LENGTHS)


def stepper(tmp_path, fd: bool) -> XcpStepper:
    tmp_path.mkdir(parents=True, exist_ok=True)
    secret = write_secret(tmp_path / "secret")
    ecu = SteppedEcu(tmp_path / "nvm", secret, can_fd=fd)
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 25.0, 0.12, 800.0
    ecu.step(5)
    return XcpStepper(ecu, secret)


@pytest.fixture
def rig(tmp_path):
    return stepper(tmp_path, True)


def meas(rig, name):
    return next(q for q in rig.ecu.node.xcp.image.measurements if q.name == name)


def char(rig, name):
    return next(q for q in rig.ecu.node.xcp.image.characteristics if q.name == name)


def test_fd_length_is_the_next_can_fd_length():
    assert [fd_length(n) for n in (1, 8, 9, 12, 13, 33, 48, 49, 64)] == [1, 8, 12, 12, 16, 48, 48, 64, 64]
    with pytest.raises(ValueError):
        fd_length(65)


def test_the_slave_is_on_the_fd_frames_and_connect_says_64(rig):
    node = rig.ecu.node
    assert node.xcp.cmd_frame == "XcpCmdFd" and node.xcp.res_frame == "XcpResFd"
    assert "XcpCmdFd" in node.rx_frames and "XcpCmd" not in node.rx_frames  # the ECU's bus filter
    assert dbc.message("XcpResFd").is_fd and dbc.bitrate_switch("XcpResFd") and dbc.message("XcpResFd").length == 64
    res = xt.ConnectResponse.parse(rig.connect()[1:], **INTEL)
    assert (res.maxCto, res.maxDto) == (64, 64)
    assert res.resource.calpag and res.resource.daq and res.commModeBasic.slaveBlockMode
    assert all(m.is_fd and m.bitrate_switch and len(m.data) in VALID_LENGTHS for m in rig.frames)


def test_a_classical_master_gets_no_answer_from_an_fd_slave_and_the_reverse(tmp_path):
    fd = stepper(tmp_path / "fd", True)
    fd.send(bytes((p.CONNECT, 0)))  # on XcpCmdFd's identifier, but a Classical frame: still a command
    classic_id = dbc.frame_id("XcpCmd")
    fd.ecu.app.on_frame(can.Message(arbitration_id=classic_id, data=bytes((p.CONNECT, 0)), is_extended_id=False))
    fd.run(10)
    assert len(fd.responses) == 1  # the FD command only
    classic = stepper(tmp_path / "classic", False)
    classic.ecu.app.on_frame(can.Message(arbitration_id=dbc.frame_id("XcpCmdFd"), data=bytes((p.CONNECT, 0)),
                                         is_extended_id=False, is_fd=True, bitrate_switch=True))
    classic.run(10)
    assert classic.responses == [] and not classic.ecu.node.xcp.connected


def test_seed_and_key_in_one_part_each(rig):
    rig.connect()
    r = rig.cmd(bytes((p.GET_SEED, 0, p.RES_CAL_PAG)))
    assert r[1] == 12 and len(r) == fd_length(2 + 12) == 16  # the whole seed, padded to 16
    assert rig.cmd(bytes((p.GET_SEED, 1, p.RES_CAL_PAG))) == bytes((p.PID_ERR, p.ERR_SEQUENCE))  # nothing left
    assert rig.unlock(p.RES_DAQ) == p.RES_CAL_PAG  # GET_SEED + one UNLOCK of all 16 key bytes
    assert len(rig.responses) == 2 + 1 + 1 + 1


def test_uploads_and_downloads_in_64_byte_packets(rig):
    rig.connect()
    rig.unlock(p.RES_CAL_PAG)
    image = rig.ecu.node.xcp.image
    meas_base = min(q.address for q in image.measurements)
    r = rig.cmd(bytes((p.SHORT_UPLOAD, image.meas_size, 0, 0)) + struct.pack("<I", meas_base))
    assert r[0] == p.PID_RES and len(r) == fd_length(1 + image.meas_size) and len(r) > 8
    assert rig.cmd(bytes((p.SHORT_UPLOAD, 64, 0, 0)) + struct.pack("<I", meas_base)) == bytes(
        (p.PID_ERR, p.ERR_OUT_OF_RANGE))
    # the identification segment (constant) in one UPLOAD packet instead of 8 on classic CAN
    ident_base, ident_end = min(a for a, _ in image.texts.values()), max(a + n for a, n in image.texts.values())
    n = ident_end - ident_base
    assert 8 < n <= 63
    rig.cmd(bytes((p.SET_MTA, 0, 0, 0)) + struct.pack("<I", ident_base))
    r = rig.cmd(bytes((p.UPLOAD, n)))
    assert len(rig.frames[-1].data) == fd_length(1 + n)
    assert r[1:1 + n] == bytes(image.read(ident_base, n, 0)) and r[1 + n:] == bytes(len(r) - 1 - n)
    # SHORT_DOWNLOAD needs MAX_CTO >= 9: on CAN FD it is there
    target = char(rig, "target_slip")
    cmd = bytes((p.SHORT_DOWNLOAD, 2, 0, 0)) + struct.pack("<I", target.address) + struct.pack("<H", 1500)
    assert rig.cmd(cmd) == b"\xff"
    assert rig.ecu.app.config.target_slip == pytest.approx(0.15)
    # DOWNLOAD of up to 62 bytes a CTO; 63 is out of range
    rig.cmd(bytes((p.SET_MTA, 0, 0, 0)) + struct.pack("<I", target.address))
    assert rig.cmd(bytes((p.DOWNLOAD, 63)) + bytes(62)) == bytes((p.PID_ERR, p.ERR_OUT_OF_RANGE))  # 64 bytes
    assert rig.cmd(bytes((p.DOWNLOAD, 2)) + struct.pack("<H", 1800)) == b"\xff"
    assert rig.ecu.app.config.target_slip == pytest.approx(0.18)


def _alloc_one_odt(rig, entries: list[tuple[int, int]], event: int = 0, timestamps: bool = True) -> bytes:
    ok = b"\xff"
    assert rig.cmd(bytes((p.FREE_DAQ,))) == ok
    assert rig.cmd(bytes((p.ALLOC_DAQ, 0, 1, 0))) == ok
    assert rig.cmd(bytes((p.ALLOC_ODT, 0, 0, 0, 1))) == ok
    assert rig.cmd(bytes((p.ALLOC_ODT_ENTRY, 0, 0, 0, 0, len(entries)))) == ok
    assert rig.cmd(bytes((p.SET_DAQ_PTR, 0, 0, 0, 0, 0))) == ok
    for address, size in entries:
        assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, size, 0)) + struct.pack("<I", address)) == ok
    mode = p.MODE_TIMESTAMP if timestamps else 0
    assert rig.cmd(bytes((p.SET_DAQ_LIST_MODE, mode, 0, 0, event, 0, 1, 0))) == ok
    return rig.cmd(bytes((p.START_STOP_DAQ_LIST, 1, 0, 0)))


def test_daq_odts_follow_max_dto(rig):
    rig.connect()
    rig.unlock(p.RES_DAQ)
    dri = xt.GetDaqResolutionInfoResponse.parse(rig.cmd(bytes((p.GET_DAQ_RESOLUTION_INFO,)))[1:], **INTEL)
    assert dri.maxOdtEntrySizeDaq == 63
    image = rig.ecu.node.xcp.image
    base, size = min(q.address for q in image.measurements), image.meas_size  # 40 bytes, one entry
    # PID + timestamp + 61 bytes = 64: one DTO; 62 bytes do not fit beside the timestamp
    assert _alloc_one_odt(rig, [(base, size), (base, 61 - size)]) == bytes((0xFF, 0))
    rig.dtos.clear()
    rig.run(3)
    assert [len(d) for _, d in rig.dtos] == [64] * 3
    assert rig.cmd(bytes((p.START_STOP_SYNCH, 0))) == b"\xff"
    assert _alloc_one_odt(rig, [(base, size), (base, 62 - size)]) == bytes((p.PID_ERR, p.ERR_DAQ_CONFIG))
    assert rig.cmd(bytes((p.WRITE_DAQ, 0xFF, 64, 0)) + struct.pack("<I", base)) == bytes(
        (p.PID_ERR, p.ERR_OUT_OF_RANGE))


def test_eight_measurements_in_one_padded_dto_every_cycle(rig):
    rig.connect()
    rig.unlock(p.RES_DAQ)
    names = ["slip", "slip_setpoint", "mu_hat", "torque_cmd_nm", "vehicle_speed_mps", "active_model", "ecu_mode",
             "cycle_count"]
    qs = [meas(rig, n) for n in names]
    size = 1 + 2 + sum(q.size for q in qs)
    assert size > 8
    assert _alloc_one_odt(rig, [(q.address, q.size) for q in qs]) == bytes((0xFF, 0))
    rig.dtos.clear()
    rig.run(50)
    assert len(rig.dtos) == 50  # one DTO a cycle: the 1 ms event
    assert all(len(d) == fd_length(size) and d[size:] == bytes(fd_length(size) - size) for _, d in rig.dtos)
    stamps = [struct.unpack_from("<H", d, 1)[0] for _, d in rig.dtos]
    assert stamps == [c & 0xFFFF for c, _ in rig.dtos]
    cycle, last = rig.dtos[-1]
    at = 3 + sum(q.size for q in qs[:-1])
    assert struct.unpack_from("<I", last, at)[0] == cycle  # cycle_count as sampled, at its place in the ODT


def test_a_classical_ecu_refuses_an_fd_frame_on_its_command_frame(tmp_path):
    """On a Classical CAN bus an FD frame is no frame of the bus: the slave takes no command from it, of any
    length, and counts it; the Classical CONNECT after it is answered."""
    rig = stepper(tmp_path, False)
    slave = rig.ecu.node.xcp
    for n in (2, 8, 12, 64):
        rig.ecu.app.on_frame(can.Message(arbitration_id=dbc.frame_id("XcpCmd"), data=bytes((p.CONNECT, 0)) + bytes(
            n - 2), is_extended_id=False, is_fd=True, bitrate_switch=True))
    rig.run(10)
    assert rig.responses == [] and not slave.connected and slave.rejected == 4
    assert xt.ConnectResponse.parse(rig.connect()[1:], **INTEL).maxCto == 8


def test_an_fd_xcp_frame_is_refused_by_a_classical_can_bus(rig, tmp_path):
    rig.connect()
    frame = rig.frames[-1]
    assert frame.is_fd and frame.arbitration_id == dbc.frame_id("XcpResFd")
    ch = str(tmp_path / "bus")
    with UnixDatagramBus(f"{ch}?bitrate=1M") as tx, UnixDatagramBus(f"{ch}?bitrate=1M") as rx:
        with pytest.raises(can.CanOperationError, match="Classical CAN bus"):
            tx.send(frame)
        assert rx.recv(0.05) is None
        assert tx.stats()["wire"]["rejected"] == {"fd_on_classic_bus": 1}


def test_fuzz_fd_commands_of_up_to_64_bytes(tmp_path):
    """10^5 random and truncated CTOs of up to 64 bytes into the FD slave: every answer a positive response of at most
    MAX_CTO bytes or a listed error (silence only while not connected); every frame it sends (responses, block
    uploads, the DTOs of whatever DAQ the fuzz started) an FD frame of a CAN FD length; the link answers after."""
    import random

    from tests.test_xcp_fuzz import CODES
    from tests.test_xcp_fuzz import frame as classic_frame

    rng = random.Random(64)
    rig = stepper(tmp_path, True)
    slave = rig.ecu.node.xcp
    answers = {"positive": 0, "error": 0, "silent": 0}
    for i in range(100_000):
        cmd = classic_frame(rng)
        if rng.random() < 0.3:  # FD-long: a command code and up to 63 parameter bytes
            cmd = bytes((rng.choice(CODES),)) + bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 64)))
        connected = slave.connected
        resp = slave.handle(cmd)
        if resp is None and slave._job is not None:
            slave.begin_cycle()
            resp, slave._held = slave._held[0], None
        if resp is None:
            assert not cmd or (not connected and cmd[0] != p.CONNECT), cmd.hex()
            answers["silent"] += 1
            continue
        assert 1 <= len(resp) <= 64, cmd.hex()
        if resp[0] == p.PID_ERR:
            assert len(resp) == 2 and resp[1] in p.ERROR_CODES, (cmd.hex(), resp.hex())
            answers["error"] += 1
        else:
            assert resp[0] == p.PID_RES, (cmd.hex(), resp.hex())
            answers["positive"] += 1
        m = slave._msg(resp)
        assert m.is_fd and len(m.data) == m.dlc and m.dlc in VALID_LENGTHS and bytes(m.data[:len(resp)]) == resp
        if i % 500 == 0:
            rig.run(1)  # the frames it sends are checked by the stepper (FD, BRS, length <= 64)
            assert all(len(f.data) in VALID_LENGTHS for f in rig.frames)
            assert all(len(d) in VALID_LENGTHS for _, d in rig.dtos)
    assert answers["positive"] > 1000 and answers["error"] > 10000 and answers["silent"] > 1000, answers
    assert slave.handle(bytes((p.CONNECT, 0)))[:4] == bytes((p.PID_RES, p.RES_CAL_PAG | p.RES_DAQ, 0xC0, 64))
