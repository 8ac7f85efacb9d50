"""GET_SEED / UNLOCK of the XCP slave: CAL/PAG and DAQ behind seed and key, the UDS SecurityAccess scheme.

The key of a resource is ``ecu.diag.security.compute_key(secret, resource, seed, key_bytes)``: HMAC-SHA256 over
``b"abs-hil/sa" + resource byte + seed`` with the ECU's per-installation secret, truncated to the diagnostic
description's key length, i.e. the UDS key with the XCP resource bit in place of the access level. On classic
CAN a seed or key longer than 6 bytes travels in parts (GET_SEED mode 1, UNLOCK with the remaining length). A
wrong key relocks and ends the session (the standard: ERR_ACCESS_LOCKED, then disconnected); after
``max_attempts`` wrong keys in a row GET_SEED answers ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE for ``delay_s``.
"""

from __future__ import annotations

import hmac
import os
from collections.abc import Callable

from ecu.diag.security import compute_key
from ecu.xcp.protocol import (
    ERR_ACCESS_LOCKED,
    ERR_OUT_OF_RANGE,
    ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE,
    ERR_SEQUENCE,
    RES_CAL_PAG,
    RES_DAQ,
    RES_PGM,
    RES_STIM,
    XcpError,
)

PROTECTED = RES_CAL_PAG | RES_DAQ
_PART = 6  # seed / key bytes per classic-CAN frame (MAX_CTO 8 minus command and length bytes)


class SeedKey:
    def __init__(self, secret: bytes, seed_bytes: int, key_bytes: int, max_attempts: int, delay_s: float,
                 random_bytes: Callable[[int], bytes] = os.urandom, part_bytes: int = _PART):
        self._secret = secret
        self.part_bytes = part_bytes  # seed / key bytes per CTO: MAX_CTO minus command and length bytes
        self.seed_bytes = seed_bytes
        self.key_bytes = key_bytes
        self.max_attempts = max_attempts
        self.delay_s = delay_s
        self._random = random_bytes
        self.locked = PROTECTED
        self.failed_attempts = 0
        self._delay_until_s = -1.0
        self._resource = 0
        self._seed = b""
        self._seed_sent = 0
        self._key = bytearray()
        self._key_left = 0

    def relock(self) -> None:
        self.locked = PROTECTED
        self._resource = 0
        self._key_left = 0

    def get_seed(self, mode: int, resource: int, now_s: float) -> bytes:
        """GET_SEED payload after the PID: remaining seed length, then up to ``part_bytes`` seed bytes."""
        if mode == 0:
            if resource not in (RES_CAL_PAG, RES_DAQ, RES_STIM, RES_PGM):
                raise XcpError(ERR_OUT_OF_RANGE, f"GET_SEED resource 0x{resource:02X}: one resource bit")
            if not resource & self.locked:  # not protected, or unlocked already: no seed (length 0)
                self._resource = 0
                return b"\x00"
            if now_s < self._delay_until_s:
                raise XcpError(ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE, "too many wrong keys: wait")
            self._resource = resource
            self._seed = self._random(self.seed_bytes)
            self._seed_sent = 0
            self._key_left = 0
        elif mode == 1:
            if not self._resource or self._seed_sent >= len(self._seed):
                raise XcpError(ERR_SEQUENCE, "GET_SEED mode 1 without a seed in transfer")
        else:
            raise XcpError(ERR_OUT_OF_RANGE, f"GET_SEED mode {mode}")
        left = len(self._seed) - self._seed_sent
        part = self._seed[self._seed_sent:self._seed_sent + self.part_bytes]
        self._seed_sent += len(part)
        return bytes((left,)) + part

    def unlock(self, length: int, key_part: bytes, now_s: float) -> tuple[int, bool]:
        """UNLOCK: (protection status, key complete and right). A wrong key raises ERR_ACCESS_LOCKED (the
        caller ends the session)."""
        if not self._resource:
            raise XcpError(ERR_SEQUENCE, "UNLOCK without GET_SEED")
        if self._key_left == 0:  # first part: the whole key's length
            if length != self.key_bytes:
                self._resource = 0
                raise XcpError(ERR_SEQUENCE, f"UNLOCK length {length}: the key has {self.key_bytes} bytes")
            self._key = bytearray()
            self._key_left = length
        elif length != self._key_left:
            self._resource = self._key_left = 0
            raise XcpError(ERR_SEQUENCE, f"UNLOCK length {length}: {self._key_left} key bytes remain")
        part = key_part[:min(self._key_left, self.part_bytes)]
        self._key += part
        self._key_left -= len(part)
        if self._key_left:
            return self.locked, False
        resource, self._resource = self._resource, 0
        expected = compute_key(self._secret, resource, self._seed, self.key_bytes)
        if not hmac.compare_digest(expected, bytes(self._key)):
            self.failed_attempts += 1
            if self.failed_attempts >= self.max_attempts:
                self._delay_until_s = now_s + self.delay_s
            self.relock()
            raise XcpError(ERR_ACCESS_LOCKED, "wrong key")
        self.failed_attempts = 0
        self.locked &= ~resource
        return self.locked, True
