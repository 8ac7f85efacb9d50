"""Fixed-rate cycle loop for the ECU runtime (read -> update -> write at a fixed period).

The loop is the only place in the ECU that knows time. It wakes at absolute deadlines
``deadline_k = t0_ns + k * period_ns`` (never ``sleep(period)``, which drifts by the execution time and
the wake-up latency of every cycle), calls ``cycle_fn(k, deadline_ns)`` and records, per executed cycle,
into preallocated int64 arrays:

* wake lateness = wake time - absolute deadline, ns (the quantity cyclictest reports);
* execution time = cycle end - wake time, ns;
* actual period = wake time - previous wake time, ns (ros2_control's "periodicity").

Overrun policy: if a cycle ends after the *next* deadline, that is one overrun; the deadlines already in the
past are skipped (counted in ``skipped_cycles``) and the loop resumes at the next future deadline instead of
running the missed cycles back to back. A controller that is fed ``k`` (or ``deadline_ns``) sees the gap.

Modes:

* ``"sleep"``: ``time.sleep`` of the remaining time to the deadline, computed from the clock each cycle.
  CPython 3.11 turns that into ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` on its own deadline,
  so the wake is never early; the lateness is the kernel's wake-up latency plus the thread's timer slack,
  which the loop lowers to 1 ns while it runs (a SCHED_OTHER thread's default is 50 us; ``ecu.rt.timer_slack``).
* ``"precise"``: sleep to ``deadline - precise_margin_s``, then spin on the clock up to the deadline.
  Costs about ``margin / period`` of one CPU (about 10 % at 1 kHz with 100 us) and is what holds 5 kHz.
  Do not use a large margin under SCHED_FIFO: the kernel's RT throttling (sched_rt_runtime_us) stops a task
  that spins for most of a second.

Hot-path discipline: arrays are preallocated ``array('q')``, the clock/sleep/callback are bound to locals,
and the only call that can block is the sleep. (CPython still creates int/float objects for the
arithmetic; those are freed at once and never trigger the cyclic GC.)
"""

from __future__ import annotations

import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ecu.rt.timer_slack import hold_loop_timer_slack

__all__ = ["FixedRateLoop", "LoopRecord", "MODES"]

MODES = ("sleep", "precise")

CycleFn = Callable[[int, int], bool]
StopFlag = Any  # a zero-arg callable returning bool, or anything with is_set() (threading.Event)


def _zeros_q(n: int) -> array[int]:
    """A preallocated signed 64-bit array of n zeros."""
    return array("q", bytes(8 * n))


@dataclass(frozen=True)
class LoopRecord:
    """What one ``FixedRateLoop.run`` measured. All times in ns (int64), CLOCK_MONOTONIC unless a fake
    clock was injected.

    Fields:
        nominal_period_ns: the loop's period, ns.
        mode: "sleep" or "precise"; precise_margin_ns: spin margin used in "precise" mode, ns.
        cycles: executed cycles (rows recorded).
        deadlines: deadline slots consumed = cycles + skipped_cycles (slots after a stop are not counted).
        overruns: cycles that ended after the next deadline.
        skipped_cycles: deadlines that were skipped (never executed) because of overruns.
        stopped_by: "n_cycles", "cycle_fn" (it returned False) or "stop_flag".
        t0_ns: deadline of slot k = 0 on the loop's clock, ns.
        wall_ns, cpu_ns: real monotonic time and process CPU time (time.process_time_ns) spent in run(),
            ns; always the real clocks, even when a fake clock drives the loop.
        timer_slack_ns: the loop thread's timer slack while it ran, ns (None: the system's, not set).
    """

    nominal_period_ns: int
    mode: str
    precise_margin_ns: int
    cycles: int
    deadlines: int
    overruns: int
    skipped_cycles: int
    stopped_by: str
    t0_ns: int
    wall_ns: int
    cpu_ns: int
    _lateness: array[int]
    _execution: array[int]
    _period: array[int]
    _index: array[int]
    _phase: array[int] | None = None  # sensor-synchronised loop only (ecu.rt.sensor_sync): phase error per cycle
    sync: dict[str, Any] | None = None  # sensor-synchronised loop only: window, lock and release counts
    _deadline_late: array[int] | None = None  # sensor-synchronised loop only: wake - the cycle's own deadline
    timer_slack_ns: int | None = None

    def _view(self, buf: array[int]) -> np.ndarray:
        return np.frombuffer(buf, dtype=np.int64)[: self.cycles]

    @property
    def lateness_ns(self) -> np.ndarray:
        """Wake time - absolute deadline per executed cycle, ns (>= 0 with the real clock)."""
        return self._view(self._lateness)

    @property
    def execution_ns(self) -> np.ndarray:
        """cycle_fn duration per executed cycle (wake to cycle end), ns."""
        return self._view(self._execution)

    @property
    def actual_period_ns(self) -> np.ndarray:
        """Wake-to-wake interval, ns; one value fewer than cycles (the first cycle has no predecessor).
        Spans skipped deadlines, so a skip shows as a multiple of the period."""
        return self._view(self._period)[1:]

    @property
    def deadline_index(self) -> np.ndarray:
        """Deadline slot k of each executed cycle (gaps are skipped deadlines)."""
        return self._view(self._index)

    @property
    def phase_ns(self) -> np.ndarray | None:
        """Sensor-synchronised loop: frame arrival - nominal point per cycle, ns (``sensor_sync.PHASE_NONE`` where
        no frame released the cycle); None for a free-running loop."""
        return None if self._phase is None else self._view(self._phase)

    @property
    def deadline_lateness_ns(self) -> np.ndarray | None:
        """Sensor-synchronised loop: wake - the cycle's own deadline, ns (< 0: released by its frame before it);
        what a miss is measured on there. None for a free-running loop (its lateness is against its deadline)."""
        return None if self._deadline_late is None else self._view(self._deadline_late)

    @property
    def cpu_fraction(self) -> float:
        """Process CPU time / wall time over the run (1.0 = one core busy)."""
        return self.cpu_ns / self.wall_ns if self.wall_ns > 0 else 0.0

    def counts(self) -> dict[str, Any]:
        """The scalar counters as a JSON-ready dict."""
        return {
            "nominal_period_ns": self.nominal_period_ns,
            "mode": self.mode,
            "precise_margin_ns": self.precise_margin_ns,
            "cycles": self.cycles,
            "deadlines": self.deadlines,
            "overruns": self.overruns,
            "skipped_cycles": self.skipped_cycles,
            "stopped_by": self.stopped_by,
            "wall_ns": self.wall_ns,
            "cpu_ns": self.cpu_ns,
            "cpu_fraction": self.cpu_fraction,
            "timer_slack_ns": self.timer_slack_ns,
            "sync": self.sync if self.sync is not None else {"mode": "free"},
        }


class FixedRateLoop:
    """Run a callback at absolute, evenly spaced deadlines and record its timing.

    Args:
        period_s: cycle period, s (1e-3 for 1 kHz). Converted once to integer ns.
        max_cycles: capacity of the preallocated record (deadline slots), >= 1. ``run`` never runs more.
        mode: "sleep" (clock_nanosleep to the deadline) or "precise" (sleep to deadline - margin, then spin).
        precise_margin_s: spin margin for "precise", s (default 100e-6).
        clock_ns: monotonic clock returning int ns (default time.monotonic_ns); inject a fake for tests.
        sleep_fn: sleep taking float seconds (default time.sleep); inject a fake for tests. The loop only
            ever passes it the remaining time to an absolute target, never the period.
    """

    def __init__(
        self,
        period_s: float,
        max_cycles: int,
        mode: str = "sleep",
        precise_margin_s: float = 100e-6,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep_fn: Callable[[float], None] = time.sleep,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0 s, got {period_s!r}")
        period_ns = round(period_s * 1e9)
        if period_ns < 1:
            raise ValueError(f"period_s={period_s!r} rounds to {period_ns} ns; expected >= 1 ns")
        if int(max_cycles) != max_cycles or max_cycles < 1:
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles!r}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        margin_ns = round(precise_margin_s * 1e9)
        if mode == "precise" and not 0 <= margin_ns < period_ns:
            raise ValueError(
                f"precise_margin_s={precise_margin_s!r} must be >= 0 and below period_s={period_s!r}"
            )
        self.period_ns: int = period_ns
        self.max_cycles: int = int(max_cycles)
        self.mode: str = mode
        self.precise_margin_ns: int = margin_ns if mode == "precise" else 0
        self._clock_ns = clock_ns
        self._sleep = sleep_fn
        # Preallocated once per loop object; run() reuses them (a record is a snapshot copy, see run()).
        self._lateness = _zeros_q(self.max_cycles)
        self._execution = _zeros_q(self.max_cycles)
        self._period = _zeros_q(self.max_cycles)
        self._index = _zeros_q(self.max_cycles)

    @property
    def period_s(self) -> float:
        """The period actually used, s (after rounding to whole ns)."""
        return self.period_ns / 1e9

    def run(
        self,
        cycle_fn: CycleFn,
        n_cycles: int | None = None,
        stop_flag: StopFlag | None = None,
        t0_ns: int | None = None,
    ) -> LoopRecord:
        """Run ``cycle_fn(k, deadline_ns)`` at deadlines ``t0_ns + k * period_ns`` for k = 0 .. n_cycles-1.

        Args:
            cycle_fn: called once per executed cycle with the deadline slot k and its absolute deadline (ns,
                on ``clock_ns``). Returns True to continue, False to stop after this cycle
                (any falsy value, None included, stops: forget the return and you get one cycle).
            n_cycles: deadline slots to run (skipped slots count), <= max_cycles; default max_cycles. The
                run therefore ends by ``t0_ns + n_cycles * period_ns`` plus the last cycle's execution time.
            stop_flag: a threading.Event-like object (``is_set()``) or a zero-arg callable, polled once per
                cycle after cycle_fn; it must not block.
            t0_ns: absolute deadline of slot 0 on ``clock_ns``; default one period after the call (so that
                several processes can share a phase, pass the same t0).

        Returns:
            LoopRecord with copies of the recorded rows, so the loop can be run again.
        """
        if n_cycles is None:
            n_cycles = self.max_cycles
        if int(n_cycles) != n_cycles or not 0 <= n_cycles <= self.max_cycles:
            raise ValueError(f"n_cycles must be an integer in [0, max_cycles={self.max_cycles}], got {n_cycles!r}")
        n_cycles = int(n_cycles)

        if stop_flag is None:
            stop_check = None
        elif hasattr(stop_flag, "is_set"):
            stop_check = stop_flag.is_set
        elif callable(stop_flag):
            stop_check = stop_flag
        else:
            raise TypeError(f"stop_flag must have is_set() or be callable, got {type(stop_flag).__name__}")

        # Locals: no attribute lookups in the hot loop.
        clock = self._clock_ns
        sleep = self._sleep
        period = self.period_ns
        margin = self.precise_margin_ns
        precise = self.mode == "precise"
        lateness_a = self._lateness
        execution_a = self._execution
        period_a = self._period
        index_a = self._index

        release_slack = hold_loop_timer_slack()
        wall_start = time.monotonic_ns()
        cpu_start = time.process_time_ns()
        t0 = clock() + period if t0_ns is None else int(t0_ns)
        k = 0
        i = 0
        overruns = 0
        skipped = 0
        prev_wake = 0
        end = t0
        stopped_by = "n_cycles"

        while k < n_cycles:
            deadline = t0 + k * period
            if precise:
                remaining = deadline - margin - clock()
                if remaining > 0:
                    sleep(remaining / 1e9)
                wake = clock()
                while wake < deadline:
                    wake = clock()
            else:
                remaining = deadline - clock()
                if remaining > 0:
                    sleep(remaining / 1e9)
                wake = clock()

            keep_going = cycle_fn(k, deadline)
            end = clock()

            lateness_a[i] = wake - deadline
            execution_a[i] = end - wake
            period_a[i] = wake - prev_wake if i else 0
            index_a[i] = k
            prev_wake = wake
            i += 1

            if not keep_going:
                stopped_by = "cycle_fn"
                k += 1
                break
            if stop_check is not None and stop_check():
                stopped_by = "stop_flag"
                k += 1
                break

            k += 1
            if end > t0 + k * period:
                # Overrun: resume at the first deadline strictly in the future, never burst to catch up.
                overruns += 1
                k_next = (end - t0) // period + 1
                if k_next > n_cycles:
                    k_next = n_cycles
                skipped += k_next - k
                k = k_next

        cpu_ns = time.process_time_ns() - cpu_start
        wall_ns = time.monotonic_ns() - wall_start
        slack_ns = release_slack()
        return LoopRecord(
            nominal_period_ns=period,
            mode=self.mode,
            precise_margin_ns=margin,
            cycles=i,
            deadlines=i + skipped,
            overruns=overruns,
            skipped_cycles=skipped,
            stopped_by=stopped_by,
            t0_ns=t0,
            wall_ns=wall_ns,
            cpu_ns=cpu_ns,
            _lateness=lateness_a[:i],
            _execution=execution_a[:i],
            _period=period_a[:i],
            _index=index_a[:i],
            timer_slack_ns=slack_ns,
        )
