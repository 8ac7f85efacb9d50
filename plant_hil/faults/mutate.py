"""Faulty frames made from genuine ones: pure functions, no bus (the injector and the tests share them).

Every function takes the genuine ``can.Message`` (or its payload) and returns a new ``can.Message``; the E2E CRC
is recomputed only where the fault is meant to pass the CRC check (through ``ecu.comms.e2e.protect``, i.e.
cantools' AUTOSAR profile 2 helper: no CRC table of our own).
"""

from __future__ import annotations

import random

import can

from ecu.comms import dbc, e2e
from plant_hil.faults.vehicle_frames import out_of_range_signal


def _msg(arbitration_id: int, data: bytes | bytearray, dlc: int | None = None) -> can.Message:
    data = bytes(data)
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, is_rx=False,
                       dlc=len(data) if dlc is None else dlc, data=data, check=False)


def _cfg(frame: str) -> e2e.E2EConfig:
    cfg = e2e.config(frame)
    if cfg is None:
        raise ValueError(f"frame {frame!r} carries no E2E protection in {dbc.dbc_path()}")
    return cfg


def with_counter(frame: str, payload: bytes | bytearray, counter: int) -> bytearray:
    """``payload`` with alive counter ``counter`` and a valid profile 2 CRC."""
    cfg = _cfg(frame)
    data = bytearray(payload)
    data[1] = (data[1] & 0xF0) | (counter % cfg.counter_modulus)
    return e2e.protect(cfg, data)


def bad_crc(msg: can.Message, rng: random.Random) -> can.Message:
    data = bytearray(msg.data)
    data[0] ^= rng.randrange(1, 256)
    return _msg(msg.arbitration_id, data)


def bit_flip(msg: can.Message, rng: random.Random, bits: int = 1) -> can.Message:
    """Flip ``bits`` distinct bits anywhere in the payload (CRC byte included), CRC left as it was."""
    data = bytearray(msg.data)
    n = len(data) * 8
    for pos in rng.sample(range(n), min(bits, n)):
        data[pos // 8] ^= 1 << (pos % 8)
    return _msg(msg.arbitration_id, data)


def wrong_dlc(msg: can.Message, dlc: int) -> can.Message:
    """The payload cut or zero-padded to ``dlc`` bytes (0..8)."""
    data = bytes(msg.data[:dlc]).ljust(dlc, b"\x00")
    return _msg(msg.arbitration_id, data, dlc)


def out_of_range(frame: str, msg: can.Message) -> can.Message:
    """Next counter, valid CRC, one physical signal at its largest raw value (all ones; a signed signal's largest
    positive), which lies above its DBC maximum."""
    m = dbc.message(frame)
    sig = m.get_signal_by_name(out_of_range_signal(frame))
    ones = (1 << sig.length) - 1
    raw_max = (1 << (sig.length - 1)) - 1 if sig.is_signed else ones
    if raw_max * sig.scale + sig.offset <= sig.maximum:
        raise ValueError(f"{frame}.{sig.name}: its largest raw value is within the DBC range; no out-of-range "
                         f"value exists")
    value = int.from_bytes(msg.data, "little")
    mask = ones << sig.start  # Intel order: the DBC start bit is the LSB position
    value = (value & ~mask) | (raw_max << sig.start)
    data = value.to_bytes(len(msg.data), "little")
    return _msg(msg.arbitration_id, with_counter(frame, data, e2e.counter_of(msg.data) + 1))


def counter_set(frame: str, msg: can.Message, counter: int) -> can.Message:
    """The genuine content with alive counter ``counter`` (valid CRC)."""
    return _msg(msg.arbitration_id, with_counter(frame, msg.data, counter))


def skip_counter(frame: str, msg: can.Message) -> can.Message:
    """Counter beyond the receiver's max delta (valid CRC): a jump the receiver must reject."""
    cfg = _cfg(frame)
    return counter_set(frame, msg, e2e.counter_of(msg.data) + cfg.max_delta_counter + 3)


def duplicate(msg: can.Message) -> can.Message:
    return _msg(msg.arbitration_id, msg.data)


def babble_payload(kind: str, dlc: int, rng: random.Random) -> bytes:
    if kind == "zeros":
        return bytes(dlc)
    if kind == "ones":
        return b"\xff" * dlc
    return rng.randbytes(dlc)


def babble(arbitration_id: int, kind: str, dlc: int, rng: random.Random) -> can.Message:
    return _msg(arbitration_id, babble_payload(kind, dlc, rng), dlc)
