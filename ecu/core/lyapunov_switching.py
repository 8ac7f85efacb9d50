r"""Estimated Lyapunov values of the model bank and the switching rule, eqs. (37)-(42).

Linear parametric model (37).  The plant lambda' = phi theta + b u is integrated over one control period with the
trapezoidal rule, which gives the discrete regression::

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
"""

from __future__ import annotations

from math import exp, nan

# Rebuild the running window sums from the ring every this many pushes, so float drift stays bounded.
_RESUM_EVERY = 4096


class ParameterErrorEstimator:
    """Filtered regressors (37) and the windowed least-squares estimate of theta (40). Pure, preallocated."""

    __slots__ = ("_dt", "_alpha", "_n", "_zz", "_zy", "_idx", "_count", "_sum_zz", "_sum_zy", "_pushes",
                 "_zf", "_zetaf", "_has_prev", "_slip_prev", "_phi_prev", "_bu_prev", "excitation", "theta_ls")

    def __init__(self, period_s: float, filter_a: float, window_samples: int):
        self._dt = period_s
        self._alpha = exp(-filter_a * period_s)
        self._n = window_samples
        self._zz = [0.0] * window_samples
        self._zy = [0.0] * window_samples
        self.reset()

    def reset(self) -> None:
        """Forget all data (filters at rest, empty window)."""
        for i in range(self._n):
            self._zz[i] = 0.0
            self._zy[i] = 0.0
        self._idx = 0
        self._count = 0
        self._sum_zz = 0.0
        self._sum_zy = 0.0
        self._pushes = 0
        self._zf = 0.0
        self._zetaf = 0.0
        self._has_prev = False
        self._slip_prev = 0.0
        self._phi_prev = 0.0
        self._bu_prev = 0.0
        self.excitation = 0.0
        self.theta_ls = nan

    def gap(self) -> None:
        """Samples were lost: the next one starts a new difference (the window and filters are kept)."""
        self._has_prev = False

    def update(self, slip: float, phi: float, bu: float) -> None:
        """Add the sample of this period: slip (-), phi (1/s), b*u (1/s, u the torque applied over it)."""
        if self._has_prev:
            y = (slip - self._slip_prev) / self._dt - 0.5 * (bu + self._bu_prev)
            x = 0.5 * (phi + self._phi_prev)
            a = self._alpha
            zf = a * self._zf + (1.0 - a) * y
            zetaf = a * self._zetaf + (1.0 - a) * x
            self._zf = zf
            self._zetaf = zetaf
            self._push(zetaf * zetaf, zetaf * zf)
        self._has_prev = True
        self._slip_prev = slip
        self._phi_prev = phi
        self._bu_prev = bu

    def _push(self, zz: float, zy: float) -> None:
        i = self._idx
        self._sum_zz += zz - self._zz[i]
        self._sum_zy += zy - self._zy[i]
        self._zz[i] = zz
        self._zy[i] = zy
        i += 1
        self._idx = 0 if i == self._n else i
        if self._count < self._n:
            self._count += 1
        self._pushes += 1
        if self._pushes >= _RESUM_EVERY:
            self._pushes = 0
            self._sum_zz = sum(self._zz)
            self._sum_zy = sum(self._zy)
        self.excitation = self._sum_zz * self._dt
        self.theta_ls = self._sum_zy / self._sum_zz if self._sum_zz > 0.0 else nan

    @property
    def window_full(self) -> bool:
        """True once T worth of samples has been collected."""
        return self._count == self._n


def lyapunov_estimates(error: float, theta_hat: float, theta_ls: float, models: tuple[float, ...], p: float,
                       gamma: float, out: list[float]) -> None:
    """Fill ``out`` with V_20 (adapted estimate) then V_2i for each bank model, eq. (41) terms."""
    ve = 0.5 * p * error * error
    k = 0.5 / gamma
    d = theta_ls - theta_hat
    out[0] = ve + k * d * d
    for i, m in enumerate(models, start=1):
        d = theta_ls - m
        out[i] = ve + k * d * d


def select_model(v_est: list[float], delta: float) -> int:
    """Index j >= 1 of the bank model to switch to by (42), or 0 for no switch.

    j is the bank model of least estimated V; switch only if V_2j - V_20 < -delta.
    """
    best = 1
    best_v = v_est[1]
    for i in range(2, len(v_est)):
        if v_est[i] < best_v:
            best_v = v_est[i]
            best = i
    return best if best_v - v_est[0] < -delta else 0
