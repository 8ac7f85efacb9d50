"""The ABS slip controller: ACS (one adaptive model) and ACM (adaptive + switching among a fixed bank).

Pure: numbers in, numbers out.  One call of :meth:`AbsController.update` is one control period (config
``period_s``); the caller owns the clock.  ACS and ACM run the same code and gains; ACM adds the estimator of
:mod:`ecu.core.lyapunov_switching` and the reset of theta_hat by (42).
"""

from __future__ import annotations

from enum import IntEnum
from math import exp, nan

from ecu.config import ControllerConfig
from ecu.core.adaptive_law import adaptation_rate, adaptive_control, project, supervisory_control
from ecu.core.lyapunov_switching import ParameterErrorEstimator, lyapunov_estimates, select_model
from ecu.core.slip_model import input_gain, mf_shape, regressor


class EcuMode(IntEnum):
    """What the ECU does with the brake: pass the driver through, regulate slip, or fail safe."""

    PASSIVE = 0
    ACTIVE = 1
    FAILSAFE = 2


class AbsController:
    """One wheel's slip controller.  ``multiple_models=False`` is ACS, ``True`` is ACM.

    After :meth:`update`, these attributes describe the period just computed: ``slip``, ``error``
    (lambda_d - lambda), ``mu_hat`` (theta_hat used for this command; ``theta_hat`` is already the next one), ``theta_ls`` (LS estimate, NaN until
    excited), ``v_est`` (list: V_20 then V_2i per model, NaN when not available), ``active_model`` (0 = adapted
    from theta_init, j = last bank model switched to), ``switched_to`` (j this period, else 0; ``switch_delta_v`` = V_2j - V_20 of that switch), ``u_a``/``u_s``
    (N m), ``torque_cmd_nm``, ``torque_est_nm`` (modelled applied torque), ``mode``.
    """

    def __init__(self, config: ControllerConfig, multiple_models: bool):
        self.config = config
        self.multiple_models = multiple_models
        c = config
        veh = c.vehicle
        self._dt = c.period_s
        self._lam_d = c.target_slip
        self._l1 = c.lambda_1
        self._p = c.p
        self._gamma = c.gamma
        self._tmin = c.theta_min
        self._tmax = c.theta_max
        self._vc = c.v_c
        self._dm = c.d_m
        self._models = tuple(c.models)
        self._delta = c.delta
        self._exc_min = c.excitation_min
        self._torque_max = c.torque_max_nm
        self._beta = 1.0 if c.actuator_tau_s == 0.0 else 1.0 - exp(-c.period_s / c.actuator_tau_s)
        self._v_min = c.abs_min_speed_mps
        self._v_adapt = c.adaptation_min_speed_mps
        self._v_floor = c.slip_speed_floor_mps
        self._fz = veh.normal_load_n
        self._m = veh.mass_kg
        self._j = veh.wheel_inertia_kgm2
        self._r = veh.wheel_radius_m
        self._tb, self._tc, self._te = c.tyre.b, c.tyre.c, c.tyre.e
        self._estimator = ParameterErrorEstimator(c.period_s, c.filter_a, c.window_samples) if multiple_models else None
        self.v_est = [nan] * (1 + len(self._models))
        self.reset()

    def reset(self) -> None:
        """Back to the state at power-up: theta_hat = theta_init, estimator empty, no torque."""
        self.theta_hat = self.config.theta_init
        self.mu_hat = self.theta_hat
        self.active_model = 0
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
        self.theta_ls = nan
        self.mode = EcuMode.PASSIVE
        for i in range(len(self.v_est)):
            self.v_est[i] = nan
        if self._estimator is not None:
            self._estimator.reset()

    def sample_gap(self) -> None:
        """The next update does not follow the last one by exactly one period (lost or late sensor frames):
        the estimator must not difference across the gap (eq. 37 assumes one period between samples)."""
        if self._estimator is not None:
            self._estimator.gap()

    def update(self, wheel_speed_radps: float, vehicle_speed_mps: float, brake_demand_nm: float) -> float:
        """One control period: measured wheel speed (rad/s), reference speed (m/s), driver demand (N m).

        Returns the brake torque command in N m, within [0, min(demand, torque_max)].
        """
        r = self._r
        v = vehicle_speed_mps
        v_den = v if v > self._v_floor else self._v_floor
        slip = (v - wheel_speed_radps * r) / v_den
        self.slip = slip
        # Torque applied over the period that just ended, from the ECU's model of its actuator.
        t_est = self.torque_est_nm + self._beta * (self.torque_cmd_nm - self.torque_est_nm)
        self.torque_est_nm = t_est
        limit = brake_demand_nm if brake_demand_nm < self._torque_max else self._torque_max
        if limit < 0.0:
            limit = 0.0
        self.switched_to = 0

        g = mf_shape(slip, self._tb, self._tc, self._te)
        phi = regressor(slip, v_den, g, self._fz, self._m, self._j, r)
        b = input_gain(v_den, self._j, r)
        self.phi = phi
        est = self._estimator
        if est is not None:
            est.update(slip, phi, b * t_est)

        if v < self._v_min or limit <= 0.0:
            self.mode = EcuMode.PASSIVE
            self.mu_hat = self.theta_hat
            self.error = 0.0
            self.u_a = self.u_s = 0.0
            self.torque_cmd_nm = limit
            return limit

        self.mode = EcuMode.ACTIVE
        e = self._lam_d - slip
        self.error = e
        adapting = v >= self._v_adapt
        if est is not None:
            v_est = self.v_est
            if adapting and est.excitation >= self._exc_min:
                self.theta_ls = est.theta_ls
                lyapunov_estimates(e, self.theta_hat, est.theta_ls, self._models, self._p, self._gamma, v_est)
                j = select_model(v_est, self._delta)
                if j:
                    self.switch_delta_v = v_est[j] - v_est[0]
                    self.theta_hat = self._models[j - 1]
                    self.active_model = j
                    self.switched_to = j
            else:
                self.theta_ls = nan
                for i in range(len(v_est)):
                    v_est[i] = nan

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
        else:
            clipped = False
        self.torque_cmd_nm = u
        self.clipped = clipped
        # Anti-windup: (32) assumes the plant receives u_a + u_s; while the torque is clipped it does not, and
        # adapting then would attribute the saturation's effect to the road.
        if adapting and not clipped:
            self.theta_hat = project(theta, adaptation_rate(e, phi, self._p, self._gamma), self._dt,
                                     self._tmin, self._tmax)
        return u
