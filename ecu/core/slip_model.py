r"""The ABS slip dynamics in the paper's form (1)-(3), n = 1, with the signs derived here.

Quarter car (paper eqs. 50-51, with the typo in (50) fixed: friction, not the vertical load, decelerates the car)::

    m dv/dt = -F_x,     J dw/dt = r F_x - T_b,     F_x = F_z mu(lambda),   lambda = (v - w r) / v

Differentiating lambda (v > 0, w >= 0) gives eq. (52) exactly::

    dlambda/dt = -(1/v) [ (1 - lambda)/m + r^2/J ] F_z mu(lambda)  +  r/(J v) T_b

With mu = theta * g(lambda) (Magic Formula with D = theta = mu_H, Assumption 2) this is
``dlambda/dt = phi(lambda, v) theta + b(v) u`` with u = T_b and

    phi(lambda, v) = -(F_z / v) [ (1 - lambda)/m + r^2/J ] g(lambda)    (<= 0 for 0 <= lambda <= 1)
    b(v)           =  r / (J v)                                           (> 0)

Error dynamics.  With e = lambda_d - lambda (eq. 6), lambda_d constant, and u = u_a + u_s,
u_a = (1/b)(-phi theta_hat + lambda_1 e) (eq. 13)::

    de/dt = -lambda_1 e - phi theta_tilde - b u_s - d,      theta_tilde = theta - theta_hat

(the ABS form of eq. 28: b multiplies u_s, and phi theta_tilde carries no 1/b).  With
V2 = P e^2 / 2 + theta_tilde^2 / (2 Gamma) (eq. 29 without its 1/b: b = r/(J v) varies with speed, so it cannot
sit in a Lyapunov function) the law theta_hat' = -Gamma P e phi (eq. 32) cancels the cross term::

    dV2/dt = -(Q/2) e^2 - P b e u_s - P e d

and u_s = I* sgn(e) [...] with sgn(a) = +1 for a >= 0 and -1 for a < 0 (the paper's "0 for a < 0" is a typo: it
would leave the supervisor unable to release the brake) makes e u_s >= 0, so dV2/dt <= -(Q/2) e^2 - P e d.

Physical check of the sign: theta_tilde > 0 (road grippier than believed) drives de/dt > 0 (slip falls below
target); then e > 0 and phi < 0 make theta_hat' > 0: the estimate rises towards the road.
"""

from __future__ import annotations

from math import atan, pi, sin, tan


def mf_shape(slip: float, b: float, c: float, e: float) -> float:
    """Normalised Magic Formula g(lambda) = sin(C atan(B l - E (B l - atan(B l)))), peak 1 (D = 1)."""
    bl = b * slip
    return sin(c * atan(bl - e * (bl - atan(bl))))


def regressor(slip: float, speed_mps: float, g: float, normal_load_n: float, mass_kg: float,
              wheel_inertia_kgm2: float, wheel_radius_m: float) -> float:
    """phi(lambda, v) in 1/s: dlambda/dt = phi * mu_H + b * T_b (eq. 52); g is the normalised friction."""
    return -(normal_load_n / speed_mps) * ((1.0 - slip) / mass_kg
                                          + wheel_radius_m * wheel_radius_m / wheel_inertia_kgm2) * g


def input_gain(speed_mps: float, wheel_inertia_kgm2: float, wheel_radius_m: float) -> float:
    """b(v) = r / (J v) in 1/(N m s): the brake torque's effect on dlambda/dt (eq. 52)."""
    return wheel_radius_m / (wheel_inertia_kgm2 * speed_mps)


def slip_of(wheel_speed_radps: float, speed_mps: float, wheel_radius_m: float, speed_floor_mps: float) -> float:
    """Longitudinal slip (v - w r) / v, with the denominator floored so it stays defined near standstill."""
    return (speed_mps - wheel_speed_radps * wheel_radius_m) / max(speed_mps, speed_floor_mps)


def peak_slip(b: float, c: float, e: float) -> float:
    """Slip at the peak of g(lambda) = sin(C atan(phi)), phi = B l - E (B l - atan(B l)), for 0 < lambda <= 1.

    For E <= 1, phi is increasing in lambda (dphi/dl = B (1 - E) + E B / (1 + (B l)^2) > 0), so g peaks where
    C atan(phi) = pi / 2, i.e. phi = tan(pi / (2 C)); found by bisection.  With C <= 1 the curve never turns over
    below lambda = 1: the peak is at 1.  Called at configuration time, not in the loop.
    """
    if c <= 1.0:
        return 1.0
    target = tan(pi / (2.0 * c))

    def inner(lam: float) -> float:
        bl = b * lam
        return bl - e * (bl - atan(bl))

    if inner(1.0) <= target:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if inner(mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
