"""The datagram of a ``unixdgram`` bus (``ecu.comms.unixbus``): a fixed header, then the frame's data bytes.

Header: kind (frame, or the HELLO / BYE control datagrams), flags, DLC, data length, arbitration ID, the sender's
``time.time()`` at send, the sender's random ID and its sequence number for that receiver (the receiver counts gaps with it).
"""

from __future__ import annotations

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
