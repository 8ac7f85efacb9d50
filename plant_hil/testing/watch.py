"""What the rig knows of its participants, and of the data a check relies on.

* :class:`RigEvent`: something that happened to a participant: the ECU exited, hung, fell silent or restarted,
  the vehicle or stimulus node failed, the vehicle fell back to conventional braking.  A *fatal* event fails the
  running test (:class:`ParticipantFailure`, naming the participant, the rig time and the exit status): nothing
  the test checks after it can be judged.  Every event is listed in a failing test's report.
* :class:`Coverage`: a check over a window needs data across the window.  Every cyclic frame (DBC
  ``GenMsgSendType`` Cyclic) the condition reads must arrive at least once every ``GAP_CYCLES`` of its
  ``GenMsgCycleTime`` from the window's start to its end; a longer gap fails as "no data from ... between ...
  and ...", since a condition on the newest value would otherwise be judged on a value that stopped changing.
  A signal of one channel of a multiplexed frame (``AbsWheelStatus.Slip[FL]``) needs that channel's frames: the
  frame cycles through its channels, so the channel's own cycle is the frame's times the number of channels, and a
  frame of the other channels covers nothing of it.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass

from ecu.comms import dbc
from ecu.errors import AbsHilError
from plant_hil.testing.signals import channel_of

#: Longest gap between two frames of a cyclic frame inside a checked window, in its cycles: one lost frame
#: (two cycles) is tolerated, a third missing cycle is no data.
GAP_CYCLES = 2.0

CYCLIC = "Cyclic"


class ParticipantFailure(AbsHilError, AssertionError):
    """A participant of the rig exited, hung, fell silent or restarted: the test fails whatever it checked."""


@dataclass(frozen=True)
class RigEvent:
    """``time_s``: rig time; ``who``: ECU, vehicle, stimulus node; ``fatal``: the test cannot pass after it."""

    time_s: float
    who: str
    what: str
    fatal: bool = False

    def __str__(self) -> str:
        return f"{self.time_s:.3f} s  {self.who} {self.what}"


@functools.cache
def cyclic_period_s(frame: str) -> float | None:
    """The frame's GenMsgCycleTime in s if the DBC sends it cyclically, else None (on event, on request)."""
    msg = dbc.message(frame)
    if msg.send_type != CYCLIC or not msg.cycle_time:
        return None
    return msg.cycle_time / 1000.0


@dataclass(frozen=True)
class Gap:
    frame: str
    from_s: float
    to_s: float
    cycle_s: float

    def describe(self, timebase: str) -> str:
        return (f"no data from {self.frame} between {self.from_s:.3f} and {self.to_s:.3f} s ({timebase}): "
                f"{(self.to_s - self.from_s) * 1e3:.1f} ms without a frame, more than {GAP_CYCLES:g} cycles of "
                f"{self.cycle_s * 1e3:g} ms")


def _stream(signal: str) -> tuple[str, int | None, float, str] | None:
    """(frame, channel or None, cycle s, the channel's label) that a condition on ``signal`` ("Frame.Signal" or
    "Frame.Signal[CH]") needs, None where the frame is not cyclic."""
    frame, _, name = signal.partition(".")
    period = cyclic_period_s(frame)
    if period is None:
        return None
    _, bracket, label = name.partition("[")
    msg = dbc.message(frame)
    ch = channel_of(msg, label[:-1]) if bracket else None
    if ch is None:
        return frame, None, period, ""
    channels = {i for t in msg.signals for i in (t.multiplexer_ids or ())}
    return frame, ch, period * len(channels), label[:-1]


class Coverage:
    """Gaps of the cyclic frames among ``frames`` over a window from ``start_s`` (see the module docstring); with
    ``signals``, also of each channel of a multiplexed frame a signal names."""

    def __init__(self, frames: Iterable[str], start_s: float, signals: Iterable[str] = ()):
        self.period_s: dict[str, float] = {f: p for f in frames if (p := cyclic_period_s(f)) is not None}
        #: (frame, channel) -> the key of that channel's stream ("AbsWheelStatus[FL]"), with its own cycle
        self._channel: dict[tuple[str, int], str] = {}
        self._mux: dict[str, str] = {}  # frame -> its multiplexer signal, for frames with a channel stream
        for sig in signals:
            st = _stream(sig)
            if st is None or st[1] is None:
                continue
            frame, ch, period, label = st
            if (frame, ch) in self._channel:
                continue
            key = f"{frame}[{label}]"
            self._channel[(frame, ch)] = key
            self._mux[frame] = next(s.name for s in dbc.message(frame).signals if s.is_multiplexer)
            self.period_s[key] = period
        self.last_s = dict.fromkeys(self.period_s, start_s)
        self.gap: Gap | None = None

    def on_frame(self, frame: str, time_s: float, decoded: dict | None = None) -> None:
        """A frame at ``time_s``; ``decoded`` (its signal values) tells a multiplexed frame's channel."""
        sel = self._mux.get(frame)
        if sel is not None and decoded is not None and sel in decoded:
            key = self._channel.get((frame, int(decoded[sel])))
            if key is not None:
                self._seen(key, time_s)
        self._seen(frame, time_s)

    def _seen(self, key: str, time_s: float) -> None:
        last = self.last_s.get(key)
        if last is None:
            return
        self._check(key, last, time_s)
        if time_s > last:
            self.last_s[key] = time_s

    def _check(self, frame: str, last: float, time_s: float) -> None:
        p = self.period_s[frame]
        if self.gap is None and time_s - last > GAP_CYCLES * p + 1e-9:
            self.gap = Gap(frame, last, time_s, p)

    def finish(self, end_s: float) -> Gap | None:
        """The first gap of the window ending at ``end_s`` (a frame missing since its last one counts)."""
        for frame, last in self.last_s.items():
            self._check(frame, last, end_s)
        return self.gap
