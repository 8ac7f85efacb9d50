"""Signal-level view of the bus by DBC names: the newest value of every signal, conditions on signals.

Frames are decoded with the DBC (cantools, physical values, no choice names) as they are observed; each signal
keeps its last value and the rig time of the frame that carried it.  A :class:`Condition` is built from
:func:`sig` with Python operators (``sig("BrakeCmd.AbsActive") == 1``, ``sig("EcuStatus.Slip").between(0.1,
0.3)``, ``&``, ``|``, ``~``) and knows how to describe itself and the values it saw, for failure messages.

Times are the rig's: simulated seconds since braking started in lockstep, wall seconds since the rig started
in real time (see :mod:`plant_hil.testing.rig`).
"""

from __future__ import annotations

import enum
import math
import operator
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from ecu.comms import dbc
from ecu.errors import AbsHilError


class SignalError(AbsHilError, ValueError):
    """A signal name that is not in the DBC (the message lists what is)."""


def _mux_labels(msg) -> dict[str, int]:
    """A multiplexed frame's channel labels -> multiplexer value: the choice names ("FL") and the numbers ("0")."""
    out: dict[str, int] = {}
    for s in msg.signals:
        if s.is_multiplexer:
            for v, label in (s.choices or {}).items():
                out[str(label)] = int(v)
            ids = {i for t in msg.signals for i in (t.multiplexer_ids or ())}
            out.update({str(i): i for i in ids})
    return out


def channel_of(msg, label: str) -> int | None:
    """The multiplexer value of channel ``label`` ("FL" or "0") of a multiplexed frame (None if not one)."""
    return _mux_labels(msg).get(label)


def split_name(name: str) -> tuple[str, str]:
    """``"Frame.Signal"`` -> (frame, signal), checked against the DBC.  A signal of a multiplexed frame is named
    for one channel too: ``"AbsWheelStatus.Slip[FL]"`` (the multiplexer's value name, or its number ``[0]``) is
    the slip of the front-left wheel only; without ``[...]`` it is the newest value of any channel."""
    frame, dot, signal = name.partition(".")
    if not dot or not signal:
        raise SignalError(f"signal {name!r}: expected 'Frame.Signal', e.g. 'BrakeCmd.AbsActive'")
    try:
        msg = dbc.message(frame)
    except dbc.DbcError as exc:
        raise SignalError(f"signal {name!r}: {exc}") from None
    frame = msg.name  # the DBC's name of the frame (a former name in dbc.FRAME_ALIASES is the new one's)
    base, bracket, label = signal.partition("[")
    names = [s.name for s in msg.signals]
    if base not in names:
        raise SignalError(f"signal {name!r}: frame {frame} (0x{msg.frame_id:03X}) has no signal {base!r}; "
                          f"its signals: {', '.join(names)}")
    if bracket:
        sig = msg.get_signal_by_name(base)
        labels = _mux_labels(msg)
        label = label[:-1] if label.endswith("]") else None
        if not sig.multiplexer_ids:
            raise SignalError(f"signal {name!r}: {frame}.{base} is not a multiplexed signal; name it without [...]")
        if label not in labels or labels[label] not in sig.multiplexer_ids:
            raise SignalError(f"signal {name!r}: {frame}.{base} channels: "
                              f"{', '.join(f'[{k}]' for k, v in labels.items() if v in sig.multiplexer_ids)}")
    return frame, signal


def canonical_name(name: str) -> str:
    """``"Frame.Signal"`` with the frame's name as the DBC has it (``"PlantTruth.X"`` -> ``"VehicleTruth.X"``)."""
    frame, signal = split_name(name)
    return f"{frame}.{signal}"


@dataclass
class Sample:
    """The newest value of one signal and the rig time (s) of the frame that carried it."""

    value: float
    time_s: float
    frames: int = 0  # frames of this signal's message seen so far


class SignalStore:
    """Newest value of every signal of every frame seen; decode failures (bad DLC, ...) are not stored."""

    def __init__(self) -> None:
        self._by_id = {m.frame_id: m for m in dbc.load_db().messages}
        # multiplexed frames: (multiplexer signal, {value: label}, the multiplexed signals)
        self._mux: dict[int, tuple[str, dict[int, str], frozenset[str]]] = {}
        for m in self._by_id.values():
            if m.is_multiplexed():
                sel = next(s for s in m.signals if s.is_multiplexer)
                labels = {int(v): str(k) for v, k in (sel.choices or {}).items()}
                muxed = frozenset(s.name for s in m.signals if s.multiplexer_ids)
                self._mux[m.frame_id] = (sel.name, labels, muxed)
        self.values: dict[str, Sample] = {}
        self.frames: dict[str, int] = {}

    def update(self, msg, time_s: float) -> tuple[str, dict] | None:
        """Decode ``msg`` (a ``can.Message``); returns (frame name, {signal: value}) or None if not decodable."""
        m = self._by_id.get(msg.arbitration_id)
        if m is None or msg.is_extended_id:
            return None
        try:
            decoded = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception:  # noqa: BLE001 - a malformed frame carries no signal values
            return None
        n = self.frames.get(m.name, 0) + 1
        self.frames[m.name] = n
        mux = self._mux.get(msg.arbitration_id)
        if mux is not None:  # each channel's signals under their own names too: "Slip[FL]" (and "Slip[0]")
            sel, labels, muxed = mux
            ch = int(decoded[sel])
            label = labels.get(ch)
            for s in muxed & decoded.keys():
                self._put(f"{m.name}.{s}[{ch}]", decoded[s], time_s, n)
                if label is not None:
                    self._put(f"{m.name}.{s}[{label}]", decoded[s], time_s, n)
        for s, v in decoded.items():
            self._put(f"{m.name}.{s}", v, time_s, n)
        return m.name, decoded

    def carries(self, res: tuple[str, dict], signals: tuple[str, ...]) -> bool:
        """Whether the frame just decoded (``update``'s result) carries a value of one of ``signals`` of its
        frame: a multiplexed frame carries one channel, so a check on ``Slip[FL]`` is judged on FL's frames only."""
        frame, decoded = res
        m = dbc.message(frame)
        mux = self._mux.get(m.frame_id)
        if mux is None:
            return True
        ch = int(decoded[mux[0]])
        for name in signals:
            f, _, signal = name.partition(".")
            if f != frame:
                continue
            base, bracket, label = signal.partition("[")
            if not bracket or channel_of(m, label[:-1]) == ch:
                return True
        return False

    def _put(self, key: str, v, time_s: float, n: int) -> None:
        cur = self.values.get(key)
        if cur is None:
            self.values[key] = Sample(float(v), time_s, n)
        else:
            cur.value, cur.time_s, cur.frames = float(v), time_s, n

    def get(self, name: str) -> Sample | None:
        s = self.values.get(canonical_name(name))
        return None if s is None else Sample(s.value, s.time_s, s.frames)


# ---------------------------------------------------------------------------------------------- conditions
def fmt_value(v) -> str:
    if isinstance(v, float):
        if v == int(v) and abs(v) < 1e9:
            return str(int(v))
        return f"{v:.6g}"
    return str(v)


class Condition:
    """A boolean condition on the newest signal values; evaluated whenever a frame of one of its signals arrives."""

    def __init__(self, text: str, signals: tuple[str, ...], fn: Callable[[dict[str, float]], bool]):
        self.text = text
        self.signals = signals
        self.frames = frozenset(split_name(s)[0] for s in signals)
        self._fn = fn

    def __call__(self, values: dict[str, float]) -> bool:
        if any(s not in values for s in self.signals):
            return False
        return bool(self._fn(values))

    def __and__(self, other: Condition) -> Condition:
        return Condition(f"({self.text}) and ({other.text})", _merge(self.signals, other.signals),
                         lambda v: self._fn(v) and other._fn(v))

    def __or__(self, other: Condition) -> Condition:
        return Condition(f"({self.text}) or ({other.text})", _merge(self.signals, other.signals),
                         lambda v: self._fn(v) or other._fn(v))

    def __invert__(self) -> Condition:
        return Condition(f"not ({self.text})", self.signals, lambda v: not self._fn(v))

    def __repr__(self) -> str:
        return f"Condition({self.text})"


def _merge(a: Iterable[str], b: Iterable[str]) -> tuple[str, ...]:
    return tuple(dict.fromkeys([*a, *b]))


class Sig:
    """A DBC signal by name, for building conditions: ``sig("EcuStatus.EcuMode") == EcuMode.FAIL_SAFE``."""

    def __init__(self, name: str):
        self.name = canonical_name(name)

    def _cmp(self, op, sym: str, value) -> Condition:
        shown = f"{value.name} ({int(value)})" if isinstance(value, enum.Enum) else None
        value = float(value)
        name = self.name
        return Condition(f"{name} {sym} {shown or fmt_value(value)}", (name,), lambda v: op(v[name], value))

    def __eq__(self, value) -> Condition:  # type: ignore[override]
        return self._cmp(operator.eq, "==", value)

    def __ne__(self, value) -> Condition:  # type: ignore[override]
        return self._cmp(operator.ne, "!=", value)

    def __lt__(self, value) -> Condition:
        return self._cmp(operator.lt, "<", value)

    def __le__(self, value) -> Condition:
        return self._cmp(operator.le, "<=", value)

    def __gt__(self, value) -> Condition:
        return self._cmp(operator.gt, ">", value)

    def __ge__(self, value) -> Condition:
        return self._cmp(operator.ge, ">=", value)

    __hash__ = object.__hash__

    def between(self, lo: float, hi: float) -> Condition:
        """lo <= signal <= hi."""
        name, lo, hi = self.name, float(lo), float(hi)
        return Condition(f"{fmt_value(lo)} <= {name} <= {fmt_value(hi)}", (name,), lambda v: lo <= v[name] <= hi)

    def near(self, value: float, tol: float) -> Condition:
        """|signal - value| <= tol."""
        name, value, tol = self.name, float(value), float(tol)
        return Condition(f"|{name} - {fmt_value(value)}| <= {fmt_value(tol)}", (name,), lambda v: abs(v[name] - value) <= tol)

    def bit(self, mask: int) -> Condition:
        """The integer signal has every bit of ``mask`` set (e.g. a fault flag)."""
        name, mask = self.name, int(mask)
        return Condition(f"{name} & {mask:#x} == {mask:#x}", (name,), lambda v: (int(v[name]) & mask) == mask)

    def __repr__(self) -> str:
        return f"sig({self.name!r})"


def sig(name: str) -> Sig:
    """A DBC signal ``"Frame.Signal"`` to build a :class:`Condition` from."""
    return Sig(name)


def as_condition(cond) -> Condition:
    if isinstance(cond, Condition):
        return cond
    if isinstance(cond, Sig):  # a bare signal reads as "is non-zero"
        return cond != 0
    raise TypeError(f"expected a Condition (e.g. sig('BrakeCmd.AbsActive') == 1), got {cond!r}")


@dataclass
class WindowStats:
    """What the signals of a condition did inside a time window: for failure messages."""

    signals: tuple[str, ...]
    frames: int = 0
    first: dict[str, float] = field(default_factory=dict)
    last: dict[str, float] = field(default_factory=dict)
    lo: dict[str, float] = field(default_factory=dict)
    hi: dict[str, float] = field(default_factory=dict)
    last_time_s: float = math.nan
    matched_frames: int = 0

    def add(self, values: dict[str, float], time_s: float, matched: bool) -> None:
        self.frames += 1
        self.last_time_s = time_s
        self.matched_frames += int(matched)
        for s in self.signals:
            if s not in values:
                continue
            v = values[s]
            self.first.setdefault(s, v)
            self.last[s] = v
            self.lo[s] = min(self.lo.get(s, v), v)
            self.hi[s] = max(self.hi.get(s, v), v)

    def describe(self) -> str:
        if not self.frames:
            return "no frame carrying " + ", ".join(self.signals) + " was seen in the window"
        parts = []
        for s in self.signals:
            if s not in self.last:
                parts.append(f"{s} never seen")
            elif self.lo[s] == self.hi[s]:
                parts.append(f"{s} was {fmt_value(self.lo[s])} throughout")
            else:
                parts.append(f"{s} ranged {fmt_value(self.lo[s])}..{fmt_value(self.hi[s])} "
                             f"(first {fmt_value(self.first[s])}, last {fmt_value(self.last[s])})")
        return "; ".join(parts) + f" ({self.frames} frames, last at {self.last_time_s:.3f} s)"
