"""A frame's ``unixdgram`` datagram: datagram_kernel.c's bytes are the reference's (``frame_datagram_py``), for
every flag, identifier, DLC, data length, timestamp, sender and sequence number; what the kernel does not take
(fields outside the header, data of another type) the reference builds, or refuses as it does."""

from __future__ import annotations

import math
import random
import struct

import can
import pytest

from ecu.comms import unixbus_wire as wire

pytestmark = pytest.mark.skipif(wire.KERNEL != "compiled", reason="datagram_kernel.c is not built")

_FLAGS = ("is_extended_id", "is_remote_frame", "is_error_frame", "is_fd", "bitrate_switch", "error_state_indicator")


def _frame(rng: random.Random) -> can.Message:
    m = can.Message.__new__(can.Message)  # no checks: any field value a frame object may hold
    for name in _FLAGS:
        setattr(m, name, rng.choice([True, False, 0, 1, None, "", "x"]))
    m.arbitration_id = rng.choice([0, 0x7FF, 0x1FFFFFFF, 0xFFFFFFFF, rng.randrange(1 << 29)])
    n = rng.choice([0, 1, 7, 8, 12, 64, rng.randrange(65)])
    data = bytes(rng.randrange(256) for _ in range(n))
    m.data = rng.choice([bytearray(data), data])
    m.dlc = rng.choice([n, rng.randrange(16), 255])
    return m


def test_the_kernel_builds_the_reference_datagram():
    rng = random.Random(26)
    for _ in range(5000):
        m = _frame(rng)
        ts = rng.choice([0.0, -0.0, 1.7e9 + rng.random(), -1.5, math.inf, math.nan, 5e-324])
        sender, seq = rng.randrange(1 << 32), rng.choice([0, 0xFFFFFFFF, rng.randrange(1 << 32)])
        assert wire.frame_datagram(m, ts, sender, seq) == wire.frame_datagram_py(m, ts, sender, seq), (m, ts)


@pytest.mark.parametrize("field, value", [("dlc", 256), ("dlc", -1), ("arbitration_id", 1 << 32),
                                          ("arbitration_id", -1), ("data", bytes(256)), ("dlc", 8.0)])
def test_a_field_outside_the_header_is_refused_as_the_reference_refuses_it(field, value):
    m = can.Message(arbitration_id=0x123, data=bytearray(8), is_extended_id=False)
    setattr(m, field, value)
    with pytest.raises(struct.error):
        wire.frame_datagram_py(m, 1.0, 1, 2)
    with pytest.raises(struct.error):
        wire.frame_datagram(m, 1.0, 1, 2)


@pytest.mark.parametrize("field, value", [("data", [1, 2, 3]), ("data", memoryview(b"abc")), ("dlc", True),
                                          ("arbitration_id", True)])
def test_what_the_kernel_does_not_take_the_reference_builds(field, value):
    m = can.Message(arbitration_id=0x123, data=bytearray(3), is_extended_id=False)
    setattr(m, field, value)
    try:
        want = wire.frame_datagram_py(m, 1.0, 1, 2)
    except TypeError:
        with pytest.raises(TypeError):
            wire.frame_datagram(m, 1.0, 1, 2)
        return
    assert wire.frame_datagram(m, 1.0, 1, 2) == want
