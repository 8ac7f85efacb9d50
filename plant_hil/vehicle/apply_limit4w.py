"""The best stop this driver's brake application allows: the physical limit with the pressure build-up in it.

``limit4w`` puts every wheel at its peak friction from the first instant of braking.  No ABS can do that: the
driver's pedal ramps the master-cylinder pressure (``pedal_rate_barps`` up to ``pedal_target_bar``) and each wheel's
pressure follows it through the modulator (first-order lag ``tau_s``, build / dump rate limits), so in the first
~0.15 s of a panic stop the brakes cannot yet transmit the road's peak force.  Here every wheel ``i`` transmits, at
each control period, the lesser of

* its peak friction force ``mu_i F_z,i(a)`` (the dynamic load of ``limit4w``), and
* what its unmodulated brake pressure ``p_i(t)`` (the command equal to the master-cylinder pressure, the fastest
  any ABS can build) brings to the road: ``(min(gain_i p_i, torque_max) - J a / r) / r``, the brake torque less
  what decelerates the wheel's own inertia with the car,

with the same road pieces as ``limit4w`` (surface changes in time since braking started or by distance, the rear
wheels a wheelbase after the front ones).  The deceleration solves ``a = sum_i F_i(a) / m`` (a fixed point: the
load transfer moves little force per m/s^2), integrated period by period.  The ratio of a stop to this bound is
the ABS's own loss; the ratio of this bound to ``limit4w``'s is the brake application's.  As ``limit4w`` it has no
drag and no rolling resistance, so both stay bounds the model's stop cannot beat.
"""

from __future__ import annotations

import math

from plant_hil.vehicle.limit4w import _index, _wheel_segments, limit_stop4w
from plant_hil.vehicle.scenario4w import FourWheelScenario

#: fixed-point iterations of a = sum F_i(a) / m per period: the map contracts by ~h mu / L < 0.3 per iteration
_ITERATIONS = 30


def apply_limit_stop4w(scenario: FourWheelScenario, closed_form: bool = True) -> tuple[float, float]:
    """(stopping distance m, stopping time s) from the braking start, with the driver's pressure build-up;
    ``closed_form=False`` integrates period by period to standstill (what the closed-form end is checked on)."""
    ch, br, mo, dr = scenario.chassis, scenario.brake, scenario.modulator, scenario.driver
    dt = float(scenario.run.control_period_s)
    m, g, h, wb = ch.mass_kg, ch.gravity_mps2, ch.cog_height_m, ch.wheelbase_m
    r, j = ch.wheel_radius_m, ch.wheel_inertia_kgm2
    gains = br.gains_nm_per_bar()
    beta = 1.0 if mo.tau_s == 0.0 else 1.0 - math.exp(-dt / mo.tau_s)
    bstep, dstep = mo.build_rate_barps * dt, mo.dump_rate_barps * dt
    wheels = _wheel_segments(scenario, "peak")
    # once every wheel's pressure has settled at the driver's target, a wheel whose brake then outweighs its peak
    # friction on every piece of its road at the most load it can carry (the front: the static load plus the
    # transfer at g times the road's highest mu; the rear: its static load, which braking only lowers) is
    # friction-limited for the rest of the stop: the rest is limit4w's closed form from there
    mu_top = max(max(w[3]) for w in wheels)
    fz_top = (m * g * (ch.cog_to_rear_axle_m + mu_top * h) / wb / 2.0, m * g * ch.cog_to_front_axle_m / wb / 2.0)
    saturates = all((min(gains[i] * dr.pedal_target_bar, br.torque_max_nm) - j * g * mu_top / r) / r
                    >= max(wheels[i][3]) * fz_top[i >> 1] for i in range(4))
    fz_static = tuple(m * g * (ch.cog_to_rear_axle_m if i < 2 else ch.cog_to_front_axle_m) / wb / 2.0
                      for i in range(4))
    v = float(scenario.run.initial_speed_mps)
    x = t = 0.0
    pw = [0.0] * 4
    a = 0.0
    n_max = int(math.ceil(scenario.run.max_time_s / dt)) + 1
    for k in range(n_max):
        pmc = min(dr.pedal_target_bar, dr.pedal_rate_barps * k * dt)
        for i in range(4):
            dp = beta * (pmc - pw[i])
            dp = bstep if dp > bstep else (-dstep if dp < -dstep else dp)
            pw[i] = min(max(pw[i] + dp, 0.0), pmc)
        if closed_form and saturates and pmc >= dr.pedal_target_bar and all(dr.pedal_target_bar - p < 1e-9 for p in pw):
            return limit_stop4w(scenario, "peak", (t, x, v))
        mus = []
        for by_time, off, starts, frics in wheels:
            mus.append(frics[_index(starts, t if by_time else x - off)])
        for _ in range(_ITERATIONS):
            shift = m * a * h / wb / 2.0  # per wheel: the front gains, the rear loses
            force = 0.0
            for i in range(4):
                fz = max(fz_static[i] + shift if i < 2 else fz_static[i] - shift, 0.0)
                brake = (min(gains[i] * pw[i], br.torque_max_nm) - j * a / r) / r
                force += max(0.0, min(mus[i] * fz, brake))
            a_new = force / m
            if abs(a_new - a) < 1e-12:
                a = a_new
                break
            a = a_new
        if a > 0.0 and v <= a * dt:
            return x + v * v / (2.0 * a), t + v / a
        x += v * dt - 0.5 * a * dt * dt
        v -= a * dt
        t += dt
    return math.inf, math.inf  # the brakes never stop the car within the run's max_time_s


def apply_limit_report4w(scenario: FourWheelScenario, stop_distance_m: float | None,
                         limit_stop_m: float) -> dict:
    """The bound with the pressure build-up, our stop over it (the ABS's loss) and it over the peak-friction limit
    (the brake application's); None where there is no stop."""
    dist, time_s = apply_limit_stop4w(scenario)
    finite = math.isfinite(dist) and dist > 0.0
    return {"apply_limit_stop_m": dist if finite else None, "apply_limit_stop_time_s": time_s if finite else None,
            "ratio_to_apply_limit": (float(stop_distance_m) / dist if finite and stop_distance_m is not None
                                     else None),
            "apply_limit_ratio_to_limit": dist / limit_stop_m if finite and limit_stop_m > 0 else None}


__all__ = ["apply_limit_report4w", "apply_limit_stop4w"]
