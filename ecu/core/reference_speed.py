"""The vehicle reference speed from four wheel speeds and the longitudinal accelerometer.  Pure: numbers in,
numbers out; one :meth:`ReferenceSpeed.update` per control period.

No ABS ECU is told the car's speed.  The estimate here combines the rules production units use:

* **Wheel speeds, corrected per tyre.**  ``v_i = w_i r scale_i``.  The radius scale of each wheel is learned while
  the car rolls unbraked and straight (pedal below ``pedal_idle_bar``, ``|a_y|`` below ``straight_lat_accel_mps2``,
  above ``learn_min_speed_mps``, the wheels within ``wheels_agree_frac`` of their median): ``scale_i`` follows
  ``median(w r) / (w_i r)`` with time constant ``radius_learn_tau_s``, within ``+-radius_scale_max_frac``.  The
  median, not the mean, is the yardstick: one tyre 3 % large is learned as 3 % on that wheel and 0 on the others.
* **Spikes.**  A wheel whose reading moves more than ``wheel_step_max_mps`` in one period (no tyre spins up or
  locks that fast) is ignored for that period; after 5 such periods in a row its new level is believed.
* **Unbraked rolling: a speed/offset observer.**  ``v' = (a_x - b) + k1 (z - v)``, ``b' = -k2 (z - v)`` with ``z``
  the median of the corrected wheel speeds (at least two within ``wheels_agree_frac`` of it; the median, so that
  one tyre whose radius is still being learnt does not move ``z`` and fake an acceleration) and ``k1 = 2 omega``,
  ``k2 = omega^2`` (critically damped, ``omega = observer_bandwidth_radps``): the steady-state Kalman filter of a
  random-walk offset.  ``b`` converges to the
  accelerometer's offset (the car's drag deceleration is in both ``a_x`` and ``z``, so it does not bias ``b``).
  ``b`` is learned only here: while braking the wheels slip and are no measure of the speed.
* **Braking: integrated deceleration, lifted by the fastest plausible wheel.**  ``v' = a_x - b``.  A braked wheel
  cannot run faster than the car, so a wheel above the estimate lifts it (gain ``up_gain_per_s``); a wheel more than
  ``implausible_frac`` (+ ``implausible_abs_mps``) above it is a spike or a fault until it has stayed there for
  ``implausible_accept_s``.  A wheel below the estimate never pulls it down: a braked wheel slips (3 % in a
  mild 0.5 g stop), so it is no measure.  This is the classic slew-limited reference from the fastest wheel, with
  the accelerometer as the slope.
* **No inertial sensor.**  The slope is the reference's own deceleration, frozen while every wheel slips (the
  deceleration estimated while the fastest wheel still rolled stably), within [-1.2 g, 0], and corrected at every
  re-anchoring by what the anchor moved the estimate over the time since the last one (the slope between two
  reference points, as classic ABS units extrapolate between wheel-speed maxima); while no wheel is in
  ABS and the fastest wheel is within ``stable_slip`` below the estimate (mild braking, linear tyre range) the
  estimate is also pulled down towards it (``down_gain_per_s``).
* **Re-anchoring on long stops.**  While the wheels are braked nothing observes the speed; the possible drift grows at
  ``accel_drift_mps2`` (residual offset) or ``wheel_drift_mps2`` (wheels only).  When it reaches
  ``anchor_drift_frac`` of the speed (above ``anchor_min_speed_mps``), one rear wheel (alternating RL/RR) is briefly
  under-braked: :attr:`anchor_wheel` names it and the four-channel logic scales its pressure by
  ``anchor_pressure_frac``.  After ``anchor_min_s`` and once its spin-up has ended (over the last
  ``anchor_settle_window_s`` it closed its gap to the estimate at less than ``anchor_settle_accel_mps2``), the
  free-rolling wheel sets the estimate (gain ``anchor_gain_per_s`` for 10 periods).  A wheel not settled after
  ``anchor_max_s`` is still below the car's speed: a free wheel on the linear part of its tyre curve closes its slip
  exponentially, so the closings of the last two settle windows (ratio q, at most 0.8) give the rest of the gap,
  ``closing q / (1 - q)``, and the estimate takes that correction if it is within the drift bound (the estimate
  cannot be off by more); otherwise (a wheel still coming off the curve's flat top, noise) the wheel only lifts the
  estimate.  The drift bound then restarts.
  The cost is that wheel's braking force for at most ``anchor_max_s`` per anchor (measured on the shipped
  scenarios: 0.1 m on a 93 m dry stop, ~1 m on a 220 m ice stop, which it takes from 1.5 % to 0.3 % worst error).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from ecu.config4w import FourChannelConfig

try:  # the compiled update (setup.py builds it where a C compiler is found; reference_kernel.c)
    from ecu.core._native import reference_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # run the Python reference (A/B runs, bisecting a difference)
    _kernel = None  # type: ignore[assignment]

#: Which update the reference speed runs: "compiled" (reference_kernel.c) or "python" (PyReferenceSpeed).
KERNEL = "compiled" if _kernel is not None else "python"

_SPIKE_RESYNC = 5
_ANCHOR_MEASURE_CYCLES = 10
#: highest ratio of two successive closings read as an exponential decay: a time constant of at most 4.5 spans
#: (0.22 s for the 50 ms window; a free wheel on ice at 15 m/s: ~0.12 s), the rest of the gap at most 4 closings
_ANCHOR_DECAY_MAX = 0.8
_DECEL_MAX_MPS2 = 1.2 * 9.81


def _median_in_place(t: list[float], n: int) -> float:
    """Median of ``t[:n]`` (mean of the middle two of an even count; 0.0 for none), sorting ``t[:n]`` in place:
    an insertion sort of at most 4 values, no allocation."""
    for i in range(1, n):
        x = t[i]
        j = i - 1
        while j >= 0 and t[j] > x:
            t[j + 1] = t[j]
            j -= 1
        t[j + 1] = x
    if n == 0:
        return 0.0
    return t[n // 2] if n % 2 else 0.5 * (t[n // 2 - 1] + t[n // 2])


class PyReferenceSpeed:
    """Reference speed, reference acceleration, accelerometer offset and tyre-radius scales of one car.

    The reference: the compiled one (``ReferenceSpeed`` where ``KERNEL == "compiled"``) runs the same operations
    in C, bit-identical (tests/test_reference_kernel.py)."""

    def __init__(self, config: FourChannelConfig) -> None:
        c = config.reference
        self._dt = config.period_s
        self._r = config.car.wheel_radius_m
        w = c.observer_bandwidth_radps
        self._k1 = 2.0 * w
        self._k2 = w * w
        self._b_max = c.offset_max_mps2
        self._agree = c.wheels_agree_frac
        self._lat_max = c.straight_lat_accel_mps2
        self._learn_v = c.learn_min_speed_mps
        self._radius_k = self._dt / c.radius_learn_tau_s
        self._scale_lo = 1.0 - c.radius_scale_max_frac
        self._scale_hi = 1.0 + c.radius_scale_max_frac
        self._k_up = c.up_gain_per_s * self._dt
        self._k_down = c.down_gain_per_s * self._dt
        self._stable = c.stable_slip
        self._impl_frac = c.implausible_frac
        self._impl_abs = c.implausible_abs_mps
        self._impl_n = max(1, int(round(c.implausible_accept_s / self._dt)))
        self._step_max = c.wheel_step_max_mps
        self._drift_accel = c.accel_drift_mps2
        self._drift_wheel = c.wheel_drift_mps2
        self._anchor_frac = c.anchor_drift_frac
        self._anchor_v = c.anchor_min_speed_mps
        self._anchor_min_n = max(1, int(round(c.anchor_min_s / self._dt)))
        self._anchor_max_n = max(self._anchor_min_n + 1, int(round(c.anchor_max_s / self._dt)))
        self._k_anchor = min(1.0, c.anchor_gain_per_s * self._dt)
        self._gap_ring = [0.0] * max(2, int(round(c.anchor_settle_window_s / self._dt)))
        self._close_ring = [0.0] * len(self._gap_ring)  # the gap's closing over each span, one span ago
        self._settle_mps = c.anchor_settle_accel_mps2 * c.anchor_settle_window_s
        self._a_beta = min(1.0, self._dt / c.accel_filter_tau_s)
        self._wa_beta = min(1.0, self._dt / config.wheel_accel_tau_s)
        self.wheel_speed_mps = [0.0] * 4  # corrected (radius-scaled) wheel speeds of this period
        self.radius_scale = [1.0] * 4
        self.spike = [False] * 4  # reading ignored this period (step too large)
        self._prev = [0.0] * 4
        self._spike_run = [0] * 4
        self._above_run = [0] * 4
        self._prev_v = [0.0] * 4
        self._skipped = [0] * 4  # periods since _prev / _prev_v were taken, beyond the one that just ended
        self._wheel_accel = [0.0] * 4
        self._tmp = [0.0] * 4
        self.reset()

    def reset(self) -> None:
        """Power-up: no speed, no offset, nominal radii."""
        self.speed_mps = 0.0
        self.accel_mps2 = 0.0
        self.offset_mps2 = 0.0
        self.learning = False
        self.anchor_wheel = -1
        self.anchors = 0
        self.drift_bound_mps = 0.0
        self._started = False
        self._a_hold = 0.0
        self._anchor_n = 0
        self._anchor_measure = 0
        self._since_anchor = 0
        self._v_before = 0.0
        self._next_anchor = 2
        for i in range(4):
            self.radius_scale[i] = 1.0
            self.wheel_speed_mps[i] = 0.0
            self.spike[i] = False
            self._prev[i] = 0.0
            self._spike_run[i] = 0
            self._above_run[i] = 0
            self._prev_v[i] = 0.0
            self._skipped[i] = 0
            self._wheel_accel[i] = 0.0

    @property
    def wheel_accel_mps2(self) -> list[float]:
        """Filtered circumferential acceleration of each corrected wheel speed (m/s^2)."""
        return self._wheel_accel

    def update(self, wheel_speed_radps: Sequence[float], wheel_ok: Sequence[bool], accel_x_mps2: float,
               accel_y_mps2: float, inertial_ok: bool, braking: bool, abs_any: bool) -> float:
        """One period; returns the reference speed (m/s).  ``wheel_ok[i]`` False: that sensor is not used."""
        dt = self._dt
        r = self._r
        v_wheel = self.wheel_speed_mps
        scale = self.radius_scale
        spike = self.spike
        # 1. corrected wheel speeds, spikes rejected
        n_ok = 0
        spike_run, prev, prev_v, wacc = self._spike_run, self._prev, self._prev_v, self._wheel_accel
        started, step_max, wa_beta, skipped = self._started, self._step_max, self._wa_beta, self._skipped
        for i in range(4):
            spike[i] = False
            if not wheel_ok[i]:
                spike_run[i] = 0
                skipped[i] += 1
                continue
            raw = wheel_speed_radps[i] * r
            # the last sample taken is n periods old (a wheel back after missing samples): the step it may have
            # made and its acceleration span n periods
            n = skipped[i] + 1
            if started and abs(raw - prev[i]) > step_max * n and spike_run[i] < _SPIKE_RESYNC:
                spike_run[i] += 1
                spike[i] = True
                skipped[i] = n
                continue
            spike_run[i] = 0
            prev[i] = raw
            vi = raw * scale[i]
            if started:
                acc = (vi - prev_v[i]) / (dt * n)
                wacc[i] += wa_beta * (acc - wacc[i])
            skipped[i] = 0
            prev_v[i] = vi
            v_wheel[i] = vi
            n_ok += 1
        if not self._started:
            if n_ok == 0:
                return self.speed_mps
            self._started = True
            self.speed_mps = self._max_ok(wheel_ok)
            return self.speed_mps
        v_old = self.speed_mps
        v = v_old
        a_in = accel_x_mps2 - self.offset_mps2 if inertial_ok else self._a_hold
        # 2. unbraked rolling: observer of speed and offset, radius learning
        self.learning = False
        stable_now = True
        if not braking and not abs_any and n_ok >= 2:
            med = self._median_ok(wheel_ok)
            agree = self._n_agreeing(wheel_ok, med)
            z = med
            if agree >= 2:
                e = z - v
                v += dt * (a_in + self._k1 * e) if inertial_ok else dt * self._k1 * e
                if inertial_ok:
                    b = self.offset_mps2 - dt * self._k2 * e
                    self.offset_mps2 = b if -self._b_max <= b <= self._b_max else (
                        self._b_max if b > 0.0 else -self._b_max)
                if (med > self._learn_v and abs(accel_y_mps2) < self._lat_max and agree == n_ok):
                    self.learning = True
                    self._learn_radius(wheel_speed_radps, wheel_ok)
            else:
                v += dt * a_in
            self.drift_bound_mps = 0.0
            self.anchor_wheel = -1
            self._anchor_n = self._anchor_measure = 0
            self._since_anchor = 0
        else:
            # 3. braking: integrated deceleration, lifted by the fastest plausible wheel
            v += dt * a_in
            z = -1.0
            top = v + (v * self._impl_frac + self._impl_abs)
            above, impl_n = self._above_run, self._impl_n
            for i in range(4):
                if not wheel_ok[i] or spike[i]:
                    continue
                vi = v_wheel[i]
                if vi > top:
                    above[i] += 1
                    if above[i] < impl_n:
                        continue
                elif above[i]:
                    above[i] = 0
                if vi > z:
                    z = vi
            lifted = False
            stable_now = False
            if z >= 0.0:
                y = z - v
                if y > 0.0:
                    v += self._k_up * y
                    lifted = True
                elif not inertial_ok and not abs_any and -y < self._stable * v:
                    # wheels only: the fastest wheel rolls stably (mild braking), the reference follows it down
                    stable_now = True
                    v += self._k_down * y
            if lifted or stable_now:
                self.drift_bound_mps = 0.0
            else:
                self.drift_bound_mps += dt * (self._drift_accel if inertial_ok else self._drift_wheel)
            self._since_anchor = 0 if stable_now else self._since_anchor + 1
            v = self._anchor(v, wheel_ok, inertial_ok)
        if v < 0.0:
            v = 0.0
        self.speed_mps = v
        acc = (v - v_old) / dt
        self.accel_mps2 += self._a_beta * (acc - self.accel_mps2)
        if stable_now:
            # the slope of a wheels-only reference: the deceleration while some wheel rolled stably
            a = self.accel_mps2
            self._a_hold = 0.0 if a > 0.0 else (-_DECEL_MAX_MPS2 if a < -_DECEL_MAX_MPS2 else a)
        return v

    def _anchor(self, v: float, wheel_ok: Sequence[bool], inertial_ok: bool) -> float:
        """The re-anchoring state machine (module docstring); returns the corrected estimate."""
        w = self.anchor_wheel
        if w < 0:
            if v > self._anchor_v and self.drift_bound_mps > self._anchor_frac * v:
                cand = self._next_anchor
                if not wheel_ok[cand]:
                    cand = 5 - cand
                if wheel_ok[cand]:
                    self.anchor_wheel = cand
                    self._anchor_n = 0
                    self._anchor_measure = 0
            return v
        if not wheel_ok[w]:
            self.anchor_wheel = -1
            return v
        n = self._anchor_n
        gap = self.wheel_speed_mps[w] - v
        ring = self._gap_ring
        slot = n % len(ring)
        closing = gap - ring[slot]  # how much the wheel caught up with the estimate over the ring's span
        ring[slot] = gap
        before = self._close_ring[slot]  # the closing over the span before
        self._close_ring[slot] = closing
        self._anchor_n = n = n + 1
        if self._anchor_measure == 0:
            settled = n > len(ring) and n >= self._anchor_min_n and closing < self._settle_mps
            if settled:
                self._anchor_measure = 1
                self._v_before = v
            elif n >= self._anchor_max_n:
                # not settled: the wheel is still below the car.  A free wheel on the linear part of the tyre curve
                # closes its slip exponentially (time constant J v / (r^2 dF/dlambda)), so two spans' closings give
                # the rest of the gap: closing q / (1 - q), q their ratio.  Where they do not show that decay (noise,
                # a wheel still on the curve's flat top) the wheel only lifts the estimate.  The correction is never
                # more than the drift the estimate can have had.
                q = closing / before if n > 2 * len(ring) and before > 0.0 and closing > 0.0 else 1.0
                err = gap + closing * q / (1.0 - q) if q <= _ANCHOR_DECAY_MAX else 2.0 * self.drift_bound_mps + 1.0
                if -self.drift_bound_mps <= err <= self.drift_bound_mps:
                    v += err
                elif gap > 0.0:
                    v += gap
                self._end_anchor(w)
            return v
        v += self._k_anchor * (self.wheel_speed_mps[w] - v)
        self._anchor_measure += 1
        if self._anchor_measure > _ANCHOR_MEASURE_CYCLES:
            if not inertial_ok and self._since_anchor > 0:
                # wheels only: what the anchor corrected, over the time since the last one, is the slope's error
                a = self._a_hold + (v - self._v_before) / (self._since_anchor * self._dt)
                self._a_hold = 0.0 if a > 0.0 else (-_DECEL_MAX_MPS2 if a < -_DECEL_MAX_MPS2 else a)
            self._end_anchor(w)
        return v

    def _end_anchor(self, w: int) -> None:
        self.anchor_wheel = -1
        self._since_anchor = 0
        self.anchors += 1
        self.drift_bound_mps = 0.0
        self._next_anchor = 5 - w

    def _max_ok(self, wheel_ok: Sequence[bool]) -> float:
        best = 0.0
        for i in range(4):
            if wheel_ok[i] and self.wheel_speed_mps[i] > best:
                best = self.wheel_speed_mps[i]
        return best

    def _median_ok(self, wheel_ok: Sequence[bool]) -> float:
        """Median of the usable corrected wheel speeds (mean of the middle two of an even count)."""
        t = self._tmp
        n = 0
        for i in range(4):
            if wheel_ok[i] and not self.spike[i]:
                t[n] = self.wheel_speed_mps[i]
                n += 1
        return _median_in_place(t, n)

    def _n_agreeing(self, wheel_ok: Sequence[bool], med: float) -> int:
        tol = self._agree * med + self._impl_abs
        n = 0
        for i in range(4):
            if wheel_ok[i] and not self.spike[i] and abs(self.wheel_speed_mps[i] - med) <= tol:
                n += 1
        return n

    def _learn_radius(self, wheel_speed_radps: Sequence[float], wheel_ok: Sequence[bool]) -> None:
        """scale_i -> median / (w_i r) of the uncorrected speeds, within the tolerance (module docstring)."""
        r = self._r
        t = self._tmp
        n = 0
        for i in range(4):
            if wheel_ok[i]:
                t[n] = wheel_speed_radps[i] * r
                n += 1
        raw_med = _median_in_place(t, n)
        if raw_med <= 0.0:
            return
        for i in range(4):
            if not wheel_ok[i]:
                continue
            raw = wheel_speed_radps[i] * r
            if raw <= 0.0:
                continue
            s = self.radius_scale[i] + self._radius_k * (raw_med / raw - self.radius_scale[i])
            lo, hi = self._scale_lo, self._scale_hi
            self.radius_scale[i] = lo if s < lo else (hi if s > hi else s)


if _kernel is not None:
    class ReferenceSpeed(_kernel.ReferenceSpeedCore, PyReferenceSpeed):
        """:class:`PyReferenceSpeed` whose update is compiled (reference_kernel.c; bit-identical to it)."""
else:  # pragma: no cover - depends on the install
    ReferenceSpeed = PyReferenceSpeed  # type: ignore[misc]
