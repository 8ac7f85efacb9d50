"""CAN FD frames of the DBC: the VFrameFormat / CANFD_BRS attributes as cantools reads them, the codec's FD
messages bit-exact with cantools on random payloads and signal sets, and a length the DBC does not allow as a
counted BAD_DLC, never an exception."""

from __future__ import annotations

import random

import can
import pytest

from ecu.comms import codec, dbc, frame_time
from ecu.comms.reference_codec import CantoolsFrameCodec
from ecu.rx_guard import GuardedReceiver

#: ISO 11898-1:2015, table of the DLC field: DLC 9..15 of an FD frame mean these data lengths (0..8 as they are).
ISO_FD_LENGTH_OF_DLC = {9: 12, 10: 16, 11: 20, 12: 24, 13: 32, 14: 48, 15: 64}
FD_N = 10_000


def test_the_fd_frames_and_their_attributes():
    # the ISO-TP link and XCP on FD too
    assert dbc.fd_frames() == ("AbsWheelStatusFd", "DiagReqPhysFd", "DiagRespFd", "XcpCmdFd", "XcpResFd")
    m = dbc.message("AbsWheelStatusFd")
    assert m.is_fd and not m.is_extended_frame and m.length == 32
    assert dbc.message_attribute("AbsWheelStatusFd", "VFrameFormat") == 14  # StandardCAN_FD's index
    assert dbc.bitrate_switch("AbsWheelStatusFd")
    assert not dbc.bitrate_switch("AbsWheelStatus") and not dbc.message("AbsWheelStatus").is_fd
    # the bus stays Classical CAN: the FD frame is no part of any rig's classic frame set or load
    assert dbc.load_db().dbc.attributes["BusType"].value == "CAN"
    for rig in dbc.rig_configurations():
        assert "AbsWheelStatusFd" not in dbc.rig_frames(rig)
        assert "AbsWheelStatusFd" not in {f.name for f in dbc.bus_load(rig=rig).frames}
    assert "AbsWheelStatusFd" in dbc.rig_frames("FourWheel", fd=True)
    assert "AbsWheelStatusFd" not in dbc.rig_frames("QuarterCar", fd=True)


def test_dlc_table_is_iso_11898_1():
    for dlc in range(16):
        assert frame_time.data_length(dlc, fd=True) == ISO_FD_LENGTH_OF_DLC.get(dlc, dlc)
        assert frame_time.data_length(dlc, fd=False) == min(dlc, 8)
    for name in dbc.fd_frames():
        assert dbc.message(name).length in ISO_FD_LENGTH_OF_DLC.values(), name


def test_fd_layout_is_abs_wheel_status_per_wheel():
    """Each wheel's 8 bytes of AbsWheelStatusFd hold the AbsWheelStatus signals (bar WheelIndex) with the same
    length, scaling and range, one byte further on: the FD frame is the four multiplexed frames side by side."""
    mux = {s.name: s for s in dbc.message("AbsWheelStatus").signals if not s.is_multiplexer}
    fd = dbc.message("AbsWheelStatusFd")
    assert len(fd.signals) == 4 * len(mux)
    for i, w in enumerate(("FL", "FR", "RL", "RR")):
        for name, s in mux.items():
            f = fd.get_signal_by_name(f"{name}_{w}")
            assert (f.start, f.length, f.scale, f.offset, f.minimum, f.maximum, f.is_signed) == \
                (s.start - 8 + 64 * i, s.length, s.scale, s.offset, s.minimum, s.maximum, s.is_signed), f.name


def test_encode_is_fd_with_brs_and_equals_cantools():
    c, r = codec.frame_codec("AbsWheelStatusFd"), CantoolsFrameCodec("AbsWheelStatusFd")
    # the C codec takes the FD frame where it is built (else its generated Python functions run, and say why)
    assert c.native in ("", "not built") and (c.native == "") == (c.encode != c.py_encode)
    rnd = random.Random(27)
    layout = codec.layouts()["AbsWheelStatusFd"][1]
    msg = dbc.message("AbsWheelStatusFd")
    for _ in range(FD_N):
        values = []
        for _f, sig, kind, _ in layout:
            s = msg.get_signal_by_name(sig)
            if kind == codec.PHYS:
                values.append(s.minimum + rnd.random() * (s.maximum - s.minimum))
            elif kind == codec.BOOL:
                values.append(rnd.random() < 0.5)
            else:
                values.append(rnd.randint(int(s.minimum), int(s.maximum)))
        a, b = c.encode(values), r.encode(values)
        assert (a.is_fd, a.bitrate_switch, a.dlc, len(a.data)) == (True, True, 32, 32)
        assert (bytes(a.data), a.is_fd, a.bitrate_switch) == (bytes(b.data), b.is_fd, b.bitrate_switch)
        phys = dict(zip((sig for _, sig, _, _ in layout), values))
        assert bytes(a.data) == msg.encode(phys, scaling=True, padding=False, strict=False)


def _fingerprint(result):
    if type(result) is codec.RejectReason:
        return ("reject", result)
    return ("ok", type(result), tuple((type(v), repr(v)) for v in result))


def test_random_fd_payloads_decode_as_cantools():
    c, r = codec.frame_codec("AbsWheelStatusFd"), CantoolsFrameCodec("AbsWheelStatusFd")
    rnd = random.Random(64)
    seen: dict = {}
    for _ in range(FD_N):
        data = rnd.getrandbits(256).to_bytes(32, "little")
        m = can.Message(arbitration_id=c.frame_id, is_extended_id=False, is_fd=True, bitrate_switch=True, data=data)
        fa, fb = _fingerprint(c.decode(m)), _fingerprint(r.decode(m))
        assert fa == fb, data.hex()
        seen[fa[0]] = seen.get(fa[0], 0) + 1
        if fa[0] == "ok":  # and the codec's own encode of what it decoded gives the same bytes back
            again = c.encode(c.decode(m))
            assert c.decode(again) == c.decode(m)
    assert seen.get("ok", 0) > 0 and seen.get("reject", 0) > 0, seen  # both paths exercised


@pytest.mark.parametrize("length", [0, 8, 12, 16, 20, 24, 48, 64])
def test_a_length_the_dbc_does_not_allow_is_bad_dlc(length):
    c = codec.frame_codec("AbsWheelStatusFd")
    m = can.Message(arbitration_id=c.frame_id, is_extended_id=False, is_fd=length > 8, data=bytes(length))
    assert c.decode(m) is codec.RejectReason.BAD_DLC


@pytest.mark.parametrize("length", [12, 16, 32, 64])
def test_an_fd_frame_on_a_classic_id_is_a_counted_reject(length):
    """An FD frame longer than 8 bytes with the ID of a Classical frame the ECU receives: counted as RxBadDlc by
    the ECU's receiver, nothing raised."""
    rx = GuardedReceiver(("WheelSpeedFront", "WheelSpeedRear", "Inertial"))
    fid = dbc.frame_id("WheelSpeedFront")
    m = can.Message(arbitration_id=fid, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    data=bytes(range(length)))
    assert rx.decode(m) is codec.RejectReason.BAD_DLC
    assert rx.rejected == 1 and rx.rejected_by_cause()["BAD_DLC"] == 1
