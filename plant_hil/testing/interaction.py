"""Interaction layer from the DBC: any frame sent at its ``GenMsgCycleTime`` with alive counter and CRC filled in.

``InteractionLayer`` holds one :class:`PeriodicFrame` per frame it sends.  Signal values (physical, DBC names)
can be changed while it runs; each frame carries its own alive counter (+1 per frame sent) and its AUTOSAR
profile 2 CRC where the DBC says the frame is E2E protected.  The disturbance modes benches use are switched
per frame from a test:

* ``freeze_counter()`` -- the alive counter stops (the receiver sees COUNTER_REPEATED);
* ``wrong_crc(n)`` -- the next ``n`` frames carry a wrong CRC;
* ``corrupt(kind, n)`` -- the next ``n`` frames through one of the fault injector's other mutations
  (``bit_flip``, ``wrong_dlc``, ``out_of_range``, ``skip_counter``, ``duplicate``);
* ``stop()`` / ``resume()`` -- the frame is not sent (the cycle keeps running; the counter continues from the
  last frame sent);
* ``jitter(max_s)`` -- each frame leaves at its nominal time plus U(-max_s, +max_s) (seeded), never before
  the previous one.

The frame bytes of every disturbance come from the fault injector's mutations (``plant_hil.faults.mutate``);
nothing here computes a CRC of its own.

Time: ``due(now_s)`` returns the frames due at rig time ``now_s``.  In lockstep the rig calls it once per
control period with simulated time (a frame is sent at the first period at or after its due time); in real
time :meth:`InteractionLayer.run_realtime` calls it from a thread on the wall clock.  The same frames can also
*rewrite* what another node sends (``rewrite``): that is how a test sets a WheelSpeed signal or disturbs the
WheelSpeed stream of the simulated vehicle.
"""

from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass

import can

from ecu.comms import dbc, e2e
from plant_hil.faults import mutate

CORRUPT_KINDS = ("bit_flip", "wrong_dlc", "out_of_range", "skip_counter", "duplicate")


@dataclass
class SentFrame:
    time_s: float
    counter: int | None
    disturbance: str  # "" for a genuine frame


class PeriodicFrame:
    """One frame of the DBC, sent every ``cycle_s`` (default: its GenMsgCycleTime)."""

    def __init__(self, name: str, values: dict | None = None, *, cycle_s: float | None = None,
                 phase_s: float = 0.0, seed: int = 0):
        self.name = name
        self.message = dbc.message(name)
        self.frame_id = self.message.frame_id
        self.e2e = e2e.config(name)
        self.cycle_s = dbc.cycle_time_s(name) if cycle_s is None else float(cycle_s)
        if self.cycle_s <= 0:
            raise ValueError(f"{name}: cycle time must be > 0 s, got {self.cycle_s}")
        self._signals = {s.name: s for s in self.message.signals}
        self.lock = threading.Lock()
        self.values: dict[str, float] = {}
        for s in self.message.signals:
            init = s.initial if s.initial is not None else 0
            lo = s.minimum if s.minimum is not None else init
            hi = s.maximum if s.maximum is not None else init
            self.values[s.name] = min(max(init, lo), hi)
        self.overrides: dict[str, float] = {}  # for rewrite(): signals a test set on someone else's frame
        for k, v in (values or {}).items():
            self.set(k, v)
        self.counter = 0
        self.frozen_counter: int | None = None
        self.bad_crc_left = 0
        self.corrupt_kind = ""
        self.corrupt_left = 0
        self.stopped = False
        self.jitter_s = 0.0
        self.rng = random.Random(seed)
        self._n = 0  # nominal slot index
        self.phase_s = phase_s
        self._next_s = phase_s  # actual due time of the next frame
        self._last_actual_s = -1.0
        self.sent: list[SentFrame] = []

    # ------------------------------------------------------------------ values
    def set(self, signal: str, value: float, *, override: bool = False) -> None:
        """Set a signal (physical value); checked against the DBC range."""
        s = self._signals.get(signal)
        if s is None:
            raise ValueError(f"{self.name} has no signal {signal!r}; signals: {', '.join(self._signals)}")
        if signal in (e2e.CRC_SIGNAL, e2e.COUNTER_SIGNAL) and self.e2e is not None:
            raise ValueError(f"{self.name}.{signal} is filled in by the interaction layer (E2E); use "
                             f"freeze_counter() / wrong_crc() to disturb it")
        v = float(value)
        if (s.minimum is not None and v < s.minimum) or (s.maximum is not None and v > s.maximum):
            raise ValueError(f"{self.name}.{signal} = {value}: outside the DBC range [{s.minimum}, {s.maximum}]"
                             f"{' ' + s.unit if s.unit else ''}; use corrupt('out_of_range') for a bad value")
        with self.lock:
            (self.overrides if override else self.values)[signal] = v

    def clear_overrides(self) -> None:
        with self.lock:
            self.overrides.clear()

    # ------------------------------------------------------------------ disturbances
    def freeze_counter(self, on: bool = True) -> None:
        with self.lock:
            # -1: freeze at the counter of the last frame sent (resolved on the next frame)
            self.frozen_counter = -1 if on else None

    def wrong_crc(self, n: int) -> None:
        if self.e2e is None:
            raise ValueError(f"{self.name} carries no CRC (not E2E protected in the DBC)")
        with self.lock:
            self.bad_crc_left = int(n)

    def corrupt(self, kind: str, n: int) -> None:
        if kind not in CORRUPT_KINDS:
            raise ValueError(f"corrupt kind: one of {', '.join(CORRUPT_KINDS)}, got {kind!r}")
        if kind in ("out_of_range", "skip_counter") and self.e2e is None:
            raise ValueError(f"{kind} needs an E2E-protected frame; {self.name} is not")
        with self.lock:
            self.corrupt_kind, self.corrupt_left = kind, int(n)

    def stop(self) -> None:
        with self.lock:
            self.stopped = True

    def resume(self) -> None:
        with self.lock:
            self.stopped = False

    def jitter(self, max_s: float, seed: int | None = None) -> None:
        with self.lock:
            self.jitter_s = float(max_s)
            if seed is not None:
                self.rng = random.Random(seed)

    def reset_disturbances(self) -> None:
        with self.lock:
            self.frozen_counter = None
            self.bad_crc_left = self.corrupt_left = 0
            self.corrupt_kind = ""
            self.stopped = False
            self.jitter_s = 0.0

    @property
    def disturbed(self) -> bool:
        return bool(self.overrides or self.frozen_counter is not None or self.bad_crc_left or self.corrupt_left
                    or self.stopped)

    # ------------------------------------------------------------------ frames
    def _encode(self, values: dict, counter: int) -> bytes:
        v = dict(values)
        if self.e2e is not None:
            v[e2e.COUNTER_SIGNAL] = counter % self.e2e.counter_modulus
            v[e2e.CRC_SIGNAL] = 0
        data = self.message.encode(v, scaling=True, padding=False, strict=True)
        if self.e2e is not None:
            data = mutate.with_counter(self.name, data, counter)  # the injector's own counter + CRC helper
        return bytes(data)

    def _disturb(self, msg: can.Message) -> tuple[can.Message, str]:
        """Apply the pending one-shot disturbances to a genuine frame (the injector's mutations)."""
        what = ""
        if self.bad_crc_left:
            self.bad_crc_left -= 1
            msg, what = mutate.bad_crc(msg, self.rng), "bad_crc"
        elif self.corrupt_left:
            self.corrupt_left -= 1
            kind = what = self.corrupt_kind
            if kind == "bit_flip":
                msg = mutate.bit_flip(msg, self.rng)
            elif kind == "wrong_dlc":
                msg = mutate.wrong_dlc(msg, self.rng.randrange(0, len(msg.data)))
            elif kind == "out_of_range":
                msg = mutate.out_of_range(self.name, msg)
            elif kind == "skip_counter":
                msg = mutate.skip_counter(self.name, msg)
            else:
                msg = mutate.duplicate(msg)
        return msg, what

    def build(self, time_s: float) -> can.Message | None:
        """The frame as it goes on the bus now (None while stopped); records it in ``sent``."""
        with self.lock:
            if self.stopped:
                return None
            if self.frozen_counter == -1:
                self.frozen_counter = (self.counter - 1) % 16
            counter = self.frozen_counter if self.frozen_counter is not None else self.counter
            vals = {**self.values, **self.overrides}
            msg = can.Message(arbitration_id=self.frame_id, is_extended_id=False, dlc=self.message.length,
                              data=self._encode(vals, counter))
            if self.frozen_counter is None:
                self.counter = (self.counter + 1) % 16
            msg, what = self._disturb(msg)
            if self.frozen_counter is not None and not what:
                what = "frozen_counter"
            self.sent.append(SentFrame(time_s, counter if self.e2e is not None else None, what))
            return msg

    def rewrite(self, msg: can.Message, time_s: float) -> can.Message | None:
        """Another node's frame with this frame's overrides and disturbances applied (None: dropped).

        Without any override or disturbance the frame passes unchanged, bit for bit.
        """
        with self.lock:
            if not self.disturbed:
                return msg
            if self.stopped:
                self.sent.append(SentFrame(time_s, None, "stopped"))
                return None
            try:
                vals = self.message.decode(bytes(msg.data), decode_choices=False, scaling=True)
            except Exception:  # noqa: BLE001 - not ours to judge: pass it on as it is
                return msg
            counter = e2e.counter_of(msg.data) if self.e2e is not None else 0
            if self.frozen_counter == -1:
                self.frozen_counter = (counter - 1) % 16  # the previous genuine frame's: a repeat from now on
            if self.frozen_counter is not None:
                counter = self.frozen_counter
            vals.update(self.overrides)
            out = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=self.message.length,
                              data=self._encode(vals, counter))
            out, what = self._disturb(out)
            if self.frozen_counter is not None and not what:
                what = "frozen_counter"
            self.sent.append(SentFrame(time_s, counter if self.e2e is not None else None, what or "override"))
            return out

    # ------------------------------------------------------------------ schedule
    def due(self, now_s: float, eps: float = 1e-9) -> list[can.Message]:
        out = []
        for _ in range(64):  # bounded catch-up after a stall
            if self._next_s > now_s + eps:
                break
            msg = self.build(now_s)
            if msg is not None:
                out.append(msg)
            self._n += 1
            nominal = self.phase_s + self._n * self.cycle_s
            j = self.rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s > 0 else 0.0
            self._next_s = max(nominal + j, now_s + eps)
        return out

    @property
    def next_due_s(self) -> float:
        return self._next_s


class InteractionLayer:
    """The stimulus node: frames of the DBC by name, each on its own cycle (see the module docstring)."""

    def __init__(self, frames: dict[str, dict] | None = None, *, seed: int = 0):
        self.frames: dict[str, PeriodicFrame] = {}
        self.seed = seed
        self._rewrites: dict[int, PeriodicFrame] = {}
        for name, values in (frames or {}).items():
            self.add(name, values)

    def add(self, name: str, values: dict | None = None, **kw) -> PeriodicFrame:
        if name in self.frames:
            raise ValueError(f"{name} is already sent by this interaction layer")
        pf = PeriodicFrame(name, values, seed=kw.pop("seed", self.seed + len(self.frames)), **kw)
        self.frames[name] = pf
        return pf

    def rewriter(self, name: str) -> PeriodicFrame:
        """The (not scheduled) frame whose overrides/disturbances rewrite another node's ``name`` frames."""
        fid = dbc.frame_id(name)
        if fid not in self._rewrites:
            self._rewrites[fid] = PeriodicFrame(name, seed=self.seed + 1000 + len(self._rewrites))
        return self._rewrites[fid]

    def __getitem__(self, name: str) -> PeriodicFrame:
        try:
            return self.frames[name]
        except KeyError:
            raise KeyError(f"{name} is not sent by this interaction layer (sent: {', '.join(self.frames)})") from None

    def rewrite(self, msg: can.Message, time_s: float) -> can.Message | None:
        pf = self._rewrites.get(msg.arbitration_id)
        return msg if pf is None else pf.rewrite(msg, time_s)

    def due(self, now_s: float) -> list[can.Message]:
        out = []
        for pf in self.frames.values():
            out += pf.due(now_s)
        return out

    def next_due_s(self) -> float:
        return min((pf.next_due_s for pf in self.frames.values()), default=float("inf"))

    def run_realtime(self, send, stop: threading.Event, t0: float, on_sent=None) -> None:
        """Send on the wall clock (``time.monotonic() - t0`` is rig time) until ``stop`` is set."""
        while not stop.is_set():
            now = time.monotonic() - t0
            for msg in self.due(now):
                send(msg)
                if on_sent is not None:
                    on_sent(msg, now)
            wait = self.next_due_s() - (time.monotonic() - t0)
            if wait > 0:
                stop.wait(min(wait, 0.05))
