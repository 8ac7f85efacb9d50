"""The ABS slip controller: ACS (one adaptive model) and ACM (adaptive + switching among a fixed bank).

Pure: numbers in, numbers out.  One call of :meth:`AbsController.update` is one control period (config
``period_s``); the caller owns the clock.  ACS and ACM run the same code and gains; ACM adds the estimator of
:mod:`ecu.core.lyapunov_switching` and the reset of theta_hat by (42), on trusted data only (full window,
consistent fit, bounded bias from the torque the ECU does not know, theta_LS near the projection set, dwell).
With ``slip_target = "peak"`` the bank holds (shape, peak) models with their own regressors, the switch
identifies the surface and the slip target follows its peak slip (derivation in the estimator's module).  Every
switch there keeps (42)'s margin (``delta`` within the shape in force, ``delta_shape`` for a change of surface);
the surface changes only when the shape in force stops explaining the window; theta_hat is reset to theta_LS
(clipped) when that is farther than ``ls_reset_min`` from each model of its shape; probes follow a change of
surface or grip only; and a limit cycle between shapes falls back to the fixed target (:mod:`ecu.core.peak_mode`).
On the shape with the bank's latest peak the target may climb beyond it, to the peak of a curve fitted to the data
(:mod:`ecu.core.peak_climb`).
The bound on the unknown torque covers the command's delay range and, with ``actuator_tau_max_s``, a range of lags.
"""

from __future__ import annotations

import os
from enum import IntEnum
from math import exp, nan, sqrt

from ecu.config import ControllerConfig
from ecu.core.adaptive_law import adaptation_rate, adaptive_control, project, supervisory_control
from ecu.core.lyapunov_switching import ParameterErrorEstimator
from ecu.core.peak_climb import climb
from ecu.core.peak_mode import switch_among_shapes
from ecu.core.slip_model import input_gain, mf_shape, peak_slip, regressor

try:  # the compiled one-shape update (setup.py builds it where a C compiler is found; controller_kernel.c)
    from ecu.core._native import controller_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # run the Python reference (A/B runs, bisecting a difference)
    _kernel = None  # type: ignore[assignment]

#: Which update the controller runs: "compiled" (controller_kernel.c; one regressor shape, the Python update with
#: slip_target = "peak") or "python" (PyAbsController.update).
KERNEL = "compiled" if _kernel is not None else "python"


class EcuMode(IntEnum):
    """What the ECU does with the brake: pass the driver through, regulate slip, or fail safe."""

    PASSIVE = 0
    ACTIVE = 1
    FAILSAFE = 2


class PyAbsController:
    """One wheel's slip controller.  ``multiple_models=False`` is ACS, ``True`` is ACM.

    The reference: the compiled controller (``AbsController`` where ``KERNEL == "compiled"``) runs the same
    operations in the same order for one regressor shape, and is tested bit-identical to this one.

    After :meth:`update`, these attributes describe the period just computed: ``slip``, ``error``
    (lambda_d - lambda), ``mu_hat`` (theta_hat used for this command; ``theta_hat`` is already the next one), ``theta_ls`` (LS estimate, NaN until
    excited), ``v_est`` (list: V_20 then V_2i per model, NaN when not available), ``active_model`` (0 = adapted
    from theta_init, j = last bank model switched to), ``switched_to`` (j this period, else 0; ``switch_delta_v`` = V_2j - V_20 of that switch), ``u_a``/``u_s``
    (N m), ``torque_cmd_nm``, ``torque_est_nm`` (modelled applied torque), ``torque_unc_nm`` (bound on its error
    from the transport delay), ``mode``; ``slip_target`` (the paper's ``target_slip``, or with
    ``slip_target = "peak"`` the identified surface's peak slip), ``shape`` (index of the regressor's shape in
    force), ``ls_trusted`` / ``ls_spread`` / ``ls_bias`` (the data tests of (42), see
    :mod:`ecu.core.lyapunov_switching`), ``rejected_inputs`` (non-finite samples ignored).
    """

    def __init__(self, config: ControllerConfig, multiple_models: bool):
        self.config = config
        self.multiple_models = multiple_models
        c = config
        veh = c.vehicle
        self._dt = c.period_s
        self._peak = multiple_models and c.slip_target == "peak"
        self._l1 = c.lambda_1
        self._p = c.p
        self._gamma = c.gamma
        self._tmin = c.theta_min
        self._tmax = c.theta_max
        self._vc = c.v_c
        self._dm = c.d_m
        # Shapes (B, C, E) of the regressors and the bank as (shape, mu).  ACS and "fixed": the ECU's tyre shape.
        if self._peak:
            self._shapes = c.shapes
            bank = c.bank
        else:
            self._shapes = ((c.tyre.b, c.tyre.c, c.tyre.e),)
            bank = tuple((0, m) for m in c.models)
        self._bank_shape = tuple(s for s, _ in bank)
        self._models = tuple(m for _, m in bank)
        self._shape_targets = tuple(c.peak_slip_fraction * peak_slip(*sh) for sh in self._shapes)
        self._delta = c.delta
        self._exc_min = c.excitation_min
        self._spread2_max = c.ls_spread_max * c.ls_spread_max
        self._bias_max = c.ls_bias_max
        self._ls_lo = c.theta_min - c.ls_theta_margin
        self._ls_hi = c.theta_max + c.ls_theta_margin
        self._dwell = int(round(c.switch_dwell_s / c.period_s))
        self._torque_max = c.torque_max_nm
        self._beta = 1.0 if c.actuator_tau_s == 0.0 else 1.0 - exp(-c.period_s / c.actuator_tau_s)
        # Actuator model with transport delay: lag state for every delay 0..d_max periods (the spread is the bound
        # on what the ECU does not know of the applied torque); the nominal delay d_nom gives the estimate.
        self._d_nom = int(round(c.actuator_delay_s / c.period_s))
        self._d_max = max(self._d_nom, int(round(c.command_delay_max_s / c.period_s)))
        self._v_min = c.abs_min_speed_mps
        self._v_adapt = c.adaptation_min_speed_mps
        self._v_floor = c.slip_speed_floor_mps
        self._fz = veh.normal_load_n
        self._m = veh.mass_kg
        self._j = veh.wheel_inertia_kgm2
        self._r = veh.wheel_radius_m
        n_sh = len(self._shapes)
        self._estimator = (ParameterErrorEstimator(c.period_s, c.filter_a, c.window_samples, n_sh)
                           if multiple_models else None)
        self._phis = [0.0] * n_sh
        self._allowed = [True] * (1 + len(self._models))
        self._shape_ok = [False] * n_sh
        self._shape_in = [False] * n_sh
        self._shape_r_tol = c.shape_misfit_min ** 2
        self._probe_min = c.probe_slip_min
        self._shape_spread2_max = c.shape_spread_max ** 2
        self._unclean_max = int(round(c.noisy_fallback_s / c.period_s))
        self._chatter_n = c.surface_changes_max
        self._chatter_periods = int(round(c.surface_chatter_s / c.period_s))
        self._changes = [0] * (c.surface_changes_max + 1)  # period stamps of the last surface changes (a ring)
        self._probed = [False] * n_sh
        self._reset_min = c.ls_reset_min
        self._delta_shape = c.delta_shape
        # the climb beyond the bank's peak slips (ecu.core.peak_climb): on the shape with the latest peak only
        self._climb_shape = (max(range(n_sh), key=lambda s: self._shape_targets[s])
                             if self._peak and c.peak_slip_max > max(self._shape_targets) else -1)
        self._climb_settle = int(round(c.peak_climb_settle_s / c.period_s))
        self._climb_lam = [0.0, 0.0]
        self._climb_mu = [0.0, 0.0]
        # per shape, the bank indices (1-based) of its models: the LS reset picks the nearest as the model index
        self._members = tuple(tuple(i + 1 for i in range(len(bank)) if bank[i][0] == s) for s in range(n_sh))
        self._cmd_hist = [0.0] * (self._d_max + 1)
        # lag states per delay for the nominal lag, and for the slowest one when actuator_tau_max_s is above it
        slow = c.actuator_tau_max_s > c.actuator_tau_s
        self._beta_slow = 1.0 - exp(-c.period_s / c.actuator_tau_max_s) if slow else self._beta
        self._lag = [0.0] * ((self._d_max + 1) * (2 if slow else 1))
        self.v_est = [nan] * (1 + len(self._models))
        self.reset()

    def reset(self) -> None:
        """Back to the state at power-up: theta_hat = theta_init, estimator empty, no torque."""
        self.theta_hat = self.config.theta_init
        self.mu_hat = self.theta_hat
        self.active_model = 0
        self.shape = 0
        self.slip_target = self._shape_targets[0] if self._peak else self.config.target_slip
        self.switched_to = 0
        self.switch_delta_v = 0.0
        self.slip = 0.0
        self.error = 0.0
        self.phi = 0.0
        self.u_a = 0.0
        self.u_s = 0.0
        self.clipped = False
        self.torque_cmd_nm = 0.0
        self.torque_est_nm = 0.0
        self.torque_unc_nm = 0.0
        self.theta_ls = nan
        self.ls_trusted = False
        self.ls_spread = nan
        self.ls_bias = nan
        self.rejected_inputs = 0
        self.mode = EcuMode.PASSIVE
        self._dwell_left = 0
        self._probe_left = 0
        self._probe_theta = self.theta_hat
        self._unclean = 0
        self._clean_run = 0
        self._fallback = False
        self._tick = 0
        self._hold_left = 0
        self._hold = self._chatter_periods
        self._changes_at = 0
        self._climb_stage = 0
        self._climb_at = 0
        self._climb_onset = True
        for i in range(len(self._changes)):
            self._changes[i] = -self._chatter_periods - 1
        for i in range(len(self._probed)):
            self._probed[i] = False
        for i in range(len(self._cmd_hist)):
            self._cmd_hist[i] = 0.0
        for i in range(len(self._lag)):
            self._lag[i] = 0.0
        for i in range(len(self.v_est)):
            self.v_est[i] = nan
        if self._estimator is not None:
            self._estimator.reset()

    @property
    def model_mu(self) -> tuple[float, ...]:
        """mu of each bank model (index j - 1 for model j)."""
        return self._models

    @property
    def model_shape(self) -> tuple[int, ...]:
        """Shape index of each bank model."""
        return self._bank_shape

    def sample_gap(self) -> None:
        """The next update does not follow the last one by exactly one period (lost or late sensor frames):
        the estimator must not difference across the gap (eq. 37 assumes one period between samples)."""
        if self._estimator is not None:
            self._estimator.gap()

    def torque_unknown(self) -> None:
        """The torque applied over the last periods is not what the ECU's model says (the ECU stalled longer than
        ``command_delay_max_s``: the vehicle held a stale command or fell back to the driver's demand).  No
        bound on dT holds over those periods, so the estimator forgets its window: (42) waits for a full window
        of data after the stall."""
        if self._estimator is not None:
            self._estimator.reset()

    def _actuator_model(self) -> float:
        """Advance the lag of every delay 0..d_max by one period; returns the nominal torque, sets the spread.

        The command of k periods ago is ``_cmd_hist[k - 1]`` (hist[0] is the last one computed).  In PASSIVE
        the ECU's command is the driver's demand, which is what the vehicle applies while no active command has
        arrived: so the delay line holds the right torque through the onset without a special case.
        """
        hist = self._cmd_hist
        hist.pop()
        hist.insert(0, self.torque_cmd_nm)
        beta = self._beta
        lag = self._lag
        n = len(hist)
        t = lag[0] + beta * (hist[0] - lag[0])
        lag[0] = t
        lo = hi = t
        for d in range(1, n):
            t = lag[d] + beta * (hist[d] - lag[d])
            lag[d] = t
            if t < lo:
                lo = t
            elif t > hi:
                hi = t
        if len(lag) > n:  # the slowest lag the actuator may have (actuator_tau_max_s), every delay too
            beta = self._beta_slow
            for d in range(n):
                t = lag[n + d] + beta * (hist[d] - lag[n + d])
                lag[n + d] = t
                if t < lo:
                    lo = t
                elif t > hi:
                    hi = t
        self.torque_unc_nm = hi - lo
        return lag[self._d_nom]

    def update(self, wheel_speed_radps: float, vehicle_speed_mps: float, brake_demand_nm: float) -> float:
        """One control period: measured wheel speed (rad/s), reference speed (m/s), driver demand (N m).

        Returns the brake torque command in N m, within [0, min(demand, torque_max)].  A non-finite input is a
        lost sample: no state moves, the estimator starts a new difference, and the last command is held (within
        the demand when that is finite).
        """
        if not (wheel_speed_radps - wheel_speed_radps == 0.0 and vehicle_speed_mps - vehicle_speed_mps == 0.0
                and brake_demand_nm - brake_demand_nm == 0.0):
            self.rejected_inputs += 1
            self.sample_gap()
            u = self.torque_cmd_nm
            if brake_demand_nm == brake_demand_nm and u > brake_demand_nm:
                u = brake_demand_nm if brake_demand_nm > 0.0 else 0.0
            return u
        r = self._r
        v = vehicle_speed_mps
        v_den = v if v > self._v_floor else self._v_floor
        slip = (v - wheel_speed_radps * r) / v_den
        self.slip = slip
        # Torque applied over the period that just ended, from the ECU's model of its actuator and transport.
        t_est = self._actuator_model()
        self.torque_est_nm = t_est
        limit = brake_demand_nm if brake_demand_nm < self._torque_max else self._torque_max
        if limit < 0.0:
            limit = 0.0
        self.switched_to = 0

        b = input_gain(v_den, self._j, r)
        est = self._estimator
        shapes = self._shapes
        phis = self._phis
        fz, m, jw = self._fz, self._m, self._j
        if self._peak:
            for s in range(len(shapes)):
                sb, sc, se = shapes[s]
                phis[s] = regressor(slip, v_den, mf_shape(slip, sb, sc, se), fz, m, jw, r)
            phi = phis[self.shape]
        else:
            sb, sc, se = shapes[0]
            phi = regressor(slip, v_den, mf_shape(slip, sb, sc, se), fz, m, jw, r)
            phis[0] = phi
        self.phi = phi
        if est is not None:
            if self._peak:
                est.update_shapes(slip, phis, b * t_est, b * self.torque_unc_nm)
            else:
                est.update(slip, phi, b * t_est, b * self.torque_unc_nm)

        if v < self._v_min or limit <= 0.0:
            self.mode = EcuMode.PASSIVE
            self.mu_hat = self.theta_hat
            self.error = 0.0
            self.u_a = self.u_s = 0.0
            self.torque_cmd_nm = limit
            return limit

        self.mode = EcuMode.ACTIVE
        adapting = v >= self._v_adapt
        if est is not None:
            self._switching(est, adapting, self.slip_target - slip)
            phi = self.phi  # the regressor of the model in force (a switch may change the shape)

        e = self.slip_target - slip
        self.error = e
        theta = self.theta_hat
        self.mu_hat = theta
        u_a = adaptive_control(e, phi, b, theta, self._l1)
        u_s = supervisory_control(e, u_a, phi, b, self._p, self._vc, self._l1, self._tmax, self._dm)
        self.u_a = u_a
        self.u_s = u_s
        u = u_a + u_s
        clipped = True
        if u < 0.0:
            u = 0.0
        elif u > limit:
            u = limit
        elif u == u:
            clipped = False
        else:  # a non-finite law (cannot happen with finite inputs and state): never send NaN to the brake, and do
            # not jump to full demand either; hold the last command, within [0, limit]
            u = self.torque_cmd_nm
            if u > limit:
                u = limit
            elif not u >= 0.0:
                u = 0.0
        self.torque_cmd_nm = u
        self.clipped = clipped
        # Anti-windup: (32) assumes the plant receives u_a + u_s; while the torque is clipped it does not, and
        # adapting then would attribute the saturation's effect to the road.
        if adapting and not clipped:
            self.theta_hat = project(theta, adaptation_rate(e, phi, self._p, self._gamma), self._dt,
                                     self._tmin, self._tmax)
        return u

    def _switch_to(self, j: int, delta_v: float, theta: float = nan) -> None:
        """Switch to model ``j`` (1-based in the bank), whose estimated V is ``delta_v`` below the adaptive one's;
        theta_hat becomes the model's mu, or ``theta`` when given (the LS reset of "peak"); the dwell starts."""
        self.switch_delta_v = delta_v
        self.theta_hat = self._models[j - 1] if theta != theta else theta
        self.active_model = j
        self.switched_to = j
        self._dwell_left = self._dwell

    def _switching_one_shape(self, est: ParameterErrorEstimator, e: float) -> None:
        """:meth:`_switching` with one regressor (ACM "fixed", the paper's case): R is common to all models and
        cancels in V_2i - V_20, so this is (41)-(42) on trusted data; same result, a third of the cost."""
        th = est.theta_all[0]
        r = est.resid_all[0]
        bias = est.bias_all[0]
        self.theta_ls = th
        self.ls_spread = sqrt(r)
        self.ls_bias = bias
        v_est = self.v_est
        k = 0.5 / self._gamma
        vr = 0.5 * self._p * e * e + k * r
        d = th - self.theta_hat
        v0 = vr + k * d * d
        v_est[0] = v0
        best = 0
        best_v = 0.0
        i = 1
        for m in self._models:
            d = th - m
            v = vr + k * d * d
            v_est[i] = v
            if best == 0 or v < best_v:
                best, best_v = i, v
            i += 1
        trusted = (est.excitation >= self._exc_min and bias <= self._bias_max and self._ls_lo <= th <= self._ls_hi
                   and r <= self._spread2_max)
        self.ls_trusted = trusted
        if trusted and self._dwell_left == 0 and best_v - v0 < -self._delta:
            self._switch_to(best, best_v - v0)

    def _switching(self, est: ParameterErrorEstimator, adapting: bool, e: float) -> None:
        """(41)-(42) on trusted data only (see :mod:`ecu.core.lyapunov_switching`): full window, consistent
        fit, bounded bias, theta_LS near the projection set, and no switch within the dwell after one."""
        v_est = self.v_est
        if self._dwell_left > 0:
            self._dwell_left -= 1
        self._tick += 1
        if self._hold_left > 0:
            self._hold_left -= 1
        probe_ended = False
        if self._probe_left > 0:
            self._probe_left -= 1
            if self._probe_left == 0:
                self.slip_target = self._shape_targets[self.shape]
                probe_ended = True
        if not (adapting and est.window_full):
            self.theta_ls = self.ls_spread = self.ls_bias = nan
            self.ls_trusted = False
            for i in range(len(v_est)):
                v_est[i] = nan
            return
        if not self._peak:
            self._switching_one_shape(est, e)
            return
        switch_among_shapes(self, est, e, probe_ended)
        if self._climb_shape >= 0:
            s = self.shape
            climb(self, est.theta_all[s], est.resid_all[s])


if _kernel is not None:
    class AbsController(_kernel.AbsControllerCore, PyAbsController):
        """:class:`PyAbsController` whose one-shape update is compiled (controller_kernel.c; bit-identical to it);
        with ``slip_target = "peak"`` it runs the Python update (``_reference_update``)."""

        _reference_update = PyAbsController.update

        def __init__(self, config: ControllerConfig, multiple_models: bool):
            self._mode_active = EcuMode.ACTIVE
            self._mode_passive = EcuMode.PASSIVE
            super().__init__(config, multiple_models)
else:  # pragma: no cover - depends on the install
    AbsController = PyAbsController  # type: ignore[misc]
