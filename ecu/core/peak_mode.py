"""Peak mode's switching (``slip_target = "peak"``): the bank's models grouped by tyre shape, the surface
identified by which shapes explain the window, excitation probes, and the chatter guard.

Functions of the controller's state (:class:`PeakModeState`, the controller's), called from its
``_switching`` once the window is full and the data are trusted; the rules are in that module's docstring.
"""

from __future__ import annotations

from math import nan
from typing import Protocol

from ecu.config import ControllerConfig
from ecu.core.lyapunov_switching import ParameterErrorEstimator, select_model
from ecu.core.peak_climb import climb_reset


class PeakModeState(Protocol):
    """What peak mode reads and writes of the controller (``ecu.core.controller.PyAbsController`` is one): its
    calibration, the bank by shape, the estimate, the switching state and its guards."""

    config: ControllerConfig
    # calibration, fixed at construction
    _p: float
    _gamma: float
    _delta: float
    _delta_shape: float
    _tmin: float
    _tmax: float
    _ls_lo: float
    _ls_hi: float
    _reset_min: float
    _exc_min: float
    _bias_max: float
    _spread2_max: float
    _shape_spread2_max: float
    _shape_r_tol: float
    _probe_min: float
    _dwell: int
    _hold: int
    _unclean_max: int
    _chatter_periods: int
    # the bank by tyre shape
    _models: tuple[float, ...]
    _bank_shape: tuple[int, ...]
    _members: tuple[tuple[int, ...], ...]
    _shape_targets: tuple[float, ...]
    # estimate and switching state
    theta_hat: float
    theta_ls: float
    ls_spread: float
    ls_bias: float
    ls_trusted: bool
    phi: float
    shape: int
    slip_target: float
    v_est: list[float]
    _allowed: list[bool]
    _shape_ok: list[bool]
    _shape_in: list[bool]
    _phis: list[float]
    _probed: list[bool]
    _probe_left: int
    _probe_theta: float
    _dwell_left: int
    _hold_left: int
    _clean_run: int
    _unclean: int
    _fallback: bool
    _tick: int
    _changes: list[int]
    _changes_at: int
    # the climb beyond the bank's peak slips (ecu.core.peak_climb)
    _shapes: tuple[tuple[float, float, float], ...]
    _climb_shape: int
    _climb_settle: int
    _climb_stage: int
    _climb_at: int
    _climb_onset: bool
    _climb_lam: list[float]
    _climb_mu: list[float]
    switched_to: int
    slip: float

    def _switch_to(self, j: int, delta_v: float, theta: float = nan) -> None: ...


def switch_among_shapes(c: PeakModeState, est: ParameterErrorEstimator, e: float, probe_ended: bool) -> None:
    """(41)-(42) over the shapes of the bank: which shapes explain the window, the surface in force, the
    fallback to the fixed target on noisy data, and the switch with its margin."""
    v_est = c.v_est
    th_all, r_all = est.theta_all, est.resid_all
    s0 = c.shape
    c.theta_ls = th_all[s0]
    c.ls_spread = est.spread(s0)
    c.ls_bias = est.bias_all[s0]
    ve = 0.5 * c._p * e * e
    k = 0.5 / c._gamma
    d = th_all[s0] - c.theta_hat
    v_est[0] = ve + k * (d * d + r_all[s0])
    models, mshape, allowed = c._models, c._bank_shape, c._allowed
    exc, bias = est.exc_all, est.bias_all
    ok, inn = c._shape_ok, c._shape_in
    # Excitation and the bias bound are tests of the data (one per window, the worst shape's); the range test
    # is per shape (theta_LS of a shape far outside the projection set says that shape is not the road).
    data_ok = True
    for s in range(len(th_all)):
        if not (exc[s] >= c._exc_min and bias[s] <= c._bias_max):
            data_ok = False
    for s in range(len(th_all)):
        th = th_all[s]
        ok[s] = data_ok and c._ls_lo <= th <= c._ls_hi
    # Shapes in the running ("peak"): those that explain the window about as well as the best one (mean square
    # misfit within 4x of the best plus a tolerance).  With one shape this is (41)-(42) unchanged.  If the
    # shape in force drops out, the surface has changed: switch to the best model in the running.
    for i in range(len(models)):
        s = mshape[i]
        d = th_all[s] - models[i]
        v_est[i + 1] = ve + k * (d * d + r_all[s])
    best = -1
    for s in range(len(th_all)):
        if ok[s] and (best < 0 or r_all[s] < r_all[best]):
            best = s
    if best < 0:
        c.ls_trusted = False
        return
    # the tolerance is relative to the grip: the shapes' normalised curves differ by a fraction of theta, so
    # their misfits scale with theta^2 (on ice an absolute tolerance would keep every shape in the running)
    th_b = th_all[best] if th_all[best] > c._tmin else c._tmin
    r_cut = 4.0 * r_all[best] + c._shape_r_tol * th_b * th_b
    for s in range(len(th_all)):
        inn[s] = ok[s] and r_all[s] <= r_cut
    # in the fallback the shape in force stays (the fixed behaviour), whatever the windows say
    target_shape = s0 if inn[s0] or c._fallback else best
    # "peak": switch only on a clean window (best misfit within ``shape_spread_max``): a window that still holds
    # the transient of a road change (the filter H remembers ~3/a = 30 ms beyond T) fits several shapes loosely
    # and a shape chosen on it is often the wrong one (a wet 0.82 for a dry 0.9 while the slip recovers).
    clean = r_all[best] <= c._shape_spread2_max
    for i in range(len(models)):
        s = mshape[i]
        allowed[i + 1] = inn[s]
    trusted = ok[target_shape] and r_all[target_shape] <= c._spread2_max
    c.ls_trusted = trusted
    # Sensor noise can keep every window from being clean: after ``noisy_fallback_s`` of trusted windows without
    # a clean one the surface cannot be identified, and the ECU falls back to the "fixed" behaviour (the paper's
    # target, (42) among the models of the shape in force) until a clean window returns.
    if clean:
        c._unclean = 0
        c._clean_run += 1
        if c._fallback and c._clean_run >= c._dwell and c._hold_left == 0:
            # a window's worth of clean data (and no chatter hold): identify again
            c._fallback = False
            c.slip_target = c._shape_targets[c.shape]
            climb_reset(c)
    elif trusted:
        c._clean_run = 0
        c._unclean += 1
        if c._unclean > c._unclean_max and not c._fallback:
            c._fallback = True
            c._probe_left = 0
            c.slip_target = c.config.target_slip
    if not trusted or c._dwell_left > 0:
        return
    if not clean:
        if not c._fallback:
            return
        for i in range(len(models)):
            allowed[i + 1] = mshape[i] == s0
        j = select_model(v_est, c._delta, allowed)
        if j:
            c._switch_to(j, v_est[j] - v_est[0])
        return
    if probe_ended and target_shape == s0:
        # the probe did not move the surface: probe the next running shape, if any is left untested
        start_probe(c, s0, inn)
    # (42) with its margin for every switch.  While the shape in force stays in the running: over its models
    # and, when its theta_LS is farther than ``ls_reset_min`` from each of them, its LS model (theta_LS clipped
    # to the projection set), margin delta.  When it drops out (the surface changed): the LS model of the best
    # shape, margin ``delta_shape``.  V of the LS model of shape s: P e^2 / 2 + ((theta_LS - clip)^2 + R_s) /
    # (2 Gamma), the V the switch leads to.  No switch between shapes that both explain the data (in the
    # running): there the data cannot tell them apart, and only a probe can.
    ts = target_shape
    j, best_v, theta = 0, 0.0, nan
    th = th_all[ts]
    thc = c._tmin if th < c._tmin else (c._tmax if th > c._tmax else th)
    near, near_d = 0, 0.0
    for i in c._members[ts]:
        d = models[i - 1] - th
        d = d if d >= 0.0 else -d
        if near == 0 or d < near_d:
            near, near_d = i, d
    d = th - thc
    v_ls = ve + k * (d * d + r_all[ts])
    if ts == s0:
        margin = c._delta
        for i in c._members[ts]:
            if j == 0 or v_est[i] < best_v:
                j, best_v = i, v_est[i]
        if near_d > c._reset_min and v_ls < best_v:
            j, best_v, theta = near, v_ls, thc
    else:
        margin = c._delta_shape
        j, best_v, theta = near, v_ls, thc
    if j and best_v - v_est[0] < -margin:
        c._switch_to(j, best_v - v_est[0], theta)
        if ts != c.shape:
            c.shape = ts
            c.phi = c._phis[ts]
            if chattering(c):
                return
        if not c._fallback:  # in the fallback the target stays the fixed one until it ends
            c.slip_target = c._shape_targets[ts]
            new_probe_round(c, ts, inn)
    elif (not c._fallback and c._probe_left == 0 and c._dwell_left == 0
          and abs(c.theta_hat - c._probe_theta) > c._reset_min):
        # the grip moved by more than the reset distance without a switch (the adaptive law followed a road
        # change): the shape in force may be the wrong one now; test the others again
        new_probe_round(c, ts, inn)


def start_probe(c: PeakModeState, chosen: int, in_running: list[bool]) -> None:
    """Excitation test ("peak" only).  At a constant slip every shape fits the data (only mu(lambda) at that
    slip is seen), so the shapes still in the running when a surface is chosen cannot be told apart by the
    next windows.  For one dwell the target moves half way towards the peak slip of the runner-up (the running
    shape of least V whose peak slip is more than ``probe_slip_min`` from the chosen one's): the window then
    holds two slips, the misfit R separates the shapes, and at the end of the dwell the surface may change
    (the shape in force drops out of the running) or the next untested shape is probed.  Near a peak the
    curve is flat, so the probe costs little friction (measured: <= 0.1 % of stopping distance per change)."""
    if chosen == c._climb_shape and c._climb_stage == 0 and c._climb_onset:
        return  # the climb's first step beyond this shape's peak excites the data as a probe would
    lam = c._shape_targets[chosen]
    v_est, mshape, probed = c.v_est, c._bank_shape, c._probed
    alt, alt_v = -1, 0.0
    for i in range(len(mshape)):
        s = mshape[i]
        v = v_est[i + 1]
        if in_running[s] and not probed[s] and s != chosen and abs(c._shape_targets[s] - lam) > c._probe_min and (
                alt < 0 or v < alt_v):
            alt, alt_v = s, v
    if alt >= 0 and c._dwell > 0:
        c.slip_target = lam + 0.5 * (c._shape_targets[alt] - lam)
        c._probe_left = c._dwell
        c._dwell_left = c._dwell
        probed[alt] = True


def chattering(c: PeakModeState) -> bool:
    """Record a change of surface; True (and the fixed target for ``surface_chatter_s``) when it is the
    ``surface_changes_max + 1``-th within that time.  Each trip doubles the hold: k trips hold the fixed
    target (2^k - 1) surface_chatter_s, so over a stop of T s there are at most (surface_changes_max + 1)
    (1 + log2(T / surface_chatter_s + 1)) changes of surface.  Shapes that each explain the data only at the other's
    target (a wheel radius or an inertia off its calibration biases every fit) make a limit cycle that no
    margin on V stops; the paper's target is then the safe one."""
    ring = c._changes
    i = c._changes_at
    ring[i] = c._tick
    i += 1
    c._changes_at = 0 if i == len(ring) else i
    oldest = ring[c._changes_at]  # the change surface_changes_max changes before this one
    if c._tick - oldest > c._chatter_periods:
        return False
    c._fallback = True
    c._hold_left = c._hold
    c._hold *= 2  # each further limit cycle holds twice as long: the changes stay few over any stop
    c._probe_left = 0
    c.slip_target = c.config.target_slip
    return True

def new_probe_round(c: PeakModeState, shape: int, in_running: list[bool]) -> None:
    """A new surface or grip: every running shape may be probed once more (:func:`start_probe`).  Rounds
    start only on a switch or when theta_hat has moved by ``ls_reset_min`` since the last round, so the probes
    are bounded by the road's changes, not by the number of switches."""
    c._probe_theta = c.theta_hat
    climb_reset(c)
    for i in range(len(c._probed)):
        c._probed[i] = False
    start_probe(c, shape, in_running)


__all__ = ["chattering", "new_probe_round", "start_probe", "switch_among_shapes"]
