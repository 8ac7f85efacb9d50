"""The real-time rig's own timing, and when a verdict cannot be given because of it.

The rig measures itself: the plant (vehicle or stimulus node, its own process) reports every period that started
late (``plant_hil.testing.rt_link.REPORT_LATE_S`` or more, missed periods included), and the tap's records carry
its lateness (read time - bus stamp) and the frames the bus lost to it.  The machine is measured too: a stall
probe on every CPU (``plant_hil.testing.rt_probe``, SCHED_FIFO above every node of the rig) reports each wake-up
it made late, the time that CPU was taken from all of them (a virtual machine's host preempting its vCPU, which
no node sees as its own stall).  Each is a :class:`Stall` on rig time.

The rule.  A check has a timing tolerance: a window check (``wait_for``, ``assert_always``, ``assert_never``)
tolerates what its data coverage tolerates, one cycle of the fastest cyclic frame it reads beyond the nominal one
(``watch.GAP_CYCLES`` - 1 cycles; 1 ms for BrakeCmd or WheelSpeed); a cycle-time monitor its own tolerance
(``max_s`` - period; 0.1 ms for BrakeCmd at +-10 %).  If the rig stalled for longer than that inside the part of
the window the check judged (from its start to its hit or its end), the check is *inconclusive*, whatever it saw:
the stimulus it claims was not delivered on time, or the data it judged was not measured on time.  A monitor is
inconclusive when every one of its violations lies within two periods after such a stall, and fails when any
violation does not.  A participant failure (the ECU exited, hung, fell silent, restarted) is a failure, never
inconclusive.  An ECU that is late while no CPU was taken from the rig (every probe on time) and no node of the
rig was late is late by itself: its violations fail (the probes run above the ECU, so its own load never makes
them late).  The tap's lateness alone changes no stamp (frames carry the bus's stamp); it is a stall when the
bus lost frames to the tap, or when it was more than ``TAP_STALL_S`` late (its queue may have overflowed
where the bus does not count losses).
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass

from ecu.comms import dbc
from ecu.errors import AbsHilError
from plant_hil.testing.rt_link import PROBE_PERIOD_S

#: tap lateness that counts as a stall of the rig where the bus does not count what it lost (see the docstring)
TAP_STALL_S = 0.02


@functools.cache
def signal_bit(frame: str, signal: str) -> tuple[int, int]:
    """(byte, shift) of a little-endian signal of at most 4 bits that does not cross a byte (from the DBC): how
    the rig reads a counter or a flag from a frame's bytes without decoding it."""
    sg = dbc.message(frame).get_signal_by_name(signal)
    assert sg.byte_order == "little_endian" and sg.length <= 8 - sg.start % 8, (frame, signal)
    return sg.start // 8, sg.start % 8


class Inconclusive(AbsHilError):
    """The rig's own timing cannot support the verdict; the message starts with "inconclusive:" and names the
    stall and the window (the pytest plugin reports it as a skip, or a failure with --abs-inconclusive=fail)."""


@dataclass(frozen=True)
class Stall:
    who: str  # "vehicle", "stimulus node", "tap", "ECU's host", "CPU 1"
    start_s: float  # rig time
    duration_s: float
    what: str
    #: where the stall lies somewhere in a span it was reported for (the ECU's 10 ms EcuTiming window), its end
    until_s: float | None = None
    #: what the stall caused after it, up to ``until_s`` (then the stall itself is at ``start_s``)
    then: str = ""

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s if self.until_s is None else self.until_s

    def __str__(self) -> str:
        if self.then and self.until_s is not None:
            return (f"the {self.who} {self.what} {self.duration_s * 1e3:.1f} ms at {self.start_s:.3f} s, then "
                    f"{self.then} until {self.until_s:.3f} s")
        where = (f"at {self.start_s:.3f} s" if self.until_s is None
                 else f"in {self.start_s:.3f}..{self.until_s:.3f} s")
        return f"the {self.who} {self.what} {self.duration_s * 1e3:.1f} ms {where}"


class RigTiming:
    """Stalls of the rig, in the order they were measured."""

    def __init__(self) -> None:
        self.stalls: list[Stall] = []
        self.tap_late_max_s = 0.0
        self.plant_late_max_s = 0.0

    def plant_late(self, who: str, start_s: float, late_s: float, refused_s: float = 0.0) -> None:
        """The plant's period at ``start_s`` ran ``late_s`` late.  ``refused_s`` > 0: the deadlines it skipped
        jumped the sensor frame's alive counter beyond the receiver's max delta, so the ECU refuses the frames
        of the new sequence until it resynchronises on it, this long after the stall: the stall's too."""
        self.plant_late_max_s = max(self.plant_late_max_s, late_s)
        if refused_s > 0.0:
            self.stalls.append(Stall(who, start_s, late_s, "ran late by", start_s + late_s + refused_s,
                                     "the ECU refused its sensor frames (the alive counter jumped over the slots "
                                     "it skipped) and resynchronised"))
        else:
            self.stalls.append(Stall(who, start_s, late_s, "ran late by"))

    def tap_record(self, stamp_s: float, read_s: float) -> None:
        late = read_s - stamp_s
        if late > self.tap_late_max_s:
            self.tap_late_max_s = late
        if late > TAP_STALL_S:
            last = self.stalls[-1] if self.stalls else None
            if last is not None and last.who == "tap" and stamp_s <= last.end_s:
                return  # the same stall, still being read
            self.stalls.append(Stall("tap", stamp_s, late, "read frames late by"))

    def tap_lost(self, after_s: float, by_s: float, n: int) -> None:
        """The bus lost ``n`` frames to the tap between its reads at ``after_s`` and ``by_s``."""
        self.stalls.append(Stall("tap", after_s, max(0.0, by_s - after_s),
                                 f"lost {n} frame(s) (its queue was full) within"))

    def sensor_late(self, who: str, slot_s: float, late_s: float) -> None:
        """A sensor frame sent ``late_s`` after its slot: later than the ECU waits for it."""
        self.stalls.append(Stall(who, slot_s, late_s, "sent its sensor frame later than its usual phase by"))

    def ecu_window(self, start_s: float, end_s: float, wake_late_s: float, exec_s: float, fit_s: float) -> None:
        """The ECU's own report of its window ``start_s..end_s`` (EcuTiming): its longest wake-up lateness (the
        host's: the time from the frame that released a cycle to the ECU running it, what cyclictest measures
        of an operating system) and its longest execution.  The wake-up lateness is a stall of the rig only where
        every cycle of the window ended within ``fit_s`` (before the next cycle's receive window opens), so that
        no overrun of the ECU's own delayed its next wake-up."""
        if exec_s <= fit_s and wake_late_s > 0.0:
            self.stalls.append(Stall("ECU's host", start_s, wake_late_s, "woke the ECU late by", until_s=end_s))

    def host_wait(self, who: str, start_s: float, end_s: float, waited_s: float) -> None:
        """``who`` (a process of the rig) was found to have waited ``waited_s`` for a CPU between the samples at
        ``start_s`` and ``end_s``.  The kernel adds a wait when the task runs again, so the wait lies in the
        ``waited_s`` before ``end_s``, which may reach back before the previous sample."""
        self.stalls.append(Stall(f"host of the {who}", min(start_s, end_s - waited_s), waited_s,
                                 "kept it waiting for a CPU", until_s=end_s))

    def cpu_late(self, cpu: int, deadline_s: float, woke_s: float, late_s: float, period_s: float) -> None:
        """The stall probe of ``cpu`` woke ``late_s`` after its deadline ``deadline_s`` (at ``woke_s``): the CPU
        was taken from every node of the rig for at least that long, somewhere after the probe's previous
        wake-up (up to a period before its deadline) and before ``woke_s``."""
        self.stalls.append(Stall(f"CPU {cpu}", deadline_s - period_s, late_s,
                                 "was taken from the rig (its stall probe woke late) for", until_s=woke_s))

    def summary(self, limit: int = 3) -> str:
        """The rig's own timing in one line (for a failure report: what the rig measured of itself)."""
        worst = sorted(self.stalls, key=lambda s: -s.duration_s)[:limit]
        return (f"rig timing: {len(self.stalls)} stall(s), plant late <= {self.plant_late_max_s * 1e3:.2f} ms, tap "
                f"late <= {self.tap_late_max_s * 1e3:.2f} ms" + (f"; longest: {'; '.join(map(str, worst))}"
                                                                  if worst else ""))

    def beyond(self, start_s: float, end_s: float, tolerance_s: float) -> list[Stall]:
        """Stalls longer than ``tolerance_s`` (or that lost frames) overlapping [start_s, end_s]."""
        return [s for s in self.stalls if (s.duration_s > tolerance_s or s.who == "tap" and "lost" in s.what)
                and s.start_s <= end_s and s.end_s >= start_s]

    def verdict(self, start_s: float, end_s: float, tolerance_s: float, what: str) -> str:
        """'' if the rig kept time over the window, else the inconclusive reason."""
        bad = self.beyond(start_s, end_s, tolerance_s)
        if not bad:
            return ""
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        worst = max(bad, key=lambda s: s.duration_s)
        return (f"inconclusive: {worst}{more}, beyond the {tolerance_s * 1e3:g} ms this check tolerates, in the "
                f"window {start_s:.3f}..{end_s:.3f} s of {what} (wall time, real time)")

    def explains(self, time_s: float, period_s: float, tolerance_s: float) -> Stall | None:
        """A stall beyond ``tolerance_s`` in the two periods up to ``time_s`` (a monitor's violation)."""
        bad = self.beyond(time_s - 2 * period_s, time_s, tolerance_s)
        return bad[0] if bad else None


#: a sensor frame is never sent before its period slot (the plant's loop waits for it); this fraction of a period
#: allows for the conversion of the loop's clock to the bus's
SLOT_EARLY = 0.05


class SensorSlots:
    """Each sensor frame's lateness against its period slot (slot k of the plant is due at rig time k * period).

    The slot is found from the frame's alive counter, which counts slots (after a stall the plant skips the
    counter values of the slots it missed): the latest slot not after the frame that is as many slots after the
    previous frame's as the counter advanced (mod 16).  So a frame up to 16 periods late gets its own slot, not
    the nearest one (which would make a frame late by more than half a period early).  Where the counter cannot
    count slots (the test froze or corrupted it) the frame is taken in the latest slot not after it.

    The ECU says which sensor frame each command answers (its echo of the frame's counter).  A command that
    echoes the same frame as the one before it comes from a cycle that ran at the ECU's own deadline without a
    new frame: the frame of that period was not there in time, however late the rig's estimate of the ECU's
    deadline makes it (:meth:`answer` and :meth:`frame` return that frame's lateness as a *missed* cycle, so the
    rig counts it as the sensor's stall; a frame on its phase that the ECU rejected stays a stall of ~0, which no
    check tolerates less than)."""

    def __init__(self, period_s: float, gain: float) -> None:
        self.period_s = period_s
        self.gain = gain
        self._ref: tuple[int, int] | None = None  # (slot, counter) of the previous frame
        self.late_s = [0.0] * 16  # by alive counter: the newest frame's lateness
        self.arrival_s = [-1e9] * 16  # by alive counter: the newest frame's rig time
        #: the sensor's usual lateness, tracked as the ECU's phase lock tracks it (first order, ``gain`` per frame):
        #: the ECU expects its frames there, so only a frame late beyond it can miss its cycle
        self.phase_s: float | None = None
        self._echo: int | None = None  # the sensor counter the previous command echoed
        self._newest: tuple[int, float, float, bool] | None = None  # (counter, slot s, over s, reported) of the newest frame
        self._missed = False  # a command ran without a new frame and the frame it missed has not come yet

    def excess(self, late_s: float) -> float:
        """How much later than the sensor's usual phase a frame ``late_s`` after its slot is (before tracking it)."""
        return late_s - (late_s if self.phase_s is None else self.phase_s)

    def frame(self, t_s: float, counter: int) -> float:
        """Record a frame at rig time ``t_s``; returns how much later than the usual phase it came."""
        top = math.floor(t_s / self.period_s + SLOT_EARLY)
        slot = top
        if self._ref is not None:
            ref_slot, ref_counter = self._ref
            by_counter = top - (top - ref_slot - (counter - ref_counter)) % 16
            # one frame per slot, in order: a counter that puts the frame at or before the previous one's slot
            # does not count slots (frozen, repeated or skipped by a disturbance the test injected)
            if by_counter > ref_slot:
                slot = by_counter
        self._ref = (slot, counter)
        late = t_s - slot * self.period_s
        self.late_s[counter & 0x0F] = late
        self.arrival_s[counter & 0x0F] = t_s
        over = self.excess(late)
        self.phase_s = late if self.phase_s is None else self.phase_s + self.gain * (late - self.phase_s)
        self._newest = (counter & 0x0F, t_s - over, over, self._missed)
        self._missed = False
        return over

    def missed_by_newest(self) -> tuple[float, float] | None:
        """(its phase point, its lateness beyond it) if the newest frame came after the ECU ran the cycle it
        should have released without it (see the class docstring), else None."""
        n = self._newest
        return (n[1], n[2]) if n is not None and n[3] else None

    def command_time(self, t_s: float, echo: int, released_within_s: float) -> float:
        """The time a command at ``t_s`` echoing sensor counter ``echo`` is timed at: net of the frame's lateness
        against its slot where the frame released the cycle (the command left within ``released_within_s`` of
        it: the ECU waited for it, so the frame's lateness is the sensor's, not the ECU's); else net of the
        sensor's usual lateness only.  A cycle that ran at the ECU's own deadline, or one its frame waited for
        in the socket (the ECU's schedule a cycle behind, catching up), was not moved by that frame's
        lateness: subtracting it would put the sensor's jitter into the ECU's interval."""
        e = echo & 0x0F
        if t_s - self.arrival_s[e] <= released_within_s:
            return t_s - self.late_s[e]
        return t_s - (0.0 if self.phase_s is None else self.phase_s)

    def answer(self, echo: int) -> tuple[float, float] | None:
        """A command echoing sensor counter ``echo``: (phase point, lateness) of a frame it shows the ECU's
        cycle missed, if that frame has already come (else it is reported with the frame, by
        :meth:`missed_by_newest`); None if the command answers a new frame."""
        repeated, self._echo = echo == self._echo, echo
        if not repeated:
            return None
        n = self._newest
        if n is not None and n[0] != echo and not n[3]:
            self._newest = (n[0], n[1], n[2], True)
            return n[1], n[2]
        self._missed = True
        return None


class CpuProbes:
    """The rig's side of the probes: one per CPU the rig may run on, their records turned into stalls of the
    rig's timing (``RigTiming.cpu_late``), and how far each has measured its CPU."""

    def __init__(self, timing) -> None:
        self.timing = timing
        self.at_s: dict[int, float] = {}  # CPU -> rig time up to which its probe has measured it
        self.period_s = PROBE_PERIOD_S

    @staticmethod
    def cpus() -> list[int]:
        try:
            return sorted(os.sched_getaffinity(0))
        except (OSError, AttributeError):
            return list(range(os.cpu_count() or 1))

    def start(self, procs, fd: int, ready_timeout_s: float) -> None:
        """Start a probe (``plant_hil.testing.rt_probe``) on every CPU, writing to ``fd`` (the tap's pipe), all
        at once."""
        children = [procs.start(f"probe{c}", ["-m", "plant_hil.testing.rt_probe", "--cpu", str(c), "--fd", str(fd),
                                              "--period-s", repr(self.period_s)],
                                ready_timeout_s=ready_timeout_s, defer_ready=True, pass_fds=(fd,))
                    for c in self.cpus()]
        for child in children:
            procs.wait_ready(child)

    def record(self, cpu: int, deadline_s: float, woke_s: float, data: bytes) -> None:
        """A probe record on rig time (see rt_link)."""
        if woke_s > self.at_s.get(cpu, -1e9):
            self.at_s[cpu] = woke_s
        late_s = int.from_bytes(data, "little") * 1e-9
        if late_s > 0.0:
            self.timing.cpu_late(cpu, deadline_s, woke_s, late_s, self.period_s)

    def behind(self, end_s: float) -> list[int]:
        """The CPUs whose probe has not yet measured up to ``end_s`` (a probe that never reported is not waited
        for: it measures nothing, see the module docstring)."""
        return [c for c, at in self.at_s.items() if at < end_s]

    def gone(self, cpu: int, now_s: float) -> None:
        """The probe of ``cpu`` has not reported since ``at_s[cpu]`` up to ``now_s``: the CPU was not there."""
        at = self.at_s[cpu]
        self.timing.cpu_late(cpu, at, now_s, max(0.0, now_s - at), self.period_s)
        self.at_s[cpu] = now_s
