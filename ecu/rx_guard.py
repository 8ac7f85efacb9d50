"""Receive check whose state only accepted frames move: rejected, duplicated or replayed frames never cost a
genuine one.

``codec.Receiver`` checks in AUTOSAR order and lets every CRC-valid frame move its alive-counter state: a frame
rejected for its range after the counter check has already advanced the counter (the genuine frame with that
counter is then COUNTER_REPEATED), and a frame more than max delta off resynchronises the check at once (the
next genuine frame is then COUNTER_SKIPPED). With a fault injector on the bus every such copy would therefore
also throw away one genuine frame, and a burst of them several in a row. ``GuardedReceiver`` has the same
attributes and verdicts but decides in this order:

1. ID, frame type, DLC, CRC, cantools decode, finiteness, DBC range (``FrameCodec.decode`` without a tracker);
2. the alive counter (``SequenceTracker``): repeated (delta 0) or out of sequence (delta > max delta) is
   rejected *without moving the state*; the check follows a new sequence only once ``resync_frames`` frames
   in sequence with each other came with no frame of the current sequence in between (a sender that really
   jumped -- restart, stall -- keeps counting; a replay or a forged counter is one frame);
3. an optional plausibility check against the last accepted frame (``ecu.safety.wheel_speed_plausibility``):
   a frame the physics cannot produce is rejected (counted as OUT_OF_RANGE on the bus, and as ``implausible``).

Only then is the frame accepted and the counter committed. What E2E profile 2 cannot tell from a genuine frame
stays possible: a CRC-valid copy whose counter lands 1..max delta ahead (``stuck_counter`` by chance, a replay
of 16 n - 1 or 16 n - 2 frames, which ``plant_hil.faults.config`` refuses), or ``resync_frames`` forged frames in
sequence with each other between two genuine ones.

Compiled: ``ecu/_native/rx_guard_kernel.c`` runs ``decode`` and the trackers (one C call per frame), with
the same verdicts, counters and state; this module is its reference, and runs where it is not built or with
``ABS_HIL_KERNELS=python`` (``KERNEL`` says which; tests/test_rx_guard_kernel.py compares them frame by frame).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from ecu.comms import codec, e2e
from ecu.comms.codec import RejectReason

try:  # the C receive check (setup.py builds it where a C compiler is found)
    from ecu._native import rx_guard_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # the Python reference only (A/B runs)
    _kernel = None  # type: ignore[assignment]

#: Whether GuardedReceiver decodes in C ("compiled", rx_guard_kernel.c) or in Python ("python").
KERNEL = "compiled" if _kernel is not None else "python"

_REPEATED = RejectReason.COUNTER_REPEATED
_SKIPPED = RejectReason.COUNTER_SKIPPED
_OUT_OF_RANGE = RejectReason.OUT_OF_RANGE
_UNKNOWN_ID = RejectReason.UNKNOWN_ID
_DECODE_ERROR = RejectReason.DECODE_ERROR

#: plausibility(previous accepted values, new values, sensor periods between them) -> True if possible
Plausibility = Callable[[tuple[Any, ...], tuple[Any, ...], int], bool]


@dataclass(frozen=True, slots=True)
class StepCheck:
    """A plausibility check: a value valid in both frames that moved more than ``max_step`` per sensor period is
    implausible. ``pairs``: (index of the value, index of its valid bit) in the frame's value tuple. The C receive
    check runs it without calling Python where the values are floats and the valid bits bools (what the codec
    decodes); anything else calls this ``__call__``, the reference. Frozen: the C check reads it once."""

    max_step: float
    pairs: tuple[tuple[int, int], ...]

    def __call__(self, prev: tuple[Any, ...], new: tuple[Any, ...], periods: int) -> bool:
        step = self.max_step * periods
        for value, valid in self.pairs:
            if prev[valid] and new[valid] and abs(new[value] - prev[value]) > step:
                return False
        return True


class SequenceTracker:
    """Alive-counter check that only accepted frames move (stats named as ``codec.CounterTracker``'s).

    ``verdict(counter)`` -> (None, periods) if the frame may be accepted, else (reason, 0); no state change.
    ``accept(counter, periods)`` commits an accepted frame; ``reject(counter, reason)`` records a rejected one
    (a frame out of sequence starts or extends the candidate sequence a resync needs).
    """

    __slots__ = ("max_delta", "modulus", "resync_frames", "last", "chain_last", "chain_len", "accepted", "lost",
                 "repeated", "skipped", "resyncs")

    def __init__(self, max_delta: int = 2, modulus: int = 16, resync_frames: int = 3) -> None:
        if not 1 <= max_delta < modulus // 2:
            raise ValueError(f"max_delta: 1..{modulus // 2 - 1}, got {max_delta}")
        if resync_frames < 2:
            raise ValueError(f"resync_frames: >= 2 (1 would follow every single forged counter), got {resync_frames}")
        self.max_delta = max_delta
        self.modulus = modulus
        self.resync_frames = resync_frames
        self.last: int | None = None
        self.chain_last: int | None = None
        self.chain_len = 0
        self.accepted = self.lost = self.repeated = self.skipped = self.resyncs = 0

    @classmethod
    def for_frame(cls, name: str, max_delta: int | None = None, resync_frames: int = 3) -> SequenceTracker:
        cfg = e2e.config(name)
        if cfg is None:
            raise ValueError(f"frame {name!r} carries no alive counter (no E2EProfile in the DBC)")
        return cls(cfg.max_delta_counter if max_delta is None else max_delta, cfg.counter_modulus, resync_frames)

    def verdict(self, counter: int) -> tuple[RejectReason | None, int]:
        last = self.last
        if last is None:
            return None, 1
        m = self.modulus
        d = (counter - last) % m
        if d == 0:
            return _REPEATED, 0
        if d <= self.max_delta:
            return None, d
        c = self.chain_last
        if c is not None and self.chain_len + 1 >= self.resync_frames:
            dc = (counter - c) % m
            if 1 <= dc <= self.max_delta:
                return None, dc  # the sender really moved on: follow it
        return _SKIPPED, 0

    def accept(self, counter: int, periods: int) -> None:
        last = self.last
        if last is not None:
            d = (counter - last) % self.modulus
            if d <= self.max_delta:
                self.lost += d - 1
            else:
                self.resyncs += 1
                self.lost += periods - 1
        self.last = counter
        self.chain_last = None
        self.chain_len = 0
        self.accepted += 1

    def reject(self, counter: int, reason: RejectReason) -> None:
        if reason is _REPEATED:
            self.repeated += 1
            return
        self.skipped += 1
        c = self.chain_last
        if c is not None and 1 <= (counter - c) % self.modulus <= self.max_delta:
            self.chain_len += 1
        else:
            self.chain_len = 1
        self.chain_last = counter

    def check(self, counter: int) -> RejectReason | None:
        """``codec.CounterTracker.check`` semantics on this tracker's rules (verdict + commit in one)."""
        reason, periods = self.verdict(counter)
        if reason is None:
            self.accept(counter, periods)
        else:
            self.reject(counter, reason)
        return reason

    def reset(self) -> None:
        """Forget the sequence (after a reception timeout): the next frame is accepted as the first."""
        self.last = self.chain_last = None
        self.chain_len = 0


class GuardedReceiver:
    """Drop-in for ``codec.Receiver`` (``decode``, ``accepted``, ``rejected``, ``reject_counts``, ``trackers``,
    ``reset_counters``) with the decision order of the module docstring.

    ``plausibility``: frame name -> check of a new frame against the last accepted one of that frame.
    ``compiled``: decode in C (rx_guard_kernel.c; its trackers are then the C ones, with the same attributes and
    methods), or in this class's Python (the reference); default: where the kernel is built (``KERNEL``).
    """

    def __init__(self, frames: Iterable[str], max_delta: int | None = None, resync_frames: int = 3,
                 plausibility: Mapping[str, Plausibility] | None = None, compiled: bool | None = None) -> None:
        names = tuple(frames)
        codecs = {n: codec.frame_codec(n) for n in names}
        self._by_id = {c.frame_id: c for c in codecs.values()}
        compiled = _kernel is not None if compiled is None else compiled
        if compiled and _kernel is None:
            raise RuntimeError("GuardedReceiver(compiled=True): rx_guard_kernel is not built or ABS_HIL_KERNELS=python")
        self.trackers: dict[str, Any] = {  # SequenceTracker, or its C twin rx_guard_kernel.Tracker
            n: SequenceTracker.for_frame(n, max_delta, resync_frames) for n, c in codecs.items() if c.e2e is not None}
        if compiled:
            self.trackers = {n: _kernel.Tracker(t.max_delta, t.modulus, t.resync_frames, _REPEATED, _SKIPPED)
                             for n, t in self.trackers.items()}
        self._tracker_by_id = {c.frame_id: self.trackers.get(n) for n, c in codecs.items()}
        plausibility = plausibility or {}
        self._plaus_by_id = {codecs[n].frame_id: f for n, f in plausibility.items()}
        self._last_values: dict[int, tuple[Any, ...]] = {}
        # frame ID -> (its decode, its tracker or None, its plausibility check or None): one lookup per frame
        self._route = {fid: (c.decode, self._tracker_by_id[fid], self._plaus_by_id.get(fid))
                       for fid, c in self._by_id.items()}
        self.accepted = 0
        self.rejected = 0
        self.implausible = 0  # also counted as OUT_OF_RANGE (the DBC's EcuRxDiag has no slot of its own)
        self.reject_counts = [0] * (max(RejectReason) + 1)
        if compiled:
            # the C decode counts in this instance's __dict__ (accepted, rejected, implausible, reject_counts) and
            # shares _last_values: every attribute reads as with the Python decode
            self._native = _kernel.Receiver(self._route, vars(self), self._last_values, RejectReason,
                                            (_DECODE_ERROR, _UNKNOWN_ID, _OUT_OF_RANGE), StepCheck)
            self.decode = self._native.decode  # type: ignore[method-assign]

    def _reject(self, reason: RejectReason) -> RejectReason:
        self.rejected += 1
        self.reject_counts[reason] += 1
        return reason

    def decode(self, msg: can.Message) -> Any:  # a codec.Decoded NamedTuple, or the RejectReason
        try:
            fid = msg.arbitration_id
            route = self._route.get(fid)
        except (AttributeError, TypeError):  # not a can.Message (no arbitration_id) or an unhashable id: malformed
            return self._reject(_DECODE_ERROR)
        if route is None:
            return self._reject(_UNKNOWN_ID)
        decode, tracker, check = route
        res = decode(msg)
        if type(res) is RejectReason:
            return self._reject(res)
        if tracker is None:
            self.accepted += 1
            return res
        counter = res.alive_counter
        last = tracker.last
        if last is not None:
            d = (counter - last) % tracker.modulus
            if 0 < d <= tracker.max_delta:
                # The usual frame, next in sequence: verdict() (None, d) and accept() inlined, same effect.
                if check is not None:
                    prev = self._last_values.get(fid)
                    if prev is not None and not check(prev, res, d):
                        self.implausible += 1
                        return self._reject(_OUT_OF_RANGE)
                    self._last_values[fid] = res
                if d != 1:
                    tracker.lost += d - 1
                tracker.last = counter
                if tracker.chain_len:  # 0 exactly when chain_last is None (accept, reject and reset keep it so)
                    tracker.chain_last = None
                    tracker.chain_len = 0
                tracker.accepted += 1
                self.accepted += 1
                return res
        reason, periods = tracker.verdict(counter)
        if reason is not None:
            tracker.reject(counter, reason)
            return self._reject(reason)
        if check is not None:
            prev = self._last_values.get(fid)
            last = tracker.last
            resync = last is not None and (counter - last) % tracker.modulus > tracker.max_delta
            # After a resync the sender was away for an unknown time: nothing to compare with.
            if prev is not None and not resync and not check(prev, res, periods):
                self.implausible += 1
                return self._reject(_OUT_OF_RANGE)
            self._last_values[fid] = res
        tracker.accept(counter, periods)
        self.accepted += 1
        return res

    def rejected_by_cause(self) -> dict[str, int]:
        """Reject counts by cause name (OUT_OF_RANGE includes the implausible ones, also given alone)."""
        rc = self.reject_counts
        out = {r.name: rc[r] for r in RejectReason if rc[r]}
        if self.implausible:
            out["IMPLAUSIBLE"] = self.implausible
        return out

    def reset_counters(self) -> None:
        for t in self.trackers.values():
            t.reset()
        self._last_values.clear()
