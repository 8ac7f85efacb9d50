"""The physical limit of a four-wheel stop: every wheel at its road's peak friction under its dynamic load.

With the quasi-static pitch load transfer of the model (F_z,front = m (g b + a h) / L, F_z,rear = m (g a_f - a h) / L
for a deceleration a > 0, each axle's load shared equally left and right on a straight stop), the deceleration
when every wheel i works at its peak mu_i solves a = sum_i mu_i F_z,i(a) / m, which is linear in a:

    a = g (mu_f b + mu_r a_f) / (L - h (mu_f - mu_r)),   mu_f, mu_r = mean peak of each axle's two wheels

(a_f the CoG to front-axle distance, b to the rear). While no wheel's surface changes this is constant, so the
stop integrates exactly piece by piece: a piece ends at the next surface change of any wheel (a time since
braking started, or a distance: the front wheels reach a distance boundary when the car has travelled it, the rear
wheels a wheelbase later) or at standstill. ``friction="locked"`` uses mu(lambda = 1) instead of the peak: the
yardstick of a stop on locked wheels.
"""

from __future__ import annotations

import math

from plant_hil.vehicle.physical_limit import peak_friction
from plant_hil.vehicle.scenario4w import FourWheelScenario
from plant_hil.vehicle.tyre import mu as mf_mu

FRICTIONS = ("peak", "locked")


def _friction(shape, friction: str) -> float:
    if friction == "peak":
        return peak_friction(shape)[0]
    return mf_mu(1.0, shape.b, shape.c, shape.d, shape.e)


def deceleration_mps2(mu_wheels: tuple[float, float, float, float], scenario: FourWheelScenario) -> float:
    """Deceleration (m/s^2, > 0) with wheel i at friction ``mu_wheels[i]`` (FL FR RL RR) under its dynamic load."""
    ch = scenario.chassis
    mu_f = 0.5 * (mu_wheels[0] + mu_wheels[1])
    mu_r = 0.5 * (mu_wheels[2] + mu_wheels[3])
    wb = ch.wheelbase_m
    den = wb - ch.cog_height_m * (mu_f - mu_r)
    if den <= 0.0:
        raise ValueError("cog_height_m: the rear axle would lift (L <= h (mu_f - mu_r))")
    a = ch.gravity_mps2 * (mu_f * ch.cog_to_rear_axle_m + mu_r * ch.cog_to_front_axle_m) / den
    if a * ch.cog_height_m > ch.gravity_mps2 * ch.cog_to_front_axle_m:  # F_z,rear < 0: the car would tip
        raise ValueError("cog_height_m: the rear axle would lift at this deceleration")
    return a


def _wheel_segments(scenario: FourWheelScenario, friction: str):
    """Per wheel: (by_time, offset m, starts, frictions)."""
    out = []
    for i in range(4):
        prof = scenario.road.side_of_wheel(i)
        out.append((prof.by == "time", 0.0 if i < 2 else scenario.chassis.wheelbase_m,
                    [s.start for s in prof.segments], [_friction(s.shape, friction) for s in prof.segments]))
    return out


def _index(starts: list[float], pos: float) -> int:
    """Segment in force at ``pos``; a boundary reached to rounding (1e-9 s or m) counts as passed."""
    i = 0
    while i + 1 < len(starts) and starts[i + 1] <= pos + 1e-9:
        i += 1
    return i


def limit_stop4w(scenario: FourWheelScenario, friction: str = "peak",
                 start: tuple[float, float, float] | None = None) -> tuple[float, float]:
    """(stopping distance m, stopping time s) from the braking start at ``scenario.run.initial_speed_mps``, or from
    ``start`` = (time since braking started s, distance m, speed m/s) of a stop already under way."""
    if friction not in FRICTIONS:
        raise ValueError(f"friction: one of {FRICTIONS}, got {friction!r}")
    if start is None:
        t, x, v = 0.0, 0.0, float(scenario.run.initial_speed_mps)
    else:
        t, x, v = (float(q) for q in start)
    wheels = _wheel_segments(scenario, friction)
    bound = 4 * sum(len(w[2]) for w in wheels) + 4
    for _ in range(bound):
        mus = []
        next_t = math.inf  # time to the next surface change of any wheel
        for by_time, off, starts, frics in wheels:
            pos = t if by_time else x - off
            i = _index(starts, pos)
            mus.append(frics[i])
            if by_time and i + 1 < len(starts):
                next_t = min(next_t, starts[i + 1] - t)
        a = deceleration_mps2((mus[0], mus[1], mus[2], mus[3]), scenario)
        # distance boundaries: the time to travel dx at v - a t: t = (v - sqrt(v^2 - 2 a dx)) / a
        for by_time, off, starts, _ in wheels:
            if by_time:
                continue
            i = _index(starts, x - off)
            if i + 1 < len(starts):
                dx = starts[i + 1] + off - x
                disc = v * v - 2.0 * a * dx
                if disc > 0.0:
                    next_t = min(next_t, (v - math.sqrt(disc)) / a)
        t_stop = v / a
        if next_t >= t_stop:
            return x + v * v / (2.0 * a), t + t_stop
        dt = max(next_t, 0.0)
        x += v * dt - 0.5 * a * dt * dt
        v -= a * dt
        t += dt
    raise AssertionError("unreachable: each piece passes a surface change")  # pragma: no cover


def limit_stop_distance4w_m(scenario: FourWheelScenario) -> float:
    """Stopping distance of the ideal four-channel brake on ``scenario``'s road, in metres."""
    return limit_stop4w(scenario)[0]


def limit_report4w(scenario: FourWheelScenario, stop_distance_m: float | None) -> dict:
    """The limit and our distance as a ratio to it (None if we did not stop); the quarter-car report's key names
    (limit_stop_distance_m, stop_distance_ratio_to_limit) carry the same values."""
    dist, time_s = limit_stop4w(scenario)
    locked, _ = limit_stop4w(scenario, "locked")
    ratio = None if stop_distance_m is None or dist <= 0 else float(stop_distance_m) / dist
    return {"physical_limit_stop_m": dist, "physical_limit_stop_time_s": time_s, "ratio_to_limit": ratio,
            "locked_wheel_stop_m": locked, "limit_stop_distance_m": dist, "stop_distance_ratio_to_limit": ratio}


__all__ = ["FRICTIONS", "deceleration_mps2", "limit_report4w", "limit_stop4w", "limit_stop_distance4w_m"]
