"""Certainty-equivalence control (12)-(14) and the projected adaptive law (34)-(35), scalar theta = mu_H.

Signs as derived in :mod:`ecu.core.slip_model` (e = lambda_d - lambda).
"""

from __future__ import annotations


def adaptation_rate(error: float, phi: float, p: float, gamma: float) -> float:
    """d theta_hat / dt = -Gamma P e phi (eq. 32 / 34), in 1/s."""
    return -gamma * p * error * phi


def project(theta_hat: float, rate: float, dt_s: float, theta_min: float, theta_max: float) -> float:
    """One Euler step of the projected law (34)-(35) onto the convex set [theta_min, theta_max].

    For a scalar, (35) removes the outward component of the update on the boundary; in discrete time that is
    the Euclidean projection (clipping) of the Euler step.  Projection onto a convex set holding theta* never
    increases |theta* - theta_hat|, so V2 keeps its non-increase.
    """
    theta = theta_hat + dt_s * rate
    if theta > theta_max:
        return theta_max
    if theta < theta_min:
        return theta_min
    return theta


def adaptive_control(error: float, phi: float, b: float, theta_hat: float, lambda_1: float) -> float:
    """u_a = (1/b) (-phi theta_hat + lambda_1 e), eq. (13) with dy_d/dt = 0; N m."""
    return (-phi * theta_hat + lambda_1 * error) / b


def supervisory_control(error: float, u_a: float, phi: float, b: float, p: float, v_c: float,
                        lambda_1: float, theta_max: float, d_m: float) -> float:
    """u_s of eq. (14), N m: zero while V1 = P e^2/2 <= V_c, else sgn(e) [|u_a| + (f^U + |lambda_1 e| + d_m)/b].

    f^U = |phi| M_theta bounds |f| = |phi theta| (Assumption 1); sgn(a) = +1 for a >= 0, -1 for a < 0.
    """
    if 0.5 * p * error * error <= v_c:
        return 0.0
    magnitude = abs(u_a) + (abs(phi) * theta_max + abs(lambda_1 * error) + d_m) / b
    return magnitude if error >= 0.0 else -magnitude
