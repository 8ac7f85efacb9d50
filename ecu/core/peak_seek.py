"""Peak seeking of the front slip targets of the four-channel ABS: extremum seeking on the front axle's force-slip
curve, the force measured by the car's own deceleration.  Pure: numbers in, numbers out;
:class:`ecu.core.four_channel.FourChannelAbs` calls it.

A fixed slip target cannot suit every road: the Magic Formula tyre peaks at slip 0.09 on wet and 0.39 on ice, and
the paper's 0.2 gives 91 % and 93 % of those peaks.  The ECU does not know the road, so the front axle finds its
peak:

* **Seed.**  The search starts where the road's grip says the peak lies: after ``seek_seed_delay_s`` of periods
  with both front wheels in ABS (after a start, a road change or a released pedal) the car's mean deceleration
  over them picks ``seek_seed_low_grip`` (below ``seek_seed_decel_split_mps2``, 0.4 g: snow and ice, whose Magic
  Formula peaks lie at slip 0.31-0.39) or ``seek_seed_high_grip`` (wet and dry, 0.09 and 0.18) as the centre, and
  the gradient search goes on from there.  On high grip the first pressure build also shows a sharp peak: the
  deceleration and the front slip through one low-pass (``seek_seed_filter_s``, the same lag for both), and when
  the filtered deceleration ends the seed ``seek_seed_peak_drop_frac`` below its highest value, the build passed the
  curve's peak at the slip of that highest value, which becomes the centre if it is below the high-grip seed (at
  least ``seek_seed_sharp_min``: the slip loop tracks a lower target with a deficit on a car off its calibration).
  A build that swept the slip from below the high-grip seed to beyond it with the filtered deceleration still
  rising (or within the drop: a flat peak, dry) shows the peak at or beyond the slip of that highest value, which
  becomes the centre, at most ``seek_seed_unpassed_max``; only on the pedal's build (after a road change the rear
  wheels reach the new surface a wheelbase later and move the deceleration with them, not with the front slip).
  Until then the centre is the controller's ``target_slip``.  The
  deceleration measures the grip with no tyre model, brake gain or modulator in it (the front cores' mu-hat needs
  their estimator to have converged, which a slow modulator delays).
* **Dither.**  While a front wheel is in ABS above ``seek_min_speed_mps`` its core's target is the centre target
  ``x (1 +- seek_dither_frac)``, a square wave of ``2 seek_half_period_s`` shared by both front wheels (in phase:
  the axle's force swings with it).
* **Force.**  The longitudinal accelerometer: ``m a_x = sum of the tyre forces`` (less the drag, which moves slowly),
  so the deceleration ``D = -(a_x - offset)`` measures the tyres' force with no brake gain, wheel inertia, pressure
  model or tyre radius in it, and the calibrated mass cancels in the relative gradient below.  The rear wheels do
  not dither (they follow the centre target), so what of ``D`` moves with the dither is the front axle's force.
* **Gradient.**  Per dither half the means of ``D`` and of the front wheels' mean slip; at the end of each period
  the last three halves (low, high, low) give ``dD = D_high - (D_low1 + D_low2) / 2`` and the same ``ds`` of the
  slip: the dither as the instrument, so the slip loop's phase lag does not bias the ratio, and the three-point
  stencil cancels a deceleration that drifts linearly over the 0.3 s (the drag falling with the speed, a slowly
  changing road), which a single period's high-minus-low would read as a gradient.  It counts only when the
  slip moved with the dither (``ds`` at least a quarter of the dither's swing, in its direction), every half had both
  front wheels in ABS for most of it and no axle strategy held either below its core.
* **Resonance.**  A slip swing above ``seek_resonance_ratio`` times the dither's own means the dither excites the
  slip loop (a slow modulator puts its resonance near the dither's frequency): the loop rings with larger pressure
  peaks, which a mu drop can meet and lock the wheels on.  The dither then stops and the targets hold until the
  road changes or the pedal is released.
* **Step.**  The centre moves by ``seek_gain x (dD / ds) / (D_mean x front share)`` (the relative gradient
  d ln F_front / d lambda, the front axle's share of the force taken as its share of the load: the same step on
  any grip and any mass), at most ``seek_step_max`` per period, within ``[seek_slip_min, seek_slip_max /
  (1 + dither)]`` (the dither's top stays at or below ``seek_slip_max``).  Both front wheels share the centre:
  the car's deceleration cannot tell their forces apart.

A rear wheel takes its side's front centre target without a dither: the peak slip is a property of the road, not
of the load, the front wheel reaches a place a wheelbase earlier, and under select-low a rear wheel's slip follows
the other rear wheel's pressure, not its own target.  Below ``seek_min_speed_mps`` the targets freeze, the dither
stops and no target is below the controller's ``target_slip`` (the slip loop's input gain r / (J v) grows as
1 / v and the paper's controller, tuned at its target, rings at a low target on a sharp peak).  On split mu (the
front cores' mu-hat as the yaw-moment delay tells it), without the inertial sensor and while the pedal is
released every target is ``target_slip``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from math import exp

from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig

try:  # the compiled per-period methods (setup.py builds them where a C compiler is found; peak_seek_kernel.c)
    from ecu.core._native import peak_seek_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # run the Python reference (A/B runs, bisecting a difference)
    _kernel = None  # type: ignore[assignment]
#: Which peak seeking runs: "compiled" (peak_seek_kernel.c) or "python" (PyPeakSeek).
KERNEL = "compiled" if _kernel is not None else "python"


class PyPeakSeek:
    """Per-wheel slip targets (module docstring); ``targets[i]`` is wheel i's centre target. The reference of the
    compiled ``PeakSeek`` (peak_seek_kernel.c; bit-identical, tests/test_peak_seek_kernel.py)."""

    def __init__(self, config: FourChannelConfig, controller: ControllerConfig) -> None:
        c = config
        self.enabled = c.peak_seek
        self._nh = max(1, int(round(c.seek_half_period_s / c.period_s)))
        self._n_min = 0.5 * self._nh  # a half counts with samples in most of it
        self._frac = c.seek_dither_frac
        self._gain = c.seek_gain
        self._step = c.seek_step_max
        self._lo, self._hi = c.seek_slip_min, c.seek_slip_max
        self._top = c.seek_slip_max / (1.0 + c.seek_dither_frac)  # the centre's bound: the dither stays below
        self._v_min = c.seek_min_speed_mps
        self._road_change = c.seek_road_change_frac
        self._resonance = c.seek_resonance_ratio
        self.quiet = False  # the dither stopped: it excited the slip loop (until a road change or the pedal's release)
        self._split_ratio = c.split_mu_ratio
        self._split_low = c.split_mu_low_max
        self.target0 = controller.target_slip
        self._seed_n = int(round(c.seek_seed_delay_s / c.period_s))
        self._seed_decel = c.seek_seed_decel_split_mps2
        self._seed_low, self._seed_high = c.seek_seed_low_grip, c.seek_seed_high_grip
        self._k_seed = 1.0 - exp(-c.period_s / c.seek_seed_filter_s)
        self._seed_drop = c.seek_seed_peak_drop_frac
        self._seed_sharp = c.seek_seed_sharp_min
        self._seed_unpassed = c.seek_seed_unpassed_max
        self.seeded = False  # the centre started from the grip measured since the last (re)start
        self._fresh = True  # that (re)start was the pedal's application, not a road change under the stop
        self._entered = 0  # periods recorded since the last (re)start, up to the seed's
        self._seed_d = 0.0  # their sum of the deceleration
        self._seed_df = 0.0  # the deceleration and the front slip through one filter (the same lag)
        self._seed_sf = 0.0
        self._seed_dmax = 0.0  # the filtered deceleration's highest value and the filtered slip then
        self._seed_smax = 0.0
        self._seed_s0 = 0.0  # the front slip when the seed's periods began
        self.targets = [self.target0] * 4
        self.on = False  # seeking this period (braking, the inertial sensor alive, not split mu)
        self.high = True  # the dither's half
        self._phase = 0
        self._n = 0.0  # this half: samples, sum of slip, sum of deceleration, sum of the front share
        self._s = 0.0
        self._d = 0.0
        self._share = 0.0
        # the last three halves, oldest first: valid (1.0 / 0.0), mean slip, mean deceleration, mean front share
        self._halves = [0.0] * 12

    def reset(self) -> None:
        for i in range(4):
            self.targets[i] = self.target0
        self._clear()
        self.on = False
        self._unseed()

    def begin(self, cycle: int, braking: bool, front_active: bool, mu_hat: Sequence[float],
              inertial_ok: bool = True) -> None:
        """Start of a period: the dither's half, and whether the road and the sensors allow seeking."""
        m0, m1 = mu_hat[0], mu_hat[1]
        split = front_active and ((m0 >= self._split_ratio * m1 and m1 <= self._split_low)
                                  or (m1 >= self._split_ratio * m0 and m0 <= self._split_low))
        on = braking and inertial_ok and not split
        if not on:
            for i in range(4):
                self.targets[i] = self.target0
            if self.on:
                self._clear()
            self._unseed()
        self.on = on
        self._phase = cycle % (2 * self._nh)
        self.high = self._phase < self._nh

    def target(self, i: int, active: bool, v_ref: float) -> float:
        """The core's slip target of wheel ``i`` this period."""
        if not self.on:
            return self.target0
        if i >= 2:
            self.targets[i] = self.targets[i - 2]
        lam = self.targets[i]
        if v_ref < self._v_min:
            return lam if lam > self.target0 else self.target0
        if active and i < 2 and not self.quiet:
            lam = lam * (1.0 + self._frac) if self.high else lam * (1.0 - self._frac)
            if lam > self._hi:
                lam = self._hi
        return lam

    def record(self, slip_front: float, decel_mps2: float, front_share: float, v_ref: float) -> None:
        """A period with both front wheels in ABS, neither held by an axle strategy: their mean slip, the car's
        deceleration (offset removed) and the front axle's share of the load."""
        if v_ref < self._v_min:
            return
        if not self.seeded:
            self._entered += 1
            self._seed_d += decel_mps2
            if self._entered == 1:
                self._seed_df = decel_mps2
                self._seed_sf = slip_front
                self._seed_s0 = slip_front
            else:
                self._seed_df += self._k_seed * (decel_mps2 - self._seed_df)
                self._seed_sf += self._k_seed * (slip_front - self._seed_sf)
            if self._seed_df > self._seed_dmax:
                self._seed_dmax = self._seed_df
                self._seed_smax = self._seed_sf
            if self._entered >= self._seed_n:
                # the grip the car's deceleration shows picks the start of the search: a low-grip road's peak lies
                # at a high slip (snow, ice), a high-grip road's at a low one (dry, wet); the search then starts
                # afresh from there
                if self._seed_d / self._entered < self._seed_decel:
                    lam = self._seed_low
                else:
                    lam = self._seed_high
                    if self._seed_df < (1.0 - self._seed_drop) * self._seed_dmax:
                        # the deceleration rose to a maximum and fell again while the slip grew: the first pressure
                        # build passed the peak of the force-slip curve there (a sharp peak, e.g. wet)
                        if self._seed_smax < lam:
                            lam = self._seed_smax if self._seed_smax > self._seed_sharp else self._seed_sharp
                    elif self._fresh and self._seed_smax > lam and self._seed_unpassed > lam and self._seed_s0 < lam:
                        # the build swept the slip from below the seed to beyond it and the deceleration still rose
                        # (or held): the curve's peak lies at or beyond the slip of its highest value (a flat peak,
                        # e.g. dry). Only on the pedal's build: after a road change the rear wheels reach the new
                        # surface a wheelbase later, so the car's deceleration still moves with them, not with the
                        # front slip alone
                        lam = self._seed_smax if self._seed_smax < self._seed_unpassed else self._seed_unpassed
                lam = self._lo if lam < self._lo else (self._top if lam > self._top else lam)
                self.targets[0] = self.targets[1] = lam
                self.seeded = True
                self._clear()
            return
        self._n += 1.0
        self._s += slip_front
        self._d += decel_mps2
        self._share += front_share

    def end(self) -> None:
        """End of a period: at a half's end its means are kept; at a dither period's end the targets step."""
        if not self.on:
            return
        if self._phase == self._nh - 1 or self._phase == 2 * self._nh - 1:
            self._push_half()
            if self._phase == 2 * self._nh - 1:
                self._step_targets()

    def _unseed(self) -> None:
        self.seeded = False
        self._fresh = True
        self._entered = 0
        self._seed_d = 0.0
        self._seed_df = self._seed_sf = self._seed_dmax = self._seed_smax = self._seed_s0 = 0.0

    def _clear(self) -> None:
        self.quiet = False
        self._n = self._s = self._d = self._share = 0.0
        for k in range(12):
            self._halves[k] = 0.0

    def _push_half(self) -> None:
        h = self._halves
        for k in range(8):
            h[k] = h[k + 4]
        n = self._n
        if n >= self._n_min:
            h[8], h[9], h[10], h[11] = 1.0, self._s / n, self._d / n, self._share / n
        else:
            h[8] = 0.0
        self._n = self._s = self._d = self._share = 0.0

    def _step_targets(self) -> None:
        h = self._halves  # low, high, low
        if h[0] == 0.0 or h[4] == 0.0 or h[8] == 0.0:
            return
        d_mean = (h[2] + h[6] + h[10]) * (1.0 / 3.0)
        if abs(h[10] - h[2]) > self._road_change * d_mean:
            # the road changed under the stencil: the deceleration's jump is no gradient, and the peak found is
            # not the new road's; the search restarts from the controller's target
            for i in range(4):
                self.targets[i] = self.target0
            self.quiet = False
            self._unseed()
            self._fresh = False
            return
        ds = h[5] - 0.5 * (h[1] + h[9])
        lam = self.targets[0]
        if ds <= 0.5 * self._frac * lam:  # the slip did not follow the dither (a quarter of its swing 2 frac lam)
            return
        if ds > self._resonance * 2.0 * self._frac * lam:
            # the slip swings several times the dither's swing: the dither excites the slip loop's resonance (a slow
            # modulator), which raises the pressure peaks a mu drop can meet; the dither stops, and the targets
            # hold, at most the controller's target (a ringing loop overshoots a high target into a lock)
            self.quiet = True
            return
        load = d_mean * (h[3] + h[7] + h[11]) * (1.0 / 3.0)
        if load <= 0.1:  # ~0.01 g on the front axle: no force to measure a gradient of
            return
        step = self._gain * (h[6] - 0.5 * (h[2] + h[10])) / ds / load
        if step > self._step:
            step = self._step
        elif step < -self._step:
            step = -self._step
        lam += step
        lam = self._lo if lam < self._lo else (self._top if lam > self._top else lam)
        self.targets[0] = self.targets[1] = lam


if _kernel is not None:
    class PeakSeek(_kernel.PeakSeekCore, PyPeakSeek):
        """:class:`PyPeakSeek` whose per-period methods are compiled (peak_seek_kernel.c; bit-identical to them)."""
else:  # pragma: no cover - depends on the install
    PeakSeek = PyPeakSeek  # type: ignore[misc]
