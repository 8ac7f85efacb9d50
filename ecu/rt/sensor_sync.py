"""The ECU cycle synchronised to the sensor frame: phase-locked, frame-triggered, with a deadline of its own.

Why: two free-running 1 kHz loops (the sensor's and the ECU's) sit at an arbitrary phase to each other; when
the sensor frame lands near the ECU's wake-up the wake jitter reorders them, and one ECU cycle sees two frames
(the older one is never answered) and the next none. A real ECU on a time-triggered bus avoids that by
synchronising its schedule to the bus (FlexRay / AUTOSAR time synchronisation: the node measures how far the
frames it expects arrive from where its schedule put them and corrects its own phase by a bounded amount per
cycle), or by letting the frame's arrival release the task (an OSEK/AUTOSAR COM "reception indication"
activating the runnable), with a timeout so a lost frame still gives a cycle. This loop does both:

* Cycle k has a nominal point ``nominal_k = t0 + k * period + offset`` where the sensor frame is expected.
* The **receive window** opens ``window_open_periods`` before it (earlier frames wait in the socket: a
  babbling or bursting sensor cannot drive the ECU faster than its own rate) and closes at the ECU's **own
  deadline** ``deadline_periods`` after it.
* Inside the window the loop waits on the bus (``wait_fn``, a blocking receive, no polling): the first accepted
  sensor frame **releases** the cycle at once (the answer leaves one ECU cycle after the frame, whatever the
  phase); if none comes by the deadline the cycle runs there anyway, on time, without a sample (the sensor
  supervision counts it; after ``sensor_timeout_cycles`` of them the fail-safe path runs). The controller's
  dt is the sensor period either way (it counts samples by their alive counter, never wall time).
* **Acquisition**: the first frame that releases a cycle sets ``offset`` so that the next nominal point is where
  that frame's phase puts it (its phase error, taken to the nearest whole period): the schedule starts locked.
* **Phase lock**: per released cycle after it the phase error ``arrival - nominal_k`` (arrival = the frame's bus
  timestamp) moves ``offset`` by ``gain * error``, clamped to ``max_correction_periods`` per cycle, so the
  window stays centred on the sensor's phase and a wake-up jitter of up to the window's half-widths can never
  put two frames in one cycle. No correction on a timed-out cycle (nothing was measured).

Overrun policy as ``FixedRateLoop``: a cycle that ends after the *next* cycle's deadline skips the deadlines in
the past (counted) and resumes at the first future one; a cycle that ends inside the next window only shortens
that window's wait. Nothing is hidden: every cycle records when it was released, when it woke, whether a frame
released it, and the phase error it measured.

Recorded per cycle (preallocated int64 arrays, ``LoopRecord`` plus ``sync``):
wake lateness = wake - release time (release = the frame's bus timestamp, or the window's opening if the frame
was already waiting, or the deadline on a timeout: the ECU's reaction time, cyclictest's quantity for a
frame-triggered task); deadline lateness = wake - the cycle's own deadline (a *miss* is a wake later than the
threshold after it, or a skipped deadline); execution; actual period; deadline slot; phase error
(``PHASE_NONE`` on a timeout).
"""

from __future__ import annotations

import dataclasses
import time
from array import array
from collections.abc import Callable
from typing import Any

import numpy as np

from ecu.rt.fixed_rate_loop import LoopRecord
from ecu.rt.timer_slack import hold_loop_timer_slack
from ecu.typed_config import param

__all__ = ["SyncConfig", "SensorSyncedLoop", "PHASE_NONE", "SYNC_MODES"]

SYNC_MODES = ("sensor", "free")
PHASE_NONE = -(2 ** 62)  # "no frame released this cycle" in the phase-error record

#: wait_fn(deadline_ns) -> the arrival time (ns, on the loop's clock) of the sensor frame that releases the
#: cycle, or a negative number when the deadline passed without one. It must hand every frame it receives to
#: the application and return no later than the deadline.
WaitFn = Callable[[int], int]
CycleFn = Callable[[int, int], bool]


@dataclasses.dataclass(frozen=True)
class SyncConfig:
    """How the ECU's real-time cycle follows the sensor (``[schedule]`` in the ECU's config file).

    ``mode``: "sensor" (phase-locked and frame-triggered, this module) or "free" (a free-running fixed-rate loop,
    ``ecu.rt.fixed_rate_loop``: two free loops leave frames unanswered, kept for comparison).
    Window and correction are in control periods, so they hold at any rate.
    """

    mode: str = param("sensor", source="requirement: every sensor frame answered; measured: a free loop left 9.2 % unanswered")
    window_open_periods: float = param(
        0.5, gt=0.0, lt=1.0, unit="periods",
        source="half a period before the expected frame: a frame up to P/2 early still releases its own cycle, "
               "one earlier than that waits (the ECU never runs faster than the sensor)")
    deadline_periods: float = param(
        0.3, ge=0.0, lt=1.0, unit="periods",
        source="the ECU's own deadline 0.3 P after the expected frame: a late frame (wake-up jitter p99 ~0.2 ms "
               "at 1 kHz on this VM) still releases its cycle, and 0.2 P is left for the cycle before the next "
               "window opens")
    gain: float = param(0.125, gt=0.0, le=1.0,
                        source="first-order phase lock, time constant ~8 cycles: filters the wake-up jitter "
                               "(FlexRay applies its offset correction gradually, bounded per cycle)")
    max_correction_periods: float = param(
        0.02, gt=0.0, le=0.5, unit="periods",
        source="bounded correction per cycle (FlexRay pOffsetCorrectionOut): 20 us at 1 kHz, so one stalled "
               "frame cannot throw the schedule; a full half-period phase error is absorbed in 25 cycles")

    def __post_init__(self) -> None:
        if self.mode not in SYNC_MODES:
            raise ValueError(f"mode: one of {SYNC_MODES} (got {self.mode!r})")
        if self.window_open_periods + self.deadline_periods >= 1.0:
            raise ValueError("deadline_periods: window_open_periods + deadline_periods < 1, else two windows "
                             "overlap and one cycle could take the next period's frame")


def _zeros_q(n: int) -> array[int]:
    return array("q", bytes(8 * n))


class SensorSyncedLoop:
    """Run ``cycle_fn`` once per sensor period, released by the sensor frame (see the module docstring).

    Args:
        period_s: the sensor's (and the ECU's) period, s.
        max_cycles: capacity of the preallocated record (deadline slots).
        config: window, deadline, gain, bounded correction (``SyncConfig``).
        mode: "sleep" or "precise" (as ``FixedRateLoop``: precise spins the last ``precise_margin_s`` before a
            deadline, so a timed-out cycle starts on time to the microsecond).
        clock_ns, sleep_fn: injectable for tests.
    """

    def __init__(self, period_s: float, max_cycles: int, config: SyncConfig | None = None, mode: str = "sleep",
                 precise_margin_s: float = 100e-6, clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep_fn: Callable[[float], None] = time.sleep) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0 s, got {period_s!r}")
        if int(max_cycles) != max_cycles or max_cycles < 1:
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles!r}")
        if mode not in ("sleep", "precise"):
            raise ValueError(f"mode must be 'sleep' or 'precise', got {mode!r}")
        self.config = config or SyncConfig()
        self.period_ns = round(period_s * 1e9)
        self.max_cycles = int(max_cycles)
        self.mode = mode
        self.precise_margin_ns = round(precise_margin_s * 1e9) if mode == "precise" else 0
        self.window_open_ns = round(self.config.window_open_periods * self.period_ns)
        self.deadline_ns = round(self.config.deadline_periods * self.period_ns)
        self.max_step_ns = max(1, round(self.config.max_correction_periods * self.period_ns))
        self._clock_ns = clock_ns
        self._sleep = sleep_fn
        n = self.max_cycles
        self._lateness, self._execution, self._period = _zeros_q(n), _zeros_q(n), _zeros_q(n)
        self._index, self._phase, self._dlate = _zeros_q(n), _zeros_q(n), _zeros_q(n)

    @property
    def period_s(self) -> float:
        return self.period_ns / 1e9

    def _sleep_until(self, target_ns: int) -> None:
        remaining = target_ns - self._clock_ns()
        if remaining > 0:
            self._sleep(remaining / 1e9)

    def run(self, wait_fn: WaitFn, cycle_fn: CycleFn, n_cycles: int | None = None, stop_flag: Any = None,
            t0_ns: int | None = None) -> LoopRecord:
        """Run up to ``n_cycles`` deadline slots; ``cycle_fn(k, release_ns)`` returns False to stop.

        ``t0_ns``: the first nominal point (default one period from now); the phase lock moves it.
        """
        if n_cycles is None:
            n_cycles = self.max_cycles
        if int(n_cycles) != n_cycles or not 0 <= n_cycles <= self.max_cycles:
            raise ValueError(f"n_cycles must be an integer in [0, max_cycles={self.max_cycles}], got {n_cycles!r}")
        stop_check = getattr(stop_flag, "is_set", stop_flag)
        clock, sleep_until = self._clock_ns, self._sleep_until
        period, w_open, w_close = self.period_ns, self.window_open_ns, self.deadline_ns
        max_step, gain, margin = self.max_step_ns, self.config.gain, self.precise_margin_ns
        lateness_a, execution_a, period_a = self._lateness, self._execution, self._period
        index_a, phase_a, dlate_a = self._index, self._phase, self._dlate

        release_slack = hold_loop_timer_slack()  # for its sleeps and its bus waits
        wall_start, cpu_start = time.monotonic_ns(), time.process_time_ns()
        t0 = clock() + period if t0_ns is None else int(t0_ns)
        offset = 0
        k = i = overruns = skipped = released = timeouts = early = 0
        max_abs_corr = 0
        acquired = False
        acquisition = 0
        prev_wake = 0
        stopped_by = "n_cycles"
        while k < n_cycles:
            nominal = t0 + k * period + offset
            opens = nominal - w_open
            deadline = nominal + w_close
            sleep_until(opens)
            arrival = wait_fn(deadline - margin if margin else deadline)
            if arrival < 0 and margin:  # precise: spin the last margin (a late frame still releases the cycle)
                while clock() < deadline:
                    arrival = wait_fn(0)
                    if arrival >= 0:
                        break
            wake = clock()
            if arrival < 0:
                release = deadline
            elif arrival < opens:
                release = opens  # it was waiting when the window opened: released at the opening
            else:
                release = arrival if arrival <= wake else wake
            keep_going = cycle_fn(k, release)
            end = clock()
            # The loop's own bookkeeping (counts, the phase lock) once the cycle has sent its command: none of it
            # is on the way from the release to the command, and the next window is computed from it below.
            if arrival >= 0:
                released += 1
                if arrival < opens:
                    early += 1
                err = arrival - nominal
                if acquired:
                    corr = int(gain * err)
                    if corr > max_step:
                        corr = max_step
                    elif corr < -max_step:
                        corr = -max_step
                    offset += corr
                    if abs(corr) > max_abs_corr:
                        max_abs_corr = abs(corr)
                else:
                    # Acquisition: the first frame sets the schedule's phase outright, as a FlexRay node's startup
                    # or an AUTOSAR time base's first synchronisation sets its time: the next nominal point one
                    # period after this frame (whole periods later if that cycle's deadline has already passed: a
                    # frame that waited in the socket since before the loop ran); the bounded correction then
                    # tracks a locked phase. Bounded from the start, an arbitrary phase took up to 25 cycles to
                    # pull in, and a frame near the window's edge meanwhile could put two frames in one cycle.
                    acquisition = err
                    behind = end - (t0 + (k + 1) * period + offset + err + w_close)
                    if behind > 0:
                        acquisition += (behind // period + 1) * period
                    offset += acquisition
                    acquired = True
                phase_a[i] = err
            else:
                timeouts += 1
                phase_a[i] = PHASE_NONE
            lateness_a[i] = wake - release
            dlate_a[i] = wake - deadline
            execution_a[i] = end - wake
            period_a[i] = wake - prev_wake if i else 0
            index_a[i] = k
            prev_wake = wake
            i += 1
            k += 1
            if not keep_going:
                stopped_by = "cycle_fn"
                break
            if stop_check is not None and stop_check():
                stopped_by = "stop_flag"
                break
            if end > t0 + k * period + offset + w_close:
                # Past the next cycle's own deadline: skip what is in the past, never burst to catch up.
                overruns += 1
                k_next = (end - t0 - offset - w_close) // period + 1
                if k_next > n_cycles:
                    k_next = n_cycles
                skipped += k_next - k
                k = k_next

        cpu_ns, wall_ns = time.process_time_ns() - cpu_start, time.monotonic_ns() - wall_start
        slack_ns = release_slack()
        phase = np.frombuffer(phase_a, dtype=np.int64)[:i]
        measured = phase[phase != PHASE_NONE]
        tail = measured[len(measured) // 2:]  # after lock-in
        # the cycles at the own deadline between the first and the last frame-released one: the frames the sensor
        # stream missed, without the start-up before its first frame and the run-down after its last
        rel = np.flatnonzero(phase != PHASE_NONE)
        in_stream = int(rel[-1] - rel[0] + 1 - rel.size) if rel.size else 0
        sync = {"mode": "sensor", "config": dataclasses.asdict(self.config),
                "window_open_ns": w_open, "deadline_after_nominal_ns": w_close, "max_correction_ns": max_step,
                "released_by_frame": released, "timed_out": timeouts, "timed_out_in_stream": in_stream,
                "frame_waiting_at_open": early,
                "final_offset_ns": offset, "acquisition_ns": acquisition, "max_correction_applied_ns": max_abs_corr,
                "phase_error_second_half_p50_ns": int(np.median(tail)) if tail.size else None,
                "phase_error_second_half_max_abs_ns": int(np.max(np.abs(tail))) if tail.size else None}
        return LoopRecord(
            nominal_period_ns=period, mode=self.mode, precise_margin_ns=margin, cycles=i, deadlines=i + skipped,
            overruns=overruns, skipped_cycles=skipped, stopped_by=stopped_by, t0_ns=t0, wall_ns=wall_ns,
            cpu_ns=cpu_ns, _lateness=lateness_a[:i], _execution=execution_a[:i], _period=period_a[:i],
            _index=index_a[:i], _phase=phase_a[:i], sync=sync,
            _deadline_late=dlate_a[:i], timer_slack_ns=slack_ns)
