"""The vehicle the ECU brakes: quarter car (eqs. 50-51), brake actuator and wheel-speed sensing.

State is integrated in wheel speed w and vehicle speed v; slip is derived, with its denominator floored so the
model stays defined at low speed and at lock.  The wheel step is linearly implicit in w (the wheel mode gets
stiff as v -> 0: its time constant is J v / (r^2 F_z dmu/dlambda)), the vehicle step explicit.
"""

from __future__ import annotations

import os
import random
from math import atan, cos, exp, inf, pi, sin

from plant_hil.vehicle.config import ActuatorParams, SensorParams, VehicleParams

try:  # the compiled period step (setup.py builds it where a C compiler is found)
    from plant_hil.vehicle._native import quarter_car_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None
if os.environ.get("ABS_HIL_KERNELS") == "python":  # run the Python reference (A/B runs, bisecting a difference)
    _kernel = None

#: Which period step the vehicle runs: "compiled" (quarter_car_kernel.c) or "python" (PyQuarterCarState.advance).
KERNEL: str


class PyBrakeActuatorState:
    """The actuator's state in Python (the compiled kernel's ``BrakeActuatorCore`` holds the same as C doubles)."""

    __slots__ = ("_beta", "_rate_step", "_tmax", "torque_nm")


class _ActuatorMethods:
    """First-order lag with a rate limit, clamped to [0, torque_max]; exact lag discretisation per substep."""

    __slots__ = ()
    _beta: float
    _rate_step: float
    _tmax: float
    torque_nm: float

    def __init__(self, params: ActuatorParams, substep_s: float):
        self._beta = 1.0 if params.tau_s == 0.0 else 1.0 - exp(-substep_s / params.tau_s)
        self._rate_step = params.rate_limit_nmps * substep_s
        self._tmax = params.torque_max_nm
        self.torque_nm = 0.0

    def step(self, command_nm: float) -> float:
        """Advance one substep towards ``command_nm``; returns the applied torque in N m."""
        cmd = 0.0 if command_nm < 0.0 else (self._tmax if command_nm > self._tmax else command_nm)
        t = self.torque_nm
        dt = self._beta * (cmd - t)
        rs = self._rate_step
        if dt > rs:
            dt = rs
        elif dt < -rs:
            dt = -rs
        t += dt
        self.torque_nm = t
        return t


class PyQuarterCarState:
    """The quarter car's state and period step in Python: the reference the compiled kernel
    (``quarter_car_kernel.c``, the same operations in the same order) is tested bit-identical against, and the
    step that runs where the kernel was not built."""

    __slots__ = ("_m", "_j", "_r", "_fz", "_floor", "_stop", "_n", "_h", "actuator", "speed_mps",
                 "wheel_speed_radps", "distance_m", "wheel_angle_rad", "time_s", "stopped", "stop_time_s",
                 "friction_force_n", "slip")

    def advance(self, torque_cmd_nm: float, b: float, c: float, d: float, e: float) -> None:
        """Integrate one control period holding the command; the road's Magic Formula is (b, c, d, e).

        ``BrakeActuator.step`` and ``tyre.mu_and_slope`` are inlined here (the hot loop: 4 substeps a period),
        the same operations in the same order, so every figure is bit-identical to calling them; the factors
        that do not change within the period (the clamped command, ``b (1 - e)``, ``e b``, ``d c``) are computed
        once, each by the same operation as in the callee."""
        h = self._h
        r, j, m, fz, floor, stop = self._r, self._j, self._m, self._fz, self._floor, self._stop
        act = self.actuator
        tmax, beta, rs = act._tmax, act._beta, act._rate_step
        cmd = 0.0 if torque_cmd_nm < 0.0 else (tmax if torque_cmd_nm > tmax else torque_cmd_nm)
        tb = act.torque_nm
        b1e = b * (1.0 - e)
        eb = e * b
        dc = d * c
        v = self.speed_mps
        w = self.wheel_speed_radps
        x = self.distance_m
        ang = self.wheel_angle_rad
        t = self.time_s
        fx = 0.0
        slip = self.slip
        stopped = self.stopped
        for _ in range(self._n):
            dtb = beta * (cmd - tb)  # BrakeActuator.step
            if dtb > rs:
                dtb = rs
            elif dtb < -rs:
                dtb = -rs
            tb += dtb
            if stopped:
                t += h
                continue
            wr = w * r
            den = v if v > wr else wr
            if den < floor:
                den = floor
            slip = (v - wr) / den
            bl = b * slip  # tyre.mu_and_slope
            phi = bl - e * (bl - atan(bl))
            mf_ang = c * atan(phi)
            dphi = b1e + eb / (1.0 + bl * bl)
            fx = fz * (d * sin(mf_ang))
            dmu = dc * cos(mf_ang) * dphi / (1.0 + phi * phi)
            dw = h * (r * fx - tb) / j
            k = r * r * fz * dmu / (j * den)  # -d(w')/dw: > 0 before the friction peak
            if k > 0.0:
                dw /= 1.0 + h * k
            w_new = w + dw
            if w_new < 0.0:
                w_new = 0.0
            v_new = v - h * fx / m
            if v_new <= stop:
                # Stopped inside this substep: interpolate the stop instant on the (constant) deceleration.
                frac = (v - stop) / (v - v_new) if v > v_new else 0.0
                x += frac * h * 0.5 * (v + stop)
                self.stop_time_s = t + frac * h
                v_new = 0.0
                w_new = 0.0
                stopped = True
            else:
                x += h * 0.5 * (v + v_new)
            ang += h * 0.5 * (w + w_new)
            v, w = v_new, w_new
            t += h
        act.torque_nm = tb
        self.stopped = stopped
        self.speed_mps = v
        self.wheel_speed_radps = w
        self.distance_m = x
        self.wheel_angle_rad = ang
        self.time_s = t
        self.friction_force_n = fx
        self.slip = slip



class _CarMethods:
    """m v' = -F_x, J w' = r F_x - T_b, F_x = F_z mu(lambda); w >= 0 (a locked wheel stays locked while T_b >= r F_x)."""

    __slots__ = ()

    def __init__(self, vehicle: VehicleParams, actuator: ActuatorParams, period_s: float, substeps: int,
                 initial_speed_mps: float):
        self._m = vehicle.mass_kg
        self._j = vehicle.wheel_inertia_kgm2
        self._r = vehicle.wheel_radius_m
        self._fz = vehicle.normal_load_n
        self._floor = vehicle.slip_speed_floor_mps
        self._stop = vehicle.stop_speed_mps
        self._n = substeps
        self._h = period_s / substeps
        self.actuator = self.actuator_type(actuator, self._h)
        self.speed_mps = initial_speed_mps
        self.wheel_speed_radps = initial_speed_mps / vehicle.wheel_radius_m
        self.distance_m = 0.0
        self.wheel_angle_rad = 0.0
        self.time_s = 0.0
        self.stopped = False
        self.stop_time_s = inf
        self.friction_force_n = 0.0
        self.slip = 0.0

    def slip_now(self) -> float:
        """Slip (v - w r) / max(v, w r, floor) of the current state."""
        v = self.speed_mps
        wr = self.wheel_speed_radps * self._r
        den = v if v > wr else wr
        if den < self._floor:
            den = self._floor
        return (v - wr) / den


class PythonBrakeActuator(_ActuatorMethods, PyBrakeActuatorState):
    """The brake actuator with its state in Python."""

    __slots__ = ()


class PythonQuarterCar(_CarMethods, PyQuarterCarState):
    """The quarter car stepped in Python (the reference; what runs where the kernel was not built)."""

    __slots__ = ()
    actuator_type: type = PythonBrakeActuator


if _kernel is not None:
    class BrakeActuator(_ActuatorMethods, _kernel.BrakeActuatorCore):
        """The brake actuator, its state in the compiled kernel."""

        __slots__ = ()

    class QuarterCar(_CarMethods, _kernel.QuarterCarCore):
        """The quarter car, stepped by the compiled kernel (bit-identical to ``PythonQuarterCar``)."""

        __slots__ = ()
        actuator_type: type = BrakeActuator

    KERNEL = "compiled"
else:
    BrakeActuator = PythonBrakeActuator  # type: ignore[misc]
    QuarterCar = PythonQuarterCar  # type: ignore[misc]
    KERNEL = "python"


class WheelSpeedSensor:
    """Measured wheel speed: ideal, or a tone ring (speed from the last edge interval), plus optional noise."""

    def __init__(self, params: SensorParams):
        self._ideal = params.kind == "ideal"
        self._pitch = 2.0 * pi / params.teeth
        self._timeout = params.edge_timeout_s
        self._std = params.noise_std_radps
        self._vstd = params.speed_noise_std_mps
        self._rng = random.Random(params.seed)
        self._last_edge_count = None
        self._edge_t = [-inf, -inf]  # previous, last edge times (s)
        self._prev_angle = 0.0
        self._prev_time = 0.0

    def measure(self, car: QuarterCar) -> tuple[float, float]:
        """(wheel speed rad/s, reference vehicle speed m/s) as the ECU would receive them now."""
        if self._ideal:
            w = car.wheel_speed_radps
        else:
            w = self._tone_ring(car.wheel_angle_rad, car.time_s, car.wheel_speed_radps)
        v = car.speed_mps
        if self._std > 0.0:
            w = max(0.0, w + self._rng.gauss(0.0, self._std))
        if self._vstd > 0.0:
            v = max(0.0, v + self._rng.gauss(0.0, self._vstd))
        return w, v

    def _tone_ring(self, angle: float, now: float, w_now: float) -> float:
        pitch = self._pitch
        count = int(angle // pitch)
        if self._last_edge_count is None:
            # The sensor ran before braking started: seed two past edges consistent with the wheel speed now.
            self._last_edge_count = count
            self._prev_angle, self._prev_time = angle, now
            if w_now > 0.0:
                last = now - (angle - count * pitch) / w_now
                self._edge_t = [last - pitch / w_now, last]
        a0, t0 = self._prev_angle, self._prev_time
        for n in range(self._last_edge_count + 1, count + 1):
            # Edge n at angle n * pitch, its time interpolated within the period just integrated.
            te = t0 + (now - t0) * ((n * pitch - a0) / (angle - a0)) if angle > a0 else now
            self._edge_t[0], self._edge_t[1] = self._edge_t[1], te
        self._last_edge_count = count
        self._prev_angle, self._prev_time = angle, now
        prev, last = self._edge_t
        if now - last > self._timeout or prev == -inf:
            return 0.0
        w = pitch / (last - prev)
        since = now - last
        # A wheel slowing down shows it before the next edge: the speed is at most pitch / time since the edge.
        if since > 0.0 and pitch / since < w:
            w = pitch / since
        return w
