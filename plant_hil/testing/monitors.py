"""Per-frame monitors over a test (the CANoe test-service-library idea): cycle-time and E2E checks.

A monitor sees every frame the rig observes, with its rig time (simulated in lockstep, wall in real time), and
counts violations with the offending frames' times; ``failure()`` is the text a failing test shows.

* :class:`CycleTimeMonitor`: the interval between two consecutive frames of one ID against the frame's
  ``GenMsgCycleTime`` (or a given period): a violation is an interval below ``min_s`` or above ``max_s``
  (default: the period -/+ ``tolerance``, 10 %).  A frame that stops counts once, when it comes back, and once
  more at :meth:`finish` if it is still missing at the end (``"timeout"``).
* :class:`E2EMonitor`: every frame of one E2E-protected ID through the codec's receiver (CRC, alive counter,
  DLC, range): each reject is a violation with its reason (``BAD_CRC``, ``COUNTER_REPEATED``, ...); a gap of
  more than ``watch.GAP_CYCLES`` cycles is one more (``NO_DATA``): frames that never came were never checked.

A monitor that saw no frame of its frame at all fails (it checked nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ecu.comms import codec, dbc
from plant_hil.testing.watch import Coverage

#: Violations listed in a failure message at most (the count is always complete).
LIST_MAX = 10


@dataclass
class Violation:
    time_s: float
    what: str


@dataclass
class _Base:
    frame: str
    violations: list[Violation] = field(default_factory=list)
    frames_seen: int = 0

    @property
    def count(self) -> int:
        return len(self.violations)

    @property
    def ok(self) -> bool:
        return not self.violations

    def _list(self) -> str:
        shown = ", ".join(f"{v.time_s:.3f} s ({v.what})" for v in self.violations[:LIST_MAX])
        more = f", ... {self.count - LIST_MAX} more" if self.count > LIST_MAX else ""
        return shown + more


class CycleTimeMonitor(_Base):
    """Interval checks on one frame ID; see the module docstring."""

    def __init__(self, frame: str, *, period_s: float | None = None, tolerance: float = 0.1,
                 min_s: float | None = None, max_s: float | None = None, start_s: float = 0.0):
        super().__init__(frame)
        self.arbitration_id = dbc.frame_id(frame)
        self.period_s = dbc.cycle_time_s(frame) if period_s is None else float(period_s)
        self.min_s = self.period_s * (1.0 - tolerance) if min_s is None else float(min_s)
        self.max_s = self.period_s * (1.0 + tolerance) if max_s is None else float(max_s)
        self.start_s = start_s
        self.last_s: float | None = None
        self.max_seen_s = 0.0
        self.min_seen_s = float("inf")
        self._eps = 1e-9

    def on_frame(self, msg, time_s: float, stamp_s: float | None = None) -> None:
        """``time_s``: the time the interval is timed at; ``stamp_s``: the frame's own time on the bus, where a
        violation is placed (real time: the rig times a command net of its sensor frame's lateness)."""
        if msg.arbitration_id != self.arbitration_id or time_s < self.start_s:
            return
        self.frames_seen += 1
        at = time_s if stamp_s is None else stamp_s
        last = self.last_s
        self.last_s = time_s
        if last is None:
            return
        dt = time_s - last
        self.max_seen_s = max(self.max_seen_s, dt)
        self.min_seen_s = min(self.min_seen_s, dt)
        if dt < self.min_s - self._eps:
            self.violations.append(Violation(at, f"interval {dt * 1e3:.3f} ms < {self.min_s * 1e3:.3f} ms"))
        elif dt > self.max_s + self._eps:
            self.violations.append(Violation(at, f"interval {dt * 1e3:.3f} ms > {self.max_s * 1e3:.3f} ms"))

    def finish(self, end_s: float) -> None:
        """At the end of the test: a frame missing for longer than ``max_s`` is one more violation, and a monitor
        that saw no frame at all has checked nothing (a violation however short it ran)."""
        if self.last_s is None:
            self.violations.append(Violation(end_s, f"no frame seen in {self.start_s:.3f}..{end_s:.3f} s"))
        elif end_s - self.last_s > self.max_s + self._eps:
            self.violations.append(Violation(end_s, f"timeout: none for {(end_s - self.last_s) * 1e3:.3f} ms "
                                                    f"since {self.last_s:.3f} s"))

    def failure(self) -> str:
        return (f"cycle time of {self.frame} (0x{self.arbitration_id:03X}, period {self.period_s * 1e3:g} ms, "
                f"allowed {self.min_s * 1e3:.3f}..{self.max_s * 1e3:.3f} ms): {self.count} violation(s) in "
                f"{self.frames_seen} frames at {self._list()}")


class E2EMonitor(_Base):
    """E2E checks (CRC, alive counter, DLC, range) on one protected frame ID."""

    def __init__(self, frame: str, *, start_s: float = 0.0):
        super().__init__(frame)
        if codec.frame_codec(frame).e2e is None:
            raise ValueError(f"frame {frame!r} carries no E2E protection in {dbc.dbc_path()}")
        self.arbitration_id = dbc.frame_id(frame)
        self.receiver = codec.Receiver([frame])
        self.start_s = start_s
        self.by_reason: dict[str, int] = {}
        self.coverage = Coverage([frame], start_s)
        self._gaps_seen = 0

    def on_frame(self, msg, time_s: float, stamp_s: float | None = None) -> None:
        """Judged at the frame's own bus stamp where there is one: what this monitor covers is whether and when
        frames were on the bus (a command's net-of-lateness time, ``time_s`` in real time, is the cycle-time
        monitor's)."""
        at = time_s if stamp_s is None else stamp_s
        if msg.arbitration_id != self.arbitration_id or at < self.start_s:
            return
        self.frames_seen += 1
        self.coverage.on_frame(self.frame, at)
        self._take_gap()
        res = self.receiver.decode(msg)
        if type(res) is codec.RejectReason:
            self.violations.append(Violation(at, res.name))
            self.by_reason[res.name] = self.by_reason.get(res.name, 0) + 1

    def _take_gap(self) -> None:
        """Frames the monitor never saw were never checked: a gap of more than GAP_CYCLES is a violation."""
        g = self.coverage.gap
        if g is not None:
            self.violations.append(Violation(g.to_s, f"NO_DATA {g.from_s:.3f}..{g.to_s:.3f} s"))
            self.by_reason["NO_DATA"] = self.by_reason.get("NO_DATA", 0) + 1
            self.coverage.gap = None

    def finish(self, end_s: float) -> None:
        """A frame missing at the end, or never seen, was not checked: a violation."""
        if not self.frames_seen:
            self.violations.append(Violation(end_s, f"no frame seen in {self.start_s:.3f}..{end_s:.3f} s"))
            self.by_reason["NO_DATA"] = self.by_reason.get("NO_DATA", 0) + 1
            return
        self.coverage.finish(end_s)
        self._take_gap()

    def failure(self) -> str:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.by_reason.items()))
        return (f"E2E errors on {self.frame} (0x{self.arbitration_id:03X}): {self.count} in {self.frames_seen} "
                f"frames ({reasons}) at {self._list()}")
