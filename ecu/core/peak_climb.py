"""Peak mode beyond the bank's peak slips: a bounded climb of the slip target on the shape with the latest peak.

The bank's shapes peak at fixed slips (the latest, ice, at 0.39), so a tyre whose curve peaks later (a
flat-topped or a late-peak curve) would be braked at that shape's peak.  When a switch picks the bank's
latest-peaking shape, the data decide whether the road's curve keeps rising beyond it:

* **A.**  At one slip theta_LS g_s(lambda) is the friction measured, whatever the shape s (every shape fits a
  constant-slip window, with theta_s = mu / g_s).  At the stop's first identification point A is the switch's
  own window (clean, at the slip the first target held since the onset) when that slip is below the shape's peak;
  otherwise (a later road change, whose window's slip is in transit) the shape's peak slip once it has held for
  ``peak_climb_settle_s`` after the probe.
* **B.**  The target steps to the shape's peak slip + ``peak_climb_step`` (at most ``peak_slip_max``); after the
  settle time, mu_B likewise.  If mu_B is not above mu_A by ``peak_climb_gain_min`` (relative), the road's peak
  is the bank's: the target returns to the shape's peak, and the climb is over.
* **Fit.**  Otherwise the curve is fitted through the two points: the identified shape stretched along the slip
  axis, g_s(kappa lambda), kappa in [peak / ceiling, 1] (a bank member is kappa = 1).  mu_B / mu_A =
  g_s(kappa lambda_B) / g_s(kappa lambda_A) fixes kappa (bisection: the ratio falls as kappa rises); the fitted
  peak is lambda_peak_s / kappa, within the ceiling, and the target moves there.
* **C.**  After the settle time mu_C is measured; below mu_B, the fit is not confirmed and the target is the
  shape's peak again (the LS estimate moves by up to ~1 % between plateaus on the bank's own ice curve, more with
  a wheel inertia 20 % off its calibration, as much as that curve falls from its peak to B: B alone is no evidence
  against the bank's peak).  The climb is over.  A plateau that finds no clean window within three
  settle times ends it at the shape's peak too.

At each measured plateau theta_hat becomes that plateau's LS estimate (clipped to the projection set), as the LS
reset of :mod:`ecu.core.peak_mode` does: the target moved, not the road, and the grip test of the probes (theta_hat
against its value at the last round) starts from there.

So a climb is at most three moves of the target and no switch; it starts again after a switch or a move of the
grip (:func:`ecu.core.peak_mode.new_probe_round`) and after the fallback ends.  Never in the fallback or during a
probe; at the stop's first identification the step replaces the probe of :func:`ecu.core.peak_mode.start_probe`
on this shape (it excites the data as the probe would).
"""

from __future__ import annotations

from typing import Protocol

from ecu.config import ControllerConfig
from ecu.core.slip_model import mf_shape

# climb stages
IDLE, AT_B, AT_C, DONE = 0, 1, 2, 3
_BISECT_STEPS = 40  # kappa to ~1e-12 of its range
_PLATEAU_WAIT_MAX = 3  # settle times a step may wait for a clean window before the climb gives up


class ClimbState(Protocol):
    """What the climb reads and writes of the controller (``ecu.core.controller.PyAbsController`` is one)."""

    config: ControllerConfig
    _shapes: tuple[tuple[float, float, float], ...]
    _shape_targets: tuple[float, ...]
    _shape_spread2_max: float
    _climb_shape: int
    _climb_settle: int
    _climb_stage: int
    _climb_at: int
    _climb_onset: bool
    _climb_lam: list[float]
    _climb_mu: list[float]
    _probe_left: int
    _probe_theta: float
    _tmin: float
    _tmax: float
    theta_hat: float
    _fallback: bool
    _tick: int
    shape: int
    slip_target: float
    switched_to: int
    ls_trusted: bool
    slip: float


def climb_reset(c: ClimbState) -> None:
    """A new surface or grip, or the end of the fallback: the target is the shape's peak and the climb may start
    again from there."""
    if c._climb_stage != IDLE and not c._fallback and c.shape == c._climb_shape:
        c.slip_target = c._shape_targets[c.shape]
    c._climb_stage = IDLE
    c._climb_at = c._tick


def fitted_peak(shape: tuple[float, float, float], peak: float, lam_a: float, lam_b: float, ratio: float,
                ceiling: float) -> float:
    """Peak slip of the stretched shape g(kappa lambda) through mu_B / mu_A = ``ratio``, within ``ceiling``."""
    b, cc, e = shape
    k_lo = peak / ceiling  # the stretch that puts the peak on the ceiling
    if k_lo >= 1.0:
        return peak
    if mf_shape(k_lo * lam_b, b, cc, e) <= ratio * mf_shape(k_lo * lam_a, b, cc, e):
        return ceiling  # rising at least as steeply as a curve peaking at the ceiling: the ceiling
    lo, hi = k_lo, 1.0  # f(lo) > ratio; at or below f(1) the bisection ends on kappa = 1 (the bank's peak)
    for _ in range(_BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        if mf_shape(mid * lam_b, b, cc, e) > ratio * mf_shape(mid * lam_a, b, cc, e):
            lo = mid
        else:
            hi = mid
    lam = peak / (0.5 * (lo + hi))
    return ceiling if lam > ceiling else lam


def climb(c: ClimbState, theta_ls: float, resid: float) -> None:
    """One period of the climb (module docstring); ``theta_ls``, ``resid``: the shape in force's LS estimate and
    mean square misfit over the window just ended."""
    stage = c._climb_stage
    onset = c._climb_onset
    if c.switched_to:
        c._climb_onset = False
    if stage == DONE or c._fallback or c.shape != c._climb_shape:
        return
    # the first identification of a stop: its window (clean, at the first shape's peak slip since the onset, below
    # this shape's peak) is point A.  A later switch follows a road change, whose window's slip is in transit.
    at_switch = stage == IDLE and c.switched_to != 0 and onset and c.slip < c._shape_targets[c.shape]
    if c._probe_left > 0 or (c.switched_to and not at_switch):
        c._climb_at = c._tick  # a probe or a switch moved the target: the plateau starts again
        return
    if not at_switch and c._tick - c._climb_at < c._climb_settle:
        return
    if not c.ls_trusted or not resid <= c._shape_spread2_max:
        if stage != IDLE and c._tick - c._climb_at > _PLATEAU_WAIT_MAX * c._climb_settle:
            c.slip_target = c._shape_targets[c.shape]  # no clean window at the step: back to the bank's peak
            c._climb_stage = DONE
        return
    cfg = c.config
    b, cc, e = c._shapes[c.shape]
    lam_now = c.slip if at_switch else c.slip_target
    mu = theta_ls * mf_shape(lam_now, b, cc, e)  # the friction measured at the target
    lam, mus = c._climb_lam, c._climb_mu
    c._climb_at = c._tick
    # theta_hat follows the plateau's LS estimate (clipped): the target moved, not the road, so the grip test of
    # the probes (theta_hat against its value at the last round) starts from here
    th = c._tmin if theta_ls < c._tmin else (c._tmax if theta_ls > c._tmax else theta_ls)
    c.theta_hat = th
    c._probe_theta = th
    if stage == IDLE:
        lam_b = c._shape_targets[c.shape] + cfg.peak_climb_step
        if lam_b > cfg.peak_slip_max:
            lam_b = cfg.peak_slip_max
        if lam_b <= lam_now or lam_b <= c._shape_targets[c.shape] or not mu > 0.0:
            c._climb_stage = DONE
            return
        lam[0], mus[0] = lam_now, mu
        c.slip_target = lam_b
        c._climb_stage = AT_B
    elif stage == AT_B:
        lam[1], mus[1] = lam_now, mu
        if not mu > mus[0] * (1.0 + cfg.peak_climb_gain_min):
            c.slip_target = c._shape_targets[c.shape]  # no rise: the bank's peak is the road's
            c._climb_stage = DONE
            return
        peak = c._shape_targets[c.shape] / cfg.peak_slip_fraction
        lam_c = cfg.peak_slip_fraction * fitted_peak(c._shapes[c.shape], peak, lam[0], lam_now, mu / mus[0],
                                                     cfg.peak_slip_max / cfg.peak_slip_fraction)
        c.slip_target = lam_c  # between the bank's peak and the ceiling
        c._climb_stage = AT_C
    else:  # AT_C
        if not mu >= mus[1]:
            # the fitted peak does not hold what B measured: the fit is not confirmed, and B alone is no evidence
            # against the bank's peak (the LS estimate moves by up to ~1 % between plateaus on the bank's own ice
            # curve, more with a wheel inertia off its calibration: as much as that curve falls from its peak to B)
            c.slip_target = c._shape_targets[c.shape]
        c._climb_stage = DONE


__all__ = ["ClimbState", "climb", "climb_reset", "fitted_peak"]
