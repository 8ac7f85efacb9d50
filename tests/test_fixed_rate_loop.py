"""FixedRateLoop: deterministic timing with a fake clock, plus a bounded real-clock smoke test.

The fake clock is an integer ns counter; the fake sleep advances it by the requested time plus a fixed
oversleep, and cycle functions advance it by their "execution time". No real time passes.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

from ecu.rt.fixed_rate_loop import FixedRateLoop
from ecu.rt.timer_slack import LOOP_TIMER_SLACK_NS, set_timer_slack

PERIOD_NS = 1_000_000  # 1 kHz


class FakeTime:
    """Fake monotonic clock and sleep. ``read_step_ns`` advances the clock on every read (lets a spin end)."""

    def __init__(self, start_ns: int = 5_000_000_000, oversleep_ns: int = 0, read_step_ns: int = 0):
        self.now = start_ns
        self.oversleep_ns = oversleep_ns
        self.read_step_ns = read_step_ns
        self.sleeps: list[tuple[int, int]] = []  # (clock at call, requested ns)
        self.reads = 0

    def clock_ns(self) -> int:
        self.reads += 1
        if self.reads > 10_000_000:
            raise RuntimeError("fake clock read too often: the loop under test is not terminating")
        self.now += self.read_step_ns
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0, f"sleep called with non-positive {seconds!r} s"
        req_ns = round(seconds * 1e9)
        self.sleeps.append((self.now, req_ns))
        self.now += req_ns + self.oversleep_ns


def make_loop(ft: FakeTime, n: int, mode: str = "sleep", margin_s: float = 100e-6) -> FixedRateLoop:
    return FixedRateLoop(PERIOD_NS / 1e9, n, mode=mode, precise_margin_s=margin_s,
                         clock_ns=ft.clock_ns, sleep_fn=ft.sleep)


def work(ft: FakeTime, exec_ns):
    """cycle_fn that takes exec_ns(k) of fake time and logs (k, deadline, clock at entry)."""
    calls = []

    def cycle(k: int, deadline_ns: int) -> bool:
        calls.append((k, deadline_ns, ft.now))
        ft.now += exec_ns(k)
        return True

    return cycle, calls


def test_lateness_recorded_exactly_and_no_drift():
    ft = FakeTime(oversleep_ns=37_000)
    loop = make_loop(ft, 50)
    cycle, calls = work(ft, lambda k: 300_000 + 1_000 * (k % 7))
    rec = loop.run(cycle)
    assert rec.cycles == 50 and rec.deadlines == 50
    assert rec.overruns == 0 and rec.skipped_cycles == 0
    assert rec.stopped_by == "n_cycles"
    # Every wake is exactly 37 us late: absolute deadlines, so the oversleep does not accumulate.
    np.testing.assert_array_equal(rec.lateness_ns, np.full(50, 37_000))
    np.testing.assert_array_equal(rec.execution_ns, [300_000 + 1_000 * (k % 7) for k in range(50)])
    np.testing.assert_array_equal(rec.actual_period_ns, np.full(49, PERIOD_NS))
    np.testing.assert_array_equal(rec.deadline_index, np.arange(50))
    for k, deadline, entered in calls:
        assert deadline == rec.t0_ns + k * PERIOD_NS
        assert entered == deadline + 37_000
    assert rec.lateness_ns.dtype == np.int64


def test_sleep_is_to_the_absolute_deadline_never_the_period():
    ft = FakeTime()
    loop = make_loop(ft, 20)
    cycle, _ = work(ft, lambda k: 250_000 + 10_000 * k)
    rec = loop.run(cycle)
    assert len(ft.sleeps) == 20
    for k, (at_ns, req_ns) in enumerate(ft.sleeps):
        # The request is whatever remains until deadline k, computed from the clock at the call.
        assert at_ns + req_ns == rec.t0_ns + k * PERIOD_NS
    # After a cycle of 250+10k us the remaining time is 750-10k us, never the period.
    assert all(req != PERIOD_NS for _, req in ft.sleeps[1:])
    np.testing.assert_array_equal(rec.lateness_ns, np.zeros(20))


def test_overrun_detected_and_missed_deadlines_skipped_not_burst():
    ft = FakeTime(oversleep_ns=10_000)
    loop = make_loop(ft, 30)
    # Cycle k=3 takes 3.5 periods: it wakes at d3 + 10 us and ends at d3 + 3.51 ms, past d4, d5 and d6.
    cycle, calls = work(ft, lambda k: 3_500_000 if k == 3 else 200_000)
    rec = loop.run(cycle, n_cycles=30)
    assert rec.overruns == 1
    assert rec.skipped_cycles == 3
    ks = [k for k, _, _ in calls]
    assert ks == [0, 1, 2, 3] + list(range(7, 30))
    assert rec.cycles == 27 and rec.deadlines == 30
    np.testing.assert_array_equal(rec.deadline_index, ks)
    # No burst: the cycle after the overrun slept to d7 and woke with the usual lateness.
    np.testing.assert_array_equal(rec.lateness_ns, np.full(27, 10_000))
    assert rec.actual_period_ns[3] == 4 * PERIOD_NS  # wake 3 -> wake 7
    assert rec.execution_ns[3] == 3_500_000


def test_cycle_ending_exactly_on_next_deadline_is_not_an_overrun():
    ft = FakeTime()
    loop = make_loop(ft, 5)
    cycle, calls = work(ft, lambda k: PERIOD_NS if k == 1 else 1_000)
    rec = loop.run(cycle)
    assert rec.overruns == 0 and rec.skipped_cycles == 0
    assert [k for k, _, _ in calls] == [0, 1, 2, 3, 4]


def test_late_wake_beyond_next_deadline_counts_as_overrun():
    """A stall inside the sleep (VM hiccup) that wakes past the next deadline also skips, no burst."""
    ft = FakeTime()
    loop = make_loop(ft, 10)
    stall = {2: 2_300_000}
    orig_sleep = ft.sleep
    n_sleeps = [0]

    def stalling_sleep(seconds):
        orig_sleep(seconds)
        ft.now += stall.get(n_sleeps[0], 0)
        n_sleeps[0] += 1

    loop._sleep = stalling_sleep
    cycle, calls = work(ft, lambda k: 1_000)
    rec = loop.run(cycle)
    assert rec.lateness_ns[2] == 2_300_000
    assert rec.overruns == 1 and rec.skipped_cycles == 2
    assert [k for k, _, _ in calls] == [0, 1, 2, 5, 6, 7, 8, 9]


def test_overrun_at_the_end_does_not_skip_past_n_cycles():
    ft = FakeTime()
    loop = make_loop(ft, 10)
    cycle, calls = work(ft, lambda k: 5_500_000 if k == 7 else 1_000)
    rec = loop.run(cycle, n_cycles=10)
    assert rec.overruns == 1
    assert rec.skipped_cycles == 2  # slots 8 and 9; the run ends at slot 10
    assert rec.deadlines == 10


def test_precise_mode_sleeps_to_margin_then_spins_to_deadline():
    ft = FakeTime(oversleep_ns=20_000, read_step_ns=1_000)
    loop = make_loop(ft, 20, mode="precise", margin_s=100e-6)
    cycle, calls = work(ft, lambda k: 200_000)
    rec = loop.run(cycle)
    for k, (at_ns, req_ns) in enumerate(ft.sleeps):
        assert at_ns + req_ns == rec.t0_ns + k * PERIOD_NS - 100_000
    # The 20 us oversleep is absorbed by the 100 us margin: the spin ends within one clock step.
    assert rec.lateness_ns.min() >= 0
    assert rec.lateness_ns.max() < 1_000 + 1
    for _k, deadline, entered in calls:
        assert deadline <= entered < deadline + 2_000


def test_precise_mode_oversleep_beyond_margin_is_recorded():
    ft = FakeTime(oversleep_ns=150_000, read_step_ns=0)
    loop = make_loop(ft, 5, mode="precise", margin_s=100e-6)
    cycle, _ = work(ft, lambda k: 1_000)
    rec = loop.run(cycle)
    np.testing.assert_array_equal(rec.lateness_ns, np.full(5, 50_000))


def test_cycle_fn_false_and_stop_flag_stop_the_loop():
    ft = FakeTime()
    loop = make_loop(ft, 100)
    rec = loop.run(lambda k, d: (ft.__setattr__("now", ft.now + 1_000), k < 4)[1])
    assert rec.cycles == 5 and rec.stopped_by == "cycle_fn"

    ev = threading.Event()

    def cycle(k, d):
        ft.now += 1_000
        if k == 6:
            ev.set()
        return True

    rec = loop.run(cycle, stop_flag=ev)
    assert rec.cycles == 7 and rec.stopped_by == "stop_flag"
    rec = loop.run(cycle, n_cycles=3, stop_flag=lambda: False)
    assert rec.cycles == 3 and rec.stopped_by == "n_cycles"


def test_records_are_independent_snapshots():
    ft = FakeTime(oversleep_ns=5)
    loop = make_loop(ft, 10)
    first = loop.run(lambda k, d: True)
    ft.oversleep_ns = 9
    second = loop.run(lambda k, d: True)
    assert set(first.lateness_ns.tolist()) == {5}
    assert set(second.lateness_ns.tolist()) == {9}


def test_explicit_t0_and_arguments_validated():
    ft = FakeTime()
    loop = make_loop(ft, 4)
    t0 = ft.now + 10 * PERIOD_NS
    rec = loop.run(lambda k, d: True, t0_ns=t0)
    assert rec.t0_ns == t0
    with pytest.raises(ValueError, match="n_cycles"):
        loop.run(lambda k, d: True, n_cycles=5)
    with pytest.raises(ValueError, match="mode"):
        FixedRateLoop(1e-3, 10, mode="busy")
    with pytest.raises(ValueError, match="precise_margin_s"):
        FixedRateLoop(1e-3, 10, mode="precise", precise_margin_s=2e-3)
    with pytest.raises(ValueError, match="period_s"):
        FixedRateLoop(0.0, 10)


@pytest.mark.parametrize("mode", ["sleep", "precise"])
def test_real_clock_smoke_200_cycles_at_1khz(mode):
    """Behaviour only (the shared VM stalls 5-80 ms now and then): no tail-latency assertions."""
    loop = FixedRateLoop(1e-3, 200, mode=mode)
    seen = []
    start = time.monotonic()
    rec = loop.run(lambda k, d: seen.append(k) is None)
    elapsed = time.monotonic() - start
    # Absolute deadlines: slot 199 cannot run before t0 + 199 ms (t0 is one period after the call).
    assert elapsed >= 0.199
    assert elapsed < 10.0  # bounded even with several VM stalls
    assert rec.deadlines == 200
    assert rec.cycles + rec.skipped_cycles == 200
    assert rec.cycles == len(seen) >= 1
    assert seen == sorted(set(seen)) and seen[0] == 0
    # clock_nanosleep(TIMER_ABSTIME) and the spin never wake before the deadline.
    assert rec.lateness_ns.min() >= 0
    assert (rec.execution_ns >= 0).all()
    assert len(rec.actual_period_ns) == rec.cycles - 1
    assert 0 < rec.cpu_fraction <= 2.5


def _slack_ns() -> int:
    with open("/proc/self/timerslack_ns") as f:  # the main thread's, which runs the test
        return int(f.read())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timer slack is Linux's prctl")
def test_the_loop_thread_sleeps_with_the_least_timer_slack_and_gets_its_own_back():
    """A SCHED_OTHER thread's default slack (50 us) is added to each of its sleeps' wake-ups: the loop runs with
    1 ns (ecu.rt.timer_slack) and leaves the thread's slack as it found it."""
    before = set_timer_slack(37_000)
    ft = FakeTime()
    seen = []
    rec = make_loop(ft, 3).run(lambda k, d: seen.append(_slack_ns()) is None)
    assert seen == [LOOP_TIMER_SLACK_NS] * 3 and rec.timer_slack_ns == LOOP_TIMER_SLACK_NS
    assert rec.counts()["timer_slack_ns"] == LOOP_TIMER_SLACK_NS
    assert _slack_ns() == 37_000
    set_timer_slack(before if before is not None else 50_000)
