"""The DBC's CAN FD frame end to end on the host: through the unixdgram bus (untimed and timed), python-can's
virtual bus, and the bus-log formats, each keeping is_fd / bitrate_switch and decoding as cantools does.
(vcan with MTU 72: tests/test_vcan_fd.py, in the qemu guest.)"""

from __future__ import annotations

import can
import pytest

from ecu.comms import codec, dbc
from ecu.comms.frame_time import BitTiming, frame_bits
from ecu.comms.unixbus import UnixDatagramBus
from plant_hil.can_logs import log_reader
from plant_hil.nodes.bus_recorder import open_writer
from plant_hil.runs.options import BUS_LOG_FORMATS

FD = "AbsWheelStatusFd"
VALUES = (0.081, 0.12, 0.93, 2, True, False, 7, 1.004, 0.064, 0.12, 0.91, 1, True, False, 30, 0.998,
          0.052, 0.1, 0.88, 0, True, True, 0, 1.002, -0.013, 0.1, 1.2, 4, False, False, 31, 0.936)


def _fd_frame() -> can.Message:
    return codec.frame_codec(FD).encode(VALUES)


def _check_received(m: can.Message | None, sent: can.Message) -> None:
    assert m is not None
    assert (m.arbitration_id, m.is_fd, m.bitrate_switch, m.dlc, bytes(m.data)) == \
        (sent.arbitration_id, True, True, 32, bytes(sent.data))
    got = codec.frame_codec(FD).decode(m)
    assert got == codec.frame_codec(FD).decode(sent) and type(got) is codec.AbsWheelStatusFd
    # cantools, the source of truth, reads the same physical values
    ref = dbc.load_db().decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
    for (_f, sig, _k, _c), v in zip(codec.layouts()[FD][1], got):
        assert ref[sig] == pytest.approx(float(v), abs=1e-12), sig


def test_the_codec_frame_is_fd_with_brs():
    m = _fd_frame()
    assert m.is_fd and m.bitrate_switch and m.dlc == len(m.data) == 32
    assert m.arbitration_id == dbc.frame_id(FD)


def test_through_unixdgram_untimed(tmp_path):
    ch = str(tmp_path / "bus")
    with UnixDatagramBus(ch) as tx, UnixDatagramBus(ch) as rx:
        sent = _fd_frame()
        tx.send(sent)
        _check_received(rx.recv(1.0), sent)


def test_through_unixdgram_timed_fd_and_refused_on_a_classical_one(tmp_path):
    ch = str(tmp_path / "bus")
    sent = _fd_frame()
    with UnixDatagramBus(f"{ch}?bitrate=500k&data_bitrate=2M") as tx, \
            UnixDatagramBus(f"{ch}?bitrate=500k&data_bitrate=2M") as rx:
        tx.send(sent)
        m = rx.recv(1.0)
        st = tx.stats()["wire"]
    _check_received(m, sent)
    bits = frame_bits(sent.arbitration_id, bytes(sent.data), fd=True, brs=True)
    assert st["frames"] == 1 and st["wire_ns"] == BitTiming(500_000, 2_000_000).frame_ns(bits)
    with UnixDatagramBus(f"{ch}c?bitrate=1M") as tx, UnixDatagramBus(f"{ch}c?bitrate=1M") as rx:
        with pytest.raises(can.CanOperationError, match="Classical CAN bus"):
            tx.send(sent)
        assert rx.recv(0.05) is None
        assert tx.stats()["wire"]["rejected"] == {"fd_on_classic_bus": 1}


def test_through_python_cans_virtual_bus():
    with can.Bus(interface="virtual", channel="fd-test", receive_own_messages=False) as tx, \
            can.Bus(interface="virtual", channel="fd-test") as rx:
        sent = _fd_frame()
        tx.send(sent)
        _check_received(rx.recv(1.0), sent)


@pytest.mark.parametrize("fmt", BUS_LOG_FORMATS)
def test_bus_logs_keep_fd_and_brs(fmt, tmp_path):
    """The recorder's writers (ASC, BLF, candump, MF4 in blocks) and python-can's readers: an FD frame between
    two Classical ones comes back with its flags, length and bytes, and decodes as it was sent."""
    path = tmp_path / f"bus.{fmt}"
    classic = codec.encode_ecu_timing(37, 12, 1004, 4321)
    frames = [classic, _fd_frame(), classic]
    for k, m in enumerate(frames):
        m.timestamp = 1000.0 + k * 1e-3
        m.channel = 0
    writer = open_writer(path, fmt)
    for m in frames:
        writer.on_message_received(m)
    writer.stop()
    with log_reader(path) as reader:
        back = [m for m in reader if not m.is_error_frame]
    assert len(back) == 3
    assert [m.is_fd for m in back] == [False, True, False]
    assert not back[0].bitrate_switch and not back[2].bitrate_switch
    assert bytes(back[0].data) == bytes(classic.data) and back[0].dlc == 8
    _check_received(back[1], frames[1])


def test_the_four_wheel_dashboard_plots_the_fd_frame_as_the_four_wheels():
    from plant_hil.dashboard.bus_listener4w import FourWheelBusListener
    from plant_hil.dashboard.four_wheel import WHEELS

    lis = FourWheelBusListener(None, wheel_radius_m=0.344)
    added: list = []
    lis.batcher.add = lambda group, t, values: added.append((group, values))  # type: ignore[method-assign]
    lis.clock.fall_back(0.0)
    r = codec.frame_codec(FD).decode(_fd_frame())
    lis._dispatch(r, 0.01)
    assert [g for g, _ in added] == [f"AbsWheelStatus/{w}" for w in WHEELS]
    for i, (w, (_, v)) in enumerate(zip(WHEELS, added)):
        assert v == {f"slip/{w}/ecu": r[8 * i], f"slip/{w}/target": r[8 * i + 1], f"mu/{w}/mu_hat": r[8 * i + 2],
                     f"mu/{w}/active_model": float(r[8 * i + 3]), f"ecu/radius_scale_{w}": r[8 * i + 7]}
