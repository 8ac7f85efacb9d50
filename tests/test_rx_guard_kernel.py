"""The C receive check (ecu/_native/rx_guard_kernel.c) against its reference, ecu.rx_guard's Python: the same
long random frame streams (genuine, repeated, skipped, replayed, CRC-corrupted, bad DLC, out of range, implausible,
senders that jump and resynchronise, unknown IDs, malformed objects, timeouts) through both receivers give the same
verdict for every frame and the same counters, trackers and last accepted values after it."""

from __future__ import annotations

import random

import can
import pytest

from ecu import rx_guard
from ecu.app4w import RX_FRAMES, axle_plausibility
from ecu.comms import codec, e2e
from ecu.comms.codec import RejectReason as R
from ecu.rx_guard import GuardedReceiver, SequenceTracker, StepCheck
from ecu.safety import SafetyConfig, wheel_speed_plausibility

pytestmark = pytest.mark.skipif(rx_guard._kernel is None, reason="rx_guard_kernel not built or ABS_HIL_KERNELS=python")

_TRACKER_STATE = ("last", "chain_last", "chain_len", "accepted", "lost", "repeated", "skipped", "resyncs",
                  "max_delta", "modulus", "resync_frames")


def _state(rx: GuardedReceiver) -> tuple[object, ...]:
    trackers = {n: tuple(getattr(t, a) for a in _TRACKER_STATE) for n, t in rx.trackers.items()}
    return (rx.accepted, rx.rejected, rx.implausible, list(rx.reject_counts), trackers, dict(rx._last_values),
            rx.rejected_by_cause())


def _genuine(name: str, rng: random.Random, k: int, counter: int) -> can.Message:
    """A frame of ``name`` with plausible values drifting with ``k`` (a sometimes invalid wheel)."""
    w = 100.0 - 0.01 * k + rng.uniform(-0.2, 0.2)
    valid = rng.random() > 0.02
    if name == "WheelSpeedFront":
        return codec.frame_codec(name).encode((w, w + 0.5, 40.0, valid, True, True, counter))
    if name == "WheelSpeedRear":
        return codec.frame_codec(name).encode((w, w - 0.5, True, valid, k & 0xFF, counter))
    if name == "Inertial":
        return codec.frame_codec(name).encode((-3.0 + rng.uniform(-1, 1), 0.1, 0.01, True, counter))
    if name == "WheelSpeed":
        return codec.encode_wheel_speed(w, 35.0 - 0.001 * k, 1500.0, valid, counter)
    return codec.encode_brake_cmd(800.0 + k % 50, True, codec.EcuMode.ACTIVE, counter)


def _copy(msg: can.Message, data: bytes | bytearray | None = None, dlc: int | None = None, **kw: object) -> can.Message:
    d = bytearray(msg.data if data is None else data)
    return can.Message(arbitration_id=kw.get("arbitration_id", msg.arbitration_id), is_extended_id=False,
                       data=d, dlc=len(d) if dlc is None else dlc)


def _reprotected(name: str, payload: bytearray) -> bytearray:
    cfg = e2e.config(name)
    assert cfg is not None
    return e2e.protect(cfg, payload)


class _Sender:
    """One frame's sender: genuine frames in sequence, and every way a copy or a fault can differ from them."""

    def __init__(self, name: str, rng: random.Random) -> None:
        self.name, self.rng = name, rng
        self.counter = 0
        self.k = 0
        self.sent: list[can.Message] = []

    def genuine(self) -> can.Message:
        m = _genuine(self.name, self.rng, self.k, self.counter)
        self.k += 1
        self.counter = (self.counter + 1) & 0x0F
        self.sent.append(m)
        return m

    def frames(self) -> list[object]:
        rng, kind = self.rng, self.rng.random()
        last = self.sent[-1] if self.sent else self.genuine()
        if kind < 0.45:
            return [self.genuine()]
        if kind < 0.50:  # a lost frame or two: the counter skips 1..max delta
            self.counter = (self.counter + rng.randint(1, 2)) & 0x0F
            return [self.genuine()]
        if kind < 0.55:
            return [_copy(last)]  # repeated
        if kind < 0.60:  # replayed: an older frame
            return [_copy(rng.choice(self.sent[-16:]))]
        if kind < 0.64:  # a sender that jumped (restart, stall): a new sequence of a few frames
            self.counter = (self.counter + rng.randint(3, 13)) & 0x0F
            return [self.genuine() for _ in range(rng.randint(1, 5))]
        if kind < 0.67:  # forged frames in sequence with each other between genuine ones
            c0 = rng.randrange(16)
            return [_genuine(self.name, rng, self.k, (c0 + i) & 0x0F) for i in range(rng.randint(1, 4))]
        if kind < 0.72:  # corrupted: a bit flipped anywhere, CRC not recomputed (or by chance still valid)
            d = bytearray(last.data)
            d[rng.randrange(len(d))] ^= 1 << rng.randrange(8)
            return [_copy(last, d)]
        if kind < 0.75:  # bad DLC: a short frame, or a dlc field that disagrees with the data
            return [_copy(last, bytes(last.data[:rng.randint(0, 7)])), _copy(last, dlc=rng.randint(0, 7))]
        if kind < 0.83:  # a random payload with a valid CRC and the next counter: out of range, implausible or fine
            d = bytearray(rng.randbytes(8))
            d[1] = (d[1] & 0xF0) | self.counter
            self.counter = (self.counter + 1) & 0x0F
            return [_copy(last, _reprotected(self.name, d))]
        if kind < 0.88:  # implausible: the next counter, a wheel speed far from the last one
            m = _genuine(self.name, rng, self.k, self.counter)
            d = bytearray(m.data)
            d[2] ^= 0x40  # the first speed field's middle bits
            self.counter = (self.counter + 1) & 0x0F
            return [_copy(m, _reprotected(self.name, d))]
        if kind < 0.90:  # not for any route / not a can.Message at all
            return [_copy(last, arbitration_id=0x7FF), None, "frame", can.Message(arbitration_id=[1])]
        if kind < 0.92:  # remote / error frame with the frame's ID
            return [can.Message(arbitration_id=last.arbitration_id, is_extended_id=False, is_remote_frame=True,
                                dlc=8),
                    can.Message(arbitration_id=last.arbitration_id, is_extended_id=False, is_error_frame=True)]
        return [self.genuine()]


def _drive(frames: tuple[str, ...], plausibility: dict[str, object] | None, seed: int, n: int,
           resync_frames: int = 3) -> None:
    rng = random.Random(seed)
    py = GuardedReceiver(frames, resync_frames=resync_frames, plausibility=plausibility, compiled=False)
    c = GuardedReceiver(frames, resync_frames=resync_frames, plausibility=plausibility, compiled=True)
    assert type(c.decode).__name__ == "builtin_function_or_method"  # the C decode runs, not the Python method
    senders = [_Sender(f, rng) for f in frames]
    verdicts: set[object] = set()
    for i in range(n):
        if rng.random() < 0.002:  # a reception timeout
            py.reset_counters()
            c.reset_counters()
        for msg in rng.choice(senders).frames():
            a, b = py.decode(msg), c.decode(msg)
            assert type(a) is type(b) and a == b, (i, msg, a, b)
            if isinstance(a, R):
                assert a is b
            verdicts.add(a if isinstance(a, R) else "accepted")
            assert _state(py) == _state(c), (i, msg)
    # the stream reached every verdict the check can give
    assert verdicts >= {"accepted", R.BAD_CRC, R.BAD_DLC, R.COUNTER_REPEATED, R.COUNTER_SKIPPED, R.OUT_OF_RANGE,
                        R.UNKNOWN_ID, R.DECODE_ERROR}, verdicts
    assert py.implausible > 0 and all(t.resyncs > 0 for t in py.trackers.values())


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_four_channel_receiver_c_and_python_agree_frame_by_frame(seed):
    _drive(RX_FRAMES, axle_plausibility(SafetyConfig().max_wheel_step_radps), seed, 20_000)


def test_step_checks_c_does_not_take_run_their_python_call():
    """A StepCheck on an integer field (the rear frame's rig period) or with an integer step: the C check hands it
    to StepCheck.__call__, with the same verdicts."""
    plaus = {"WheelSpeedFront": StepCheck(3, ((0, 3), (1, 4))), "WheelSpeedRear": StepCheck(2.0, ((4, 2), (0, 3)))}
    _drive(RX_FRAMES, plaus, 4, 10_000)


@pytest.mark.parametrize("resync_frames", [2, 5])
def test_single_wheel_receivers_c_and_python_agree_frame_by_frame(resync_frames):
    _drive(("WheelSpeed", "BrakeCmd"), {"WheelSpeed": wheel_speed_plausibility(SafetyConfig())}, resync_frames,
           20_000, resync_frames)


@pytest.mark.parametrize("resync_frames", [2, 3, 4])
def test_c_tracker_methods_match_sequence_tracker(resync_frames):
    rng = random.Random(resync_frames)
    py = SequenceTracker(2, 16, resync_frames)
    c = rx_guard._kernel.Tracker(2, 16, resync_frames, R.COUNTER_REPEATED, R.COUNTER_SKIPPED)
    counter = 0
    for _ in range(50_000):
        op = rng.random()
        counter = (counter + rng.choice((0, 1, 1, 1, 2, 3, 7, 13, 15))) & 0x0F if rng.random() < 0.8 else \
            rng.randrange(-20, 40)
        if op < 0.6:
            assert py.check(counter) is c.check(counter)
        elif op < 0.8:
            v = py.verdict(counter)
            assert v == c.verdict(counter) and v[0] is c.verdict(counter)[0]
        elif op < 0.9:
            periods = rng.randint(0, 4)
            py.accept(counter, periods)
            c.accept(counter, periods)
        elif op < 0.998:
            reason = rng.choice((R.COUNTER_REPEATED, R.COUNTER_SKIPPED))
            py.reject(counter, reason)
            c.reject(counter, reason)
        else:
            py.reset()
            c.reset()
        assert tuple(getattr(py, a) for a in _TRACKER_STATE) == tuple(getattr(c, a) for a in _TRACKER_STATE)


def test_an_exception_of_the_plausibility_check_propagates_and_moves_nothing():
    def broken(prev, new, periods):
        raise RuntimeError("check failed")

    for compiled in (False, True):
        rx = GuardedReceiver(["WheelSpeed"], plausibility={"WheelSpeed": broken}, compiled=compiled)
        assert not isinstance(rx.decode(codec.encode_wheel_speed(100.0, 35.0, 0.0, True, 0)), R)
        with pytest.raises(RuntimeError, match="check failed"):
            rx.decode(codec.encode_wheel_speed(100.0, 35.0, 0.0, True, 1))
        assert (rx.accepted, rx.rejected, rx.trackers["WheelSpeed"].last) == (1, 0, 0), compiled


def test_the_python_reference_runs_with_abs_hil_kernels_python(monkeypatch):
    monkeypatch.setattr(rx_guard, "_kernel", None)
    rx = GuardedReceiver(["WheelSpeed"])
    assert type(rx.trackers["WheelSpeed"]) is SequenceTracker and "decode" not in vars(rx)
    with pytest.raises(RuntimeError, match="not built"):
        GuardedReceiver(["WheelSpeed"], compiled=True)
