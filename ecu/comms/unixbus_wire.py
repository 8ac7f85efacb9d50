"""The datagram of a ``unixdgram`` bus (``ecu.comms.unixbus``): a fixed header, then the frame's data bytes.

Header: kind (frame, or the HELLO / BYE control datagrams), flags, DLC, data length, arbitration ID, the sender's
``time.time()`` at send, the sender's random ID and its sequence number for that receiver (the receiver counts gaps with it).
"""

from __future__ import annotations

import os
import struct

import can

# kind, flags, dlc, data length, arbitration id, timestamp, sender id, sequence number; then the data bytes
HEADER = struct.Struct("<BBBBIdII")
FRAME, HELLO, BYE = 1, 2, 3
F_EXT, F_RTR, F_ERR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32
SEQ_MOD = 1 << 32
SEQ = struct.Struct("<I")  # the sequence number alone, at SEQ_AT: a sender writes each receiver's into the datagram
SEQ_AT = HEADER.size - SEQ.size
_HDR_SIZE = HEADER.size

_Message = can.Message
_msg_new = can.Message.__new__


def flags_of(msg: can.Message) -> int:
    """The header's flag byte of ``msg``."""
    return ((F_EXT if msg.is_extended_id else 0) | (F_RTR if msg.is_remote_frame else 0)
            | (F_ERR if msg.is_error_frame else 0) | (F_FD if msg.is_fd else 0)
            | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0))


def frame_datagram_py(msg: can.Message, ts: float, sender: int, seq: int) -> bytes:
    """The datagram of frame ``msg`` sent at ``ts`` by ``sender`` with sequence number ``seq``: the reference of
    datagram_kernel.c's ``frame_datagram``."""
    data = msg.data
    return HEADER.pack(FRAME, flags_of(msg), msg.dlc, len(data), msg.arbitration_id, ts, sender, seq) + data


def _frame_datagram_compiled(msg: can.Message, ts: float, sender: int, seq: int) -> bytes:
    """``frame_datagram_py``'s bytes, built in C where the frame's fields fit it (else by the reference)."""
    return _datagram_kernel.frame_datagram(msg, ts, sender, seq) or frame_datagram_py(msg, ts, sender, seq)


try:  # the datagram in C (setup.py builds it where a C compiler is found; datagram_kernel.c)
    from ecu.comms._native import datagram_kernel as _datagram_kernel
except ImportError:  # pragma: no cover - a machine without a C compiler: the reference, the same bytes
    _datagram_kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # the reference only (A/B runs)
    _datagram_kernel = None  # type: ignore[assignment]

#: which builds a frame's datagram: "compiled" (datagram_kernel.c) or "python"
KERNEL = "compiled" if _datagram_kernel is not None else "python"
#: a frame's datagram (``frame_datagram_py``'s bytes), by the kernel where it is built
frame_datagram = _frame_datagram_compiled if _datagram_kernel is not None else frame_datagram_py


def to_message(dg: bytes, flags: int, dlc: int, n: int, arb: int, ts: float, channel: str) -> can.Message:
    """The received frame of datagram ``dg`` (header fields already unpacked), without ``can.Message``'s checks
    (the sender's ``can.Message`` passed them)."""
    m = _msg_new(_Message)
    m.timestamp = ts
    m.arbitration_id = arb
    m.is_extended_id = bool(flags & F_EXT)
    m.is_remote_frame = bool(flags & F_RTR)
    m.is_error_frame = bool(flags & F_ERR)
    m.channel = channel
    m.dlc = dlc
    m.data = bytearray(dg[_HDR_SIZE:_HDR_SIZE + n])
    m.is_fd = bool(flags & F_FD)
    m.is_rx = True
    m.bitrate_switch = bool(flags & F_BRS)
    m.error_state_indicator = bool(flags & F_ESI)
    return m


def own_copy(msg: can.Message, ts: float, channel: str) -> can.Message:
    """The copy of a sent frame that ``receive_own_messages`` hands back to its sender."""
    return can.Message(timestamp=ts, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                       channel=channel, dlc=msg.dlc, data=bytes(msg.data), is_fd=msg.is_fd, is_rx=False,
                       bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator)
