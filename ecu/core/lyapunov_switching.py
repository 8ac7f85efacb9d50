r"""Estimated Lyapunov values of the model bank and the switching rule, eqs. (37)-(42), with the data tests.

Linear parametric model (37).  The plant lambda' = phi_s theta + b u (shape s of the Magic Formula, theta = mu_H)
is integrated over one control period with the trapezoidal rule, which gives the discrete regression::

    y_k = (lambda_k - lambda_{k-1}) / dt - (b_{k-1} u_{k-1} + b_k u_k) / 2  =  theta (phi_{k-1} + phi_k) / 2 = theta x_k

Both sides pass through the same low-pass filter H(z) (the exact discretisation of H(s) = a / (s + a)), which
replaces the paper's s H(s) lambda - b H(s) u and H(s) phi: z_k = H[y]_k, zeta_k = H[x]_k, and z = zeta theta holds
exactly for constant theta (both filters start at rest).  Prediction errors (39) eps_i = z - zeta theta_i are
integrated against zeta over the window T (40)::

    W = sum_{window} zeta^2 dt,    p_i = sum_{window} zeta eps_i dt,    theta* - theta_i = W^{-1} p_i

For a scalar theta, W^{-1} p_i = theta_LS - theta_i with theta_LS = sum zeta z / sum zeta^2, so each model's
parameter error follows from one LS estimate; model 0, the adapted estimate, uses its value now.  The estimated
Lyapunov values (41) are V_2i = P e^2 / 2 + (theta_LS - theta_i)^2 / (2 Gamma), and the controller switches to
the bank model j of least V_2i when V_2j - V_20 < -delta (42).

Models with their own regressors (``slip_target = "peak"``, beyond the paper).  Model i = (shape s_i, theta_i):
f_i = phi_{s_i} theta_i.  The measured side z does not depend on the model; each shape has its own filtered
regressor zeta_s, LS estimate theta_s = sum zeta_s z / sum zeta_s^2 and residual
R_s = (sum z^2 - (sum zeta_s z)^2 / sum zeta_s^2) / sum zeta_s^2 (mean square misfit of the best theta of that
shape, in theta^2 units).  The normalised prediction-error energy of model i over the window splits exactly::

    J_i = sum (z - zeta_s theta_i)^2 / sum zeta_s^2 = (theta_s - theta_i)^2 + R_s

and we take V_2i = P e^2 / 2 + J_i / (2 Gamma).  With one shape R is common to every model and cancels in
V_2i - V_20, so this is (41)-(42) exactly; with several it adds to each model the part of the data its shape
cannot explain.  For the model whose shape is the road's, R = 0 (noise-free) and J_i is the paper's
(theta* - theta_i)^2; every model keeps the paper's Lyapunov argument in its own regressor (the signs of
:mod:`ecu.core.slip_model` hold for any shape with g >= 0 on 0 <= lambda <= 1).  The departure from the paper: V
of a model whose shape is not the road's is not the Lyapunov function of the closed loop, only an upper estimate
of its misfit, so (46) holds across shapes only for switches to the road's shape.  How the controller decides
the surface from these numbers (shapes "in the running", clean windows, the excitation probe, the fallback to the
fixed target under noise) is in :class:`ecu.core.controller.AbsController` (``_switching``) and :mod:`ecu.core.peak_mode`.

Which data may move the switch (the paper's "if the estimation converges").  (42) is evaluated only when:

* the window is full (T of data since the estimator last started: W and p of (40) are sums over T; with a few
  samples one sample's error is the whole estimate);
* the data are consistent with one model: min_s R_s <= ``ls_spread_max``^2 -- a window holding both sides of a
  road change fits no constant theta, and switching on it gives the paper-violating cascade 0.9 -> 0.7 -> 0.5;
* the torque the ECU does not know cannot move theta_LS by more than ``ls_bias_max``.  With u = u_est + dT
  (dT: the applied torque minus the ECU's model, e.g. the driver's torque while the first commands are in flight),
  z = zeta theta + H[b dT_avg], so theta_LS - theta = sum zeta H[b dT] / sum zeta^2 and, H being a positive
  filter, |theta_LS - theta| <= sum |zeta| H[b |dT|] / sum zeta^2 =: the bias bound.  The controller supplies
  |dT| <= the spread of its actuator model over every delay in [0, command_delay_max]; the estimator filters and
  windows it with the data.  (The bias is -dT / (r F_z g(lambda)) per sample: large at small slip, at the onset.)
* theta_LS lies within ``ls_theta_margin`` of the projection set: no road has a negative or 3.0 peak.
* lost or late samples do not difference across the gap (``gap``); a non-finite input resets the estimator.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from math import exp, nan, sqrt

try:  # the compiled estimator (setup.py builds it where a C compiler is found; estimator_kernel.c)
    from ecu.core._native import estimator_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # run the Python reference (A/B runs, bisecting a difference)
    _kernel = None  # type: ignore[assignment]

# Rebuild the running window sums from the ring every this many pushes, so float drift stays bounded.
_RESUM_EVERY = 4096

#: Which estimator the controller runs: "compiled" (estimator_kernel.c) or "python" (PyParameterErrorEstimator).
KERNEL = "compiled" if _kernel is not None else "python"


def _plain_sum(xs: list[float]) -> float:
    """Left-to-right sum from 0.0: what ``sum`` does on Python 3.11 (3.12 compensates), and what the kernel does."""
    acc = 0.0
    for x in xs:
        acc += x
    return acc


class PyParameterErrorEstimator:
    """Filtered regressors (37) and the windowed least-squares estimates (40) of one or more shapes. Pure, preallocated.

    The reference: the compiled estimator (``ParameterErrorEstimator`` where ``KERNEL == "compiled"``) does the
    same operations in the same order, and is tested bit-identical to this one.

    ``n_shapes`` regressors share the measured side z.  After each :meth:`update`: ``theta_ls`` (shape 0),
    ``excitation`` (W of shape 0, 1/s), and per shape ``theta_all``, ``resid_all`` (R_s), ``bias_all`` (bias bound),
    ``exc_all`` (W_s).
    """

    __slots__ = ("_dt", "_alpha", "_n", "_k", "_zz", "_zy", "_zu", "_yy", "_idx", "_count", "_sum_zz",
                 "_sum_zy", "_sum_zu", "_sum_yy", "_pushes", "_zf", "_uf", "_zetaf", "_has_prev", "_slip_prev",
                 "_phi_prev", "_bu_prev", "_unc_prev", "_one", "excitation", "theta_ls", "theta_all", "resid_all",
                 "bias_all", "exc_all")

    def __init__(self, period_s: float, filter_a: float, window_samples: int, n_shapes: int = 1):
        self._dt = period_s
        self._alpha = exp(-filter_a * period_s)
        self._n = window_samples
        self._k = n_shapes
        self._zz = [[0.0] * window_samples for _ in range(n_shapes)]
        self._zy = [[0.0] * window_samples for _ in range(n_shapes)]
        self._zu = [[0.0] * window_samples for _ in range(n_shapes)]
        self._yy = [0.0] * window_samples
        self._sum_zz = [0.0] * n_shapes
        self._sum_zy = [0.0] * n_shapes
        self._sum_zu = [0.0] * n_shapes
        self._zetaf = [0.0] * n_shapes
        self._phi_prev = [0.0] * n_shapes
        self._one = [0.0]
        self.theta_all = [nan] * n_shapes
        self.resid_all = [nan] * n_shapes
        self.bias_all = [nan] * n_shapes
        self.exc_all = [0.0] * n_shapes
        self.reset()

    def reset(self) -> None:
        """Forget all data (filters at rest, empty window)."""
        for s in range(self._k):
            zz, zy, zu = self._zz[s], self._zy[s], self._zu[s]
            for i in range(self._n):
                zz[i] = zy[i] = zu[i] = 0.0
            self._sum_zz[s] = self._sum_zy[s] = self._sum_zu[s] = 0.0
            self._zetaf[s] = 0.0
            self._phi_prev[s] = 0.0
            self.theta_all[s] = self.resid_all[s] = self.bias_all[s] = nan
            self.exc_all[s] = 0.0
        yy = self._yy
        for i in range(self._n):
            yy[i] = 0.0
        self._idx = 0
        self._count = 0
        self._sum_yy = 0.0
        self._pushes = 0
        self._zf = 0.0
        self._uf = 0.0
        self._has_prev = False
        self._slip_prev = 0.0
        self._bu_prev = 0.0
        self._unc_prev = 0.0
        self.excitation = 0.0
        self.theta_ls = nan

    def gap(self) -> None:
        """Samples were lost: the next one starts a new difference (the window and filters are kept)."""
        self._has_prev = False

    def update(self, slip: float, phi: float, bu: float, bu_unc: float = 0.0) -> None:
        """One shape: add the sample of this period: slip (-), phi (1/s), b*u (1/s, u the torque modelled as
        applied), b*|dT| (1/s, bound on the torque error of that model)."""
        if self._k != 1:
            one = self._one
            one[0] = phi
            self.update_shapes(slip, one, bu, bu_unc)
            return
        # one shape (the paper's case): update_shapes unrolled, same arithmetic in the same order
        if self._has_prev:
            a = self._alpha
            b1 = 1.0 - a
            zf = a * self._zf + b1 * ((slip - self._slip_prev) / self._dt - 0.5 * (bu + self._bu_prev))
            uf = a * self._uf + b1 * 0.5 * (bu_unc + self._unc_prev)
            self._zf = zf
            self._uf = uf
            i = self._idx
            zetaf = self._zetaf
            zeta = a * zetaf[0] + b1 * 0.5 * (phi + self._phi_prev[0])
            zetaf[0] = zeta
            zz = zeta * zeta
            zy = zeta * zf
            zu = (zeta if zeta >= 0.0 else -zeta) * uf
            rz, ry, ru = self._zz[0], self._zy[0], self._zu[0]
            sz, sy, su = self._sum_zz, self._sum_zy, self._sum_zu
            sz[0] += zz - rz[i]
            sy[0] += zy - ry[i]
            su[0] += zu - ru[i]
            rz[i] = zz
            ry[i] = zy
            ru[i] = zu
            yy = zf * zf
            self._sum_yy += yy - self._yy[i]
            self._yy[i] = yy
            i += 1
            self._idx = 0 if i == self._n else i
            if self._count < self._n:
                self._count += 1
            self._pushes += 1
            if self._pushes >= _RESUM_EVERY:
                self._resum()
            szz = sz[0]
            exc = szz * self._dt
            self.exc_all[0] = exc
            self.excitation = exc
            if szz > 0.0:
                th = sy[0] / szz
                r = (self._sum_yy - sy[0] * th) / szz
                self.theta_all[0] = th
                self.theta_ls = th
                self.resid_all[0] = r if r > 0.0 else 0.0
                self.bias_all[0] = su[0] / szz
            else:
                self.theta_all[0] = self.resid_all[0] = self.bias_all[0] = self.theta_ls = nan
        self._has_prev = True
        self._slip_prev = slip
        self._bu_prev = bu
        self._unc_prev = bu_unc
        self._phi_prev[0] = phi

    def update_shapes(self, slip: float, phis: Sequence[float], bu: float, bu_unc: float = 0.0) -> None:
        """As :meth:`update` with one regressor per shape (``phis[s]``)."""
        if self._has_prev:
            a = self._alpha
            b1 = 1.0 - a
            y = (slip - self._slip_prev) / self._dt - 0.5 * (bu + self._bu_prev)
            zf = a * self._zf + b1 * y
            uf = a * self._uf + b1 * 0.5 * (bu_unc + self._unc_prev)
            self._zf = zf
            self._uf = uf
            i = self._idx
            zetaf = self._zetaf
            prev = self._phi_prev
            for s in range(self._k):
                zeta = a * zetaf[s] + b1 * 0.5 * (phis[s] + prev[s])
                zetaf[s] = zeta
                zz = zeta * zeta
                zy = zeta * zf
                zu = (zeta if zeta >= 0.0 else -zeta) * uf
                rz, ry, ru = self._zz[s], self._zy[s], self._zu[s]
                self._sum_zz[s] += zz - rz[i]
                self._sum_zy[s] += zy - ry[i]
                self._sum_zu[s] += zu - ru[i]
                rz[i] = zz
                ry[i] = zy
                ru[i] = zu
            yy = zf * zf
            self._sum_yy += yy - self._yy[i]
            self._yy[i] = yy
            i += 1
            self._idx = 0 if i == self._n else i
            if self._count < self._n:
                self._count += 1
            self._pushes += 1
            if self._pushes >= _RESUM_EVERY:
                self._resum()
            self._fit()
        self._has_prev = True
        self._slip_prev = slip
        self._bu_prev = bu
        self._unc_prev = bu_unc
        prev = self._phi_prev
        for s in range(self._k):
            prev[s] = phis[s]

    def _resum(self) -> None:
        self._pushes = 0
        for s in range(self._k):
            self._sum_zz[s] = _plain_sum(self._zz[s])
            self._sum_zy[s] = _plain_sum(self._zy[s])
            self._sum_zu[s] = _plain_sum(self._zu[s])
        self._sum_yy = _plain_sum(self._yy)

    def _fit(self) -> None:
        dt = self._dt
        syy = self._sum_yy
        for s in range(self._k):
            szz = self._sum_zz[s]
            self.exc_all[s] = szz * dt
            if szz > 0.0:
                szy = self._sum_zy[s]
                th = szy / szz
                r = (syy - szy * th) / szz
                self.theta_all[s] = th
                self.resid_all[s] = r if r > 0.0 else 0.0
                self.bias_all[s] = self._sum_zu[s] / szz
            else:
                self.theta_all[s] = self.resid_all[s] = self.bias_all[s] = nan
        self.excitation = self.exc_all[0]
        self.theta_ls = self.theta_all[0]

    @property
    def window_full(self) -> bool:
        """True once T worth of samples has been collected since the last reset."""
        return self._count == self._n

    def spread(self, shape: int = 0) -> float:
        """sqrt(R_s): RMS misfit of the best theta of ``shape`` over the window, in theta units."""
        r = self.resid_all[shape]
        return sqrt(r) if r == r else nan


if _kernel is not None:
    class ParameterErrorEstimator(_kernel.ParameterErrorEstimatorCore):
        """:class:`PyParameterErrorEstimator`, its update compiled (estimator_kernel.c); bit-identical to it."""

        __slots__ = ()

        def __init__(self, period_s: float, filter_a: float, window_samples: int, n_shapes: int = 1):
            super().__init__(period_s, exp(-filter_a * period_s), window_samples, n_shapes)

        def spread(self, shape: int = 0) -> float:
            """sqrt(R_s): RMS misfit of the best theta of ``shape`` over the window, in theta units."""
            r = self.resid_all[shape]
            return sqrt(r) if r == r else nan
else:  # pragma: no cover - depends on the install
    ParameterErrorEstimator = PyParameterErrorEstimator  # type: ignore[misc]


def lyapunov_estimates(error: float, theta_hat: float, theta_ls: float, models: tuple[float, ...], p: float,
                       gamma: float, out: list[float]) -> None:
    """Fill ``out`` with V_20 (adapted estimate) then V_2i for each bank model, eq. (41) terms (one shape)."""
    ve = 0.5 * p * error * error
    k = 0.5 / gamma
    d = theta_ls - theta_hat
    out[0] = ve + k * d * d
    for i, m in enumerate(models, start=1):
        d = theta_ls - m
        out[i] = ve + k * d * d


def select_model(v_est: list[float], delta: float, allowed: list[bool] | None = None) -> int:
    """Index j >= 1 of the bank model to switch to by (42), or 0 for no switch.

    j is the bank model of least estimated V (among ``allowed`` ones, when given); switch only if
    V_2j - V_20 < -delta.
    """
    best = 0
    best_v = 0.0
    for i in range(1, len(v_est)):
        if allowed is not None and not allowed[i]:
            continue
        v = v_est[i]
        if best == 0 or v < best_v:
            best_v = v
            best = i
    return best if best and best_v - v_est[0] < -delta else 0
