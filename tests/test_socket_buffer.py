"""A listener's kernel receive buffer (ecu.comms.socket_buffer): asked for where the bus has a kernel socket
(python-can's SocketcanBus.socket), left alone where it has none, never raising. The vcan tests exercise it on a
real CAN socket (tests/test_vcan_nodes.py: the recorder hears every frame of a lockstep run)."""

from __future__ import annotations

import os
import socket

import pytest

from ecu.comms.socket_buffer import enlarge_receive_buffer


class _Bus:
    def __init__(self, sock):
        self.socket = sock


def test_the_buffer_grows_on_a_kernel_socket():
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        before = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        granted = enlarge_receive_buffer(_Bus(sock), 8 << 20)
        assert granted == sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if os.geteuid() == 0:  # SO_RCVBUFFORCE: the kernel grants it and reports double
            assert granted >= 8 << 20
        else:  # capped by net.core.rmem_max, never below what it was
            assert granted >= before


def test_a_bus_without_a_kernel_socket_is_left_alone():
    assert enlarge_receive_buffer(object()) is None
    assert enlarge_receive_buffer(_Bus("not a socket")) is None


def test_a_closed_socket_is_logged_not_raised(caplog):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.close()
    with caplog.at_level("WARNING"):
        assert enlarge_receive_buffer(_Bus(sock)) is None
    assert "refused" in caplog.text


@pytest.mark.skipif(os.geteuid() == 0, reason="root may force any size")
def test_without_privilege_the_cap_applies():
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        assert enlarge_receive_buffer(_Bus(sock), 1 << 30) is not None


_HAS_VCAN = os.path.exists("/sys/class/net/vcan0")


@pytest.mark.vcan
@pytest.mark.skipif(not _HAS_VCAN, reason="no vcan0 on this kernel; run: python tools/vcan_vm.py -- "
                    ".venv/bin/python -m pytest -m vcan -q tests/test_socket_buffer.py")
def test_a_listener_that_falls_behind_on_vcan_keeps_every_frame():
    """SocketCAN has no back-pressure: 20 000 frames sent while a listener reads nothing. With the default
    buffer the kernel drops most of them; with the listener's buffer every one is there afterwards, in order."""
    import can

    n = 20000
    got = {}
    for enlarged in (False, True):
        with can.Bus(interface="socketcan", channel="vcan0") as tx, \
                can.Bus(interface="socketcan", channel="vcan0") as rx:
            if enlarged:
                assert enlarge_receive_buffer(rx) >= 32 << 20
            for i in range(n):
                tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=i.to_bytes(4, "little")))
            seen = []
            for _ in range(n + 1):  # bounded: one read per frame sent, and one that finds none
                msg = rx.recv(0.2)
                if msg is None:
                    break
                seen.append(int.from_bytes(msg.data, "little"))
            got[enlarged] = seen
    assert got[True] == list(range(n))
    assert len(got[False]) < n  # the default buffer does lose them (else this test would prove nothing)
