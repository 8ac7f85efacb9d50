"""The four-wheel (two-track) vehicle for straight-line braking: body, tyres, brakes, modulators, driver, sensors.

Body: a rigid body in the road plane (longitudinal speed v_x, lateral speed v_y, yaw rate r in the body frame;
heading psi and lateral offset y on the road), pitch and roll only through quasi-static load transfer:
F_z,front = m (g b - a_x h) / L, F_z,rear = m (g a + a_x h) / L, and per axle +-m a_y h s_axle / track (s_axle the
axle's static load share), with a_x, a_y the body's accelerations of the previous substep.

Tyres: the road's Magic Formula under each wheel on the combined slip vector (lambda, k_y sigma_y), the force
against it (TyreParams), so a locked wheel slides and loses its lateral force.

Wheels: J w' = r F_l - T_b, T_b = gain(axle) p_i, w >= 0; the step is linearly implicit in w (the wheel mode gets
stiff as v -> 0: its time constant is J v / (r^2 dF/dlambda)), with the wheel's change of speed over ground in
its right-hand side; the body step explicit, as the quarter car does. The substep loop runs compiled
(four_wheel_kernel.c, bit-identical) where it was built, else ``integrate_py``.

Modulator: p_i tracks the command through a first-order lag with build / dump rate limits, within
[0, master-cylinder pressure]; no valid command (None) passes the master-cylinder pressure through.

Time: ``time_s`` counts from the run start; the pedal starts at ``braking_started_s`` (>= 1 s of unbraked rolling);
road segments by time count from the braking start, by distance from where the front wheels were then (the rear
wheels reach a boundary a wheelbase later). Every attribute describes the state at ``time_s``.
"""

from __future__ import annotations

import os
from array import array
from collections.abc import Sequence
from math import cos, exp, inf, isfinite, sin

import numpy as np

from plant_hil.vehicle.four_wheel_config import WHEELS
from plant_hil.vehicle.four_wheel_step import (  # the state layout and the Python reference step
    S_AX,
    S_AY,
    S_BETA,
    S_BRAKING,
    S_BSTEP,
    S_CD,
    S_DSTEP,
    S_FLOOR,
    S_FZF0,
    S_FZR0,
    S_H,
    S_IZ,
    S_J,
    S_M,
    S_N,
    S_PITCH,
    S_PMC,
    S_PSI,
    S_R,
    S_ROLLF,
    S_ROLLR,
    S_SD,
    S_STOP,
    S_STOP_T,
    S_STOPPED,
    S_T,
    S_TMAX,
    S_VX,
    S_VY,
    S_X,
    S_Y,
    ST_SIZE,
    SURF_STRIDE,
    integrate_py,
)
from plant_hil.vehicle.scenario4w import FourWheelScenario

try:  # the compiled substep loop (setup.py builds it where a C compiler is found)
    from plant_hil.vehicle._native import four_wheel_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None
if os.environ.get("ABS_HIL_KERNELS") == "python":  # run the Python reference (A/B runs, bisecting a difference)
    _kernel = None

#: Which substep loop the vehicle runs: "compiled" (four_wheel_kernel.c) or "python" (integrate_py).
KERNEL = "compiled" if _kernel is not None else "python"

#: scalar trace columns, then the per-wheel groups (suffixed _fl _fr _rl _rr)
SCALAR_COLUMNS = ("time_s", "vehicle_speed_mps", "lateral_speed_mps", "yaw_rate_true_radps", "heading_rad",
                  "lateral_offset_m", "distance_m", "accel_x_true_mps2", "accel_y_true_mps2", "steering_angle_rad",
                  "master_pressure_bar", "fallback_active", "braking")
WHEEL_GROUPS = ("wheel_speed_true_radps", "pressure_cmd_bar", "wheel_pressure_bar", "slip_true", "mu_true",
                "normal_load_n", "force_long_n")
COLUMNS = SCALAR_COLUMNS + tuple(f"{g}_{w}" for g in WHEEL_GROUPS for w in WHEELS)
_NCOL = len(COLUMNS)

_NOISE_BLOCK = 1024  # sensor draws generated at once (8 per measure), seeded


class _WheelRoad:
    """The segment in force under one wheel, looked up only when the wheel leaves the last one found."""

    __slots__ = ("by_time", "offset_m", "starts", "consts", "arrays", "idx", "lo", "hi")

    def __init__(self, profile, offset_m: float, cornering_stiffness: float):
        self.by_time = profile.by == "time"
        self.offset_m = offset_m
        self.starts = [seg.start for seg in profile.segments]
        self.consts = []
        for seg in profile.segments:
            s = seg.shape
            # (b, c, d, e, b (1 - e), e b, d c, k_y): the Magic Formula's factors that do not change in a segment
            self.consts.append((s.b, s.c, s.d, s.e, s.b * (1.0 - s.e), s.e * s.b, s.d * s.c,
                                cornering_stiffness / (s.b * s.c)))
        self.arrays = [array("d", c) for c in self.consts]
        self.idx = -1
        self.lo = self.hi = 0.0

    def at(self, since_brake_s: float, distance_m: float) -> int:
        """Index of the segment in force (the wheel's position: time since braking, or its distance)."""
        pos = since_brake_s if self.by_time else distance_m - self.offset_m
        if self.lo <= pos < self.hi:
            return self.idx
        st = self.starts
        i = 0
        while i + 1 < len(st) and st[i + 1] <= pos:
            i += 1
        self.idx = i
        self.lo = st[i] if i > 0 else -inf
        self.hi = st[i + 1] if i + 1 < len(st) else inf
        return i


def _state_property(index: int, doc: str) -> property:
    return property(lambda self: self._st[index], doc=doc)


class FourWheelVehicle:
    """One four-wheel braking run; call :meth:`measure` then :meth:`apply` once per control period."""

    speed_mps = _state_property(S_VX, "longitudinal speed of the CoG (body frame), m/s")
    lateral_speed_mps = _state_property(S_VY, "lateral speed of the CoG (body frame, left +), m/s")
    yaw_rate_true_radps = _state_property(S_R, "yaw rate (counter-clockwise +), rad/s")
    heading_rad = _state_property(S_PSI, "heading against the lane (left +), rad")
    lateral_offset_m = _state_property(S_Y, "lateral offset of the CoG from the lane (left +), m")
    distance_m = _state_property(S_X, "distance travelled since braking started, m")
    accel_x_true_mps2 = _state_property(S_AX, "longitudinal acceleration (specific force, body frame), m/s^2")
    accel_y_true_mps2 = _state_property(S_AY, "lateral acceleration (specific force, body frame), m/s^2")
    master_pressure_bar = _state_property(S_PMC, "master-cylinder pressure, bar")

    def __init__(self, scenario: FourWheelScenario):
        sc = scenario
        ch, br, mo, ty, dr, se, run = (sc.chassis, sc.brake, sc.modulator, sc.tyre, sc.driver, sc.sensor, sc.run)
        self.scenario = sc
        self.period_s = run.control_period_s
        h = run.control_period_s / run.vehicle_substeps
        self.braking_started_s = dr.brake_start_s
        self.max_periods = int(round((dr.brake_start_s + run.max_time_s) / run.control_period_s)) + 1
        self.k = 0
        a, b, L = ch.cog_to_front_axle_m, ch.cog_to_rear_axle_m, ch.wheelbase_m
        fzf0, fzr0 = ch.static_axle_loads_n()
        st = self._st = array("d", bytes(8 * ST_SIZE))
        st[S_VX] = run.initial_speed_mps
        st[S_STOP_T] = inf  # since braking started
        st[S_H] = h
        st[S_N] = float(run.vehicle_substeps)
        st[S_M], st[S_IZ], st[S_J] = ch.mass_kg, ch.yaw_inertia_kgm2, ch.wheel_inertia_kgm2
        st[S_TMAX] = br.torque_max_nm
        st[S_BETA] = 1.0 if mo.tau_s == 0.0 else 1.0 - exp(-h / mo.tau_s)
        st[S_BSTEP] = mo.build_rate_barps * h
        st[S_DSTEP] = mo.dump_rate_barps * h
        st[S_FLOOR], st[S_STOP] = ch.slip_speed_floor_mps, ch.stop_speed_mps
        st[S_FZF0], st[S_FZR0] = 0.5 * fzf0, 0.5 * fzr0  # per wheel
        st[S_PITCH] = 0.5 * ch.mass_kg * ch.cog_height_m / L  # per-wheel load shift per m/s^2 of a_x
        st[S_ROLLF] = ch.mass_kg * ch.cog_height_m * (b / L) / ch.track_front_m  # side shift per m/s^2 of a_y
        st[S_ROLLR] = ch.mass_kg * ch.cog_height_m * (a / L) / ch.track_rear_m
        gains = br.gains_nm_per_bar()
        radii = [ch.wheel_radius_m * s for s in ch.tyre_radius_scale]
        xs = (a, a, -b, -b)
        ys = (0.5 * ch.track_front_m, -0.5 * ch.track_front_m, 0.5 * ch.track_rear_m, -0.5 * ch.track_rear_m)
        self._geo = [(xs[i], ys[i], radii[i], gains[i]) for i in range(4)]
        self._geo_a = array("d", [v for g in self._geo for v in g])
        # driver
        self._p_target, self._p_rate = dr.pedal_target_bar, dr.pedal_rate_barps
        self._steer_on = dr.lane_keeping
        self._ky, self._kdy, self._kpsi = dr.offset_gain_radpm, dr.offset_rate_gain_radpmps, dr.heading_gain_radprad
        self._steer_step = dr.steering_rate_max_radps * run.control_period_s
        self._steer_max = dr.steering_max_rad
        self.steering_angle_rad = 0.0 if dr.lane_keeping else dr.fixed_steering_rad
        st[S_CD], st[S_SD] = cos(self.steering_angle_rad), sin(self.steering_angle_rad)
        # road under each wheel (by distance: the rear axle reaches a place a wheelbase after the front)
        self._roads = [_WheelRoad(sc.road.side_of_wheel(i), 0.0 if i < 2 else L, ty.cornering_stiffness_per_rad)
                       for i in range(4)]
        self._surf: list[tuple[float, ...]] = [rd.consts[0] for rd in self._roads]
        self._surf_a = array("d", bytes(8 * SURF_STRIDE * 4))
        self.mu_true = array("d", bytes(32))
        self._next_t = self._next_x = -inf
        self._update_road()
        # per-wheel truth
        self.wheel_speed_true_radps = array("d", [run.initial_speed_mps / r for r in radii])
        self.wheel_pressure_bar = array("d", bytes(32))
        self.pressure_cmd_bar = array("d", bytes(32))
        self.slip_true = array("d", bytes(32))
        self.normal_load_n = array("d", [0.5 * fzf0, 0.5 * fzf0, 0.5 * fzr0, 0.5 * fzr0])
        self.force_long_n = array("d", bytes(32))
        self.fallback = False
        # sensors
        self._sens = se
        self._rng = np.random.default_rng(se.seed)
        self._noise = array("d", bytes(8 * 8 * _NOISE_BLOCK))  # refilled in place, 8 draws per measure
        self._noise_np = np.frombuffer(self._noise, dtype=np.float64)
        self._noise_i = 8 * _NOISE_BLOCK
        self.wheel_speed_radps = [0.0] * 4
        self.pedal_pressure_bar = 0.0
        self.accel_x_mps2 = 0.0
        self.accel_y_mps2 = 0.0
        self.yaw_rate_radps = 0.0
        # trace
        self._rows = array("d", bytes(8 * _NCOL * self.max_periods))  # row-major, one row per period

    @property
    def time_s(self) -> float:
        """Time of the current period's start, s since the run started (rolling phase included)."""
        return self.k * self.period_s

    @property
    def stopped(self) -> bool:
        """The car came to a stop after braking started."""
        return self._st[S_STOPPED] != 0.0

    @property
    def stop_time_s(self) -> float:
        """Stop instant, s since braking started (inf until stopped)."""
        return self._st[S_STOP_T]

    @property
    def finished(self) -> bool:
        """The vehicle stopped after braking, or the run reached its period bound."""
        return self._st[S_STOPPED] != 0.0 or self.k >= self.max_periods

    @property
    def braking(self) -> bool:
        """The pedal has started."""
        return self.k * self.period_s >= self.braking_started_s - 1e-12

    def measure(self) -> None:
        """Refresh the sensor values (wheel speeds, master-cylinder pressure, inertial sensor) from the state now."""
        i = self._noise_i
        if i >= 8 * _NOISE_BLOCK:
            self._rng.standard_normal(out=self._noise_np)  # in place: the hot period allocates nothing
            i = 0
        n = self._noise
        self._noise_i = i + 8
        se = self._sens
        st = self._st
        sw = se.wheel_speed_noise_std_radps
        wt = self.wheel_speed_true_radps
        ws = self.wheel_speed_radps
        for j in range(4):
            x = wt[j] + sw * n[i + j]
            ws[j] = x if x > 0.0 else 0.0
        p = st[S_PMC] + se.pedal_noise_std_bar * n[i + 4]
        self.pedal_pressure_bar = p if p > 0.0 else 0.0
        sa = se.accel_noise_std_mps2
        self.accel_x_mps2 = st[S_AX] + se.accel_x_offset_mps2 + sa * n[i + 5]
        self.accel_y_mps2 = st[S_AY] + se.accel_y_offset_mps2 + sa * n[i + 6]
        self.yaw_rate_radps = st[S_R] + se.yaw_rate_offset_radps + se.yaw_rate_noise_std_radps * n[i + 7]

    def _record(self, k: int) -> None:
        """Row k of the trace: columns 1-8 are st[0:8] (speeds, yaw, heading, offset, distance, accelerations)."""
        st = self._st
        rows = self._rows
        o = k * _NCOL
        rows[o] = k * self.period_s
        rows[o + 1:o + 9] = st[0:8]
        rows[o + 9] = self.steering_angle_rad
        rows[o + 10] = st[S_PMC]
        rows[o + 11] = 1.0 if self.fallback else 0.0
        rows[o + 12] = st[S_BRAKING]
        rows[o + 13:o + 17] = self.wheel_speed_true_radps
        rows[o + 17:o + 21] = self.pressure_cmd_bar
        rows[o + 21:o + 25] = self.wheel_pressure_bar
        rows[o + 25:o + 29] = self.slip_true
        rows[o + 29:o + 33] = self.mu_true
        rows[o + 33:o + 37] = self.normal_load_n
        rows[o + 37:o + 41] = self.force_long_n

    def _update_road(self) -> None:
        """The segment under each wheel at the current time and distance (Magic Formula factors, peak mu).
        Time and distance only grow, so nothing changes before the next boundary of any wheel."""
        since = self.k * self.period_s - self.braking_started_s
        x = self._st[S_X]
        if since < self._next_t and x < self._next_x:
            return
        surf, surf_a, mu = self._surf, self._surf_a, self.mu_true
        next_t = next_x = inf
        for i, rd in enumerate(self._roads):
            j = rd.at(since, x)
            c = rd.consts[j]
            if rd.by_time:
                next_t = min(next_t, rd.hi)
            else:
                next_x = min(next_x, rd.hi + rd.offset_m)
            if surf[i] is not c or mu[i] == 0.0:
                surf[i] = c
                surf_a[SURF_STRIDE * i:SURF_STRIDE * (i + 1)] = rd.arrays[j]
                mu[i] = c[2]
        self._next_t, self._next_x = next_t, next_x

    def apply(self, pressure_cmd_bar: Sequence[float] | None) -> None:
        """Integrate one control period holding the four wheel-pressure commands (bar, FL FR RL RR); None: no
        valid command, the modulators pass the master-cylinder pressure through (conventional braking)."""
        k = self.k
        if k >= self.max_periods:
            raise RuntimeError("the run is finished (max_periods reached)")
        st = self._st
        pmc = st[S_PMC]
        cmd = self.pressure_cmd_bar
        if pressure_cmd_bar is None:
            self.fallback = True
            cmd[0] = cmd[1] = cmd[2] = cmd[3] = pmc
        else:
            self.fallback = False
            for i in range(4):
                c = pressure_cmd_bar[i]
                cmd[i] = pmc if c > pmc else (c if c > 0.0 else 0.0)  # NaN -> 0: "not > 0"
        st[S_BRAKING] = 1.0 if k * self.period_s >= self.braking_started_s - 1e-12 else 0.0
        self._record(k)
        stopped = st[S_STOPPED] != 0.0
        if self._steer_on and not stopped:  # the driver's steering, once per period
            psi, vx, vy = st[S_PSI], st[S_VX], st[S_VY]
            dcmd = -(self._ky * st[S_Y] + self._kdy * (vx * sin(psi) + vy * cos(psi)) + self._kpsi * psi)
            step = self._steer_step
            delta = self.steering_angle_rad
            d = dcmd - delta
            delta += step if d > step else (-step if d < -step else d)
            sm = self._steer_max
            delta = sm if delta > sm else (-sm if delta < -sm else delta)
            self.steering_angle_rad = delta
            st[S_CD] = cos(delta)
            st[S_SD] = sin(delta)
        if not stopped:
            st[S_T] = k * self.period_s - self.braking_started_s
            if _kernel is not None:
                _kernel.step(st, self.wheel_speed_true_radps, self.wheel_pressure_bar, self.slip_true,
                             self.normal_load_n, self.force_long_n, cmd, self._geo_a, self._surf_a)
            else:
                integrate_py(st, self.wheel_speed_true_radps, self.wheel_pressure_bar, self.slip_true,
                             self.normal_load_n, self.force_long_n, cmd, self._geo, self._surf)
        self.k = k = k + 1
        since = k * self.period_s - self.braking_started_s
        if since >= -1e-12:
            p = self._p_rate * (since if since > 0.0 else 0.0)
            st[S_PMC] = p if p < self._p_target else self._p_target
        self._update_road()

    def trace(self) -> dict[str, np.ndarray]:
        """Recorded periods by column name (one row per period: the state at its start and its command)."""
        rows = self._table()
        return {n: rows[:, j].copy() for j, n in enumerate(COLUMNS)}

    def _table(self) -> np.ndarray:
        return np.frombuffer(self._rows, dtype=np.float64, count=self.k * _NCOL).reshape(self.k, _NCOL)

    def outcome(self) -> dict:
        """How the stop ended: stop time and distance from the braking start (None if it did not stop), final
        speed, peak |yaw rate|, the largest |steering| (road wheel rad, steering wheel deg, and within the first
        2 s of braking as ECE R13-H's split-mu test counts it), the largest |lateral offset| and |heading|."""
        rows = self._table()
        index = {n: j for j, n in enumerate(COLUMNS)}

        def col(name: str) -> np.ndarray:
            return rows[:, index[name]]

        brk = col("braking") > 0.5
        t = col("time_s") - self.braking_started_s
        ratio = self.scenario.driver.steering_ratio

        def amax(name: str, mask: np.ndarray | None = None) -> float:
            v = np.abs(col(name))
            if mask is not None:
                v = v[mask]
            return float(v.max()) if v.size else 0.0

        first2 = brk & (t <= 2.0)
        max_steer = amax("steering_angle_rad", brk)
        return {"stopped": self.stopped,
                "stop_time_s": self.stop_time_s if isfinite(self.stop_time_s) else None,
                "stop_distance_m": self.distance_m if self.stopped else None,
                "final_speed_mps": self.speed_mps,
                "distance_m": self.distance_m,
                "braking_started_s": self.braking_started_s,
                "peak_yaw_rate_radps": amax("yaw_rate_true_radps", brk),
                "max_steering_rad": max_steer,
                "max_steering_wheel_deg": max_steer * ratio * 180.0 / np.pi,
                "max_steering_wheel_2s_deg": amax("steering_angle_rad", first2) * ratio * 180.0 / np.pi,
                "max_lateral_offset_m": amax("lateral_offset_m", brk),
                "max_heading_rad": amax("heading_rad", brk),
                "fallback_periods": int(col("fallback_active").sum())}


__all__ = ["COLUMNS", "KERNEL", "FourWheelVehicle", "SCALAR_COLUMNS", "WHEEL_GROUPS", "integrate_py"]
