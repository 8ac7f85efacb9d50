"""The slow path: the same frame codec through cantools ``Message.encode/decode`` and ``cantools.autosar``.

Semantics are those of ``ecu.comms.codec`` (encode policy, AUTOSAR check order, reject reasons); this is the
reference the compiled codec (``ecu.comms.compiled``) is proven bit-exact against (tests/test_codec_compiled.py),
and the codec for tools that want cantools' own behaviour. Not for the hot path: ~25-60 us a frame.
"""

from __future__ import annotations

from math import isfinite
from typing import Any

import can
from cantools.autosar.end_to_end import apply_profile2_crc, check_profile2_crc

from . import codec, dbc, e2e
from .codec import BOOL, PHYS, ROLL, CounterTracker, Decoded, RejectReason


class CantoolsFrameCodec:
    """Encoder/decoder of one DBC frame through cantools (the pre-compiled-codec implementation)."""

    def __init__(self, name: str) -> None:
        tuple_cls, layout = codec.layouts()[name]
        msg = dbc.message(name)
        signals = {s.name: s for s in msg.signals}
        self.name = name
        self.message = msg
        self.frame_id = msg.frame_id
        self.length = msg.length
        self.is_fd = bool(msg.is_fd)
        self.bitrate_switch = dbc.bitrate_switch(name)
        self.e2e = e2e.config(name)
        self.tuple_cls = tuple_cls
        self.fields = tuple(f for f, *_ in layout)
        self._buf = {sig: 0 for sig in signals}
        enc, dec = [], []
        for field, sig_name, kind, conv in layout:
            s = signals[sig_name]
            lo = s.minimum if s.minimum is not None else -float("inf")
            hi = s.maximum if s.maximum is not None else float("inf")
            enc.append((field, sig_name, kind, lo, hi, 1 << s.length))
            tol = abs(s.scale) * 1e-6  # same tolerance cantools applies to its own range check
            dec.append((sig_name, lo - tol, hi + tol, conv, s.is_float))
        self._enc = tuple(enc)
        self._dec = tuple(dec)

    def encode(self, values: tuple[Any, ...]) -> can.Message:
        if len(values) != len(self._enc):
            raise TypeError(f"{self.name}: expected {len(self._enc)} values {self.fields}, got {len(values)}")
        buf = self._buf
        for (field, sig, kind, lo, hi, mod), v in zip(self._enc, values):
            if kind is PHYS:
                if not isfinite(v):
                    raise ValueError(f"{self.name}.{sig} ({field}): expected a finite number, got {v!r}")
                if v < lo:
                    v = lo
                elif v > hi:
                    v = hi
            elif kind is BOOL:
                v = 1 if v else 0
            else:
                if not isfinite(v) or v != int(v):
                    raise ValueError(f"{self.name}.{sig} ({field}): expected an integer, got {v!r}")
                v = int(v)
                if kind is ROLL:
                    if v < 0:
                        raise ValueError(f"{self.name}.{sig} ({field}): expected a count >= 0, got {v}")
                    v %= mod
                elif not lo <= v <= hi:
                    raise ValueError(f"{self.name}.{sig} ({field}): expected {lo:g}..{hi:g}, got {v}")
            buf[sig] = v
        # bytes from cantools, then the bytearray apply_profile2_crc returns (None only for a too short payload)
        payload: Any = self.message.encode(buf, scaling=True, padding=False, strict=False)
        if self.e2e is not None:
            payload = apply_profile2_crc(payload, self.e2e.data_ids[payload[1] & 0x0F])
        return can.Message(arbitration_id=self.frame_id, is_extended_id=False, is_rx=False, dlc=self.length,
                           data=payload, is_fd=self.is_fd, bitrate_switch=self.bitrate_switch)

    def decode(self, msg: can.Message, tracker: CounterTracker | None = None) -> Decoded | RejectReason:
        try:
            if msg.arbitration_id != self.frame_id or msg.is_extended_id:
                return RejectReason.UNKNOWN_ID
            if msg.is_remote_frame or msg.is_error_frame:
                return RejectReason.DECODE_ERROR
            data = msg.data
            if msg.dlc != self.length or len(data) != self.length:
                return RejectReason.BAD_DLC
            cfg = self.e2e
            if cfg is not None:
                if not check_profile2_crc(bytes(data), cfg.data_ids[data[1] & 0x0F]):
                    return RejectReason.BAD_CRC
                if tracker is not None:
                    reason = tracker.check(data[1] & 0x0F)
                    if reason is not None:
                        return reason
            try:
                decoded: Any = self.message.decode(bytes(data), decode_choices=False, scaling=True,
                                              allow_truncated=False, allow_excess=False)
            except Exception:  # noqa: BLE001 - the cantools oracle: it raises several unrelated types for a bad frame
                return RejectReason.DECODE_ERROR
            out = []
            for sig, lo, hi, conv, is_float in self._dec:
                v = decoded[sig]
                if is_float and not isfinite(v):
                    return RejectReason.NON_FINITE
                if v < lo or v > hi:
                    return RejectReason.OUT_OF_RANGE
                out.append(v if conv is None else conv(v))
            result: Decoded = self.tuple_cls._make(out)
            return result
        except Exception:  # noqa: BLE001 - the oracle must never raise where the codec rejects; anything malformed (e.g. not a can.Message): reject, never raise
            return RejectReason.DECODE_ERROR


def reference_codec(name: str) -> CantoolsFrameCodec:
    """The cantools codec of frame ``name`` (built on every call: cache it if you call often)."""
    codec.frame_codec(name)  # same error for an unknown name
    return CantoolsFrameCodec(name)
