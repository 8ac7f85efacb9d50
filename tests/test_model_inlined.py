"""The vehicle's period step (its hot loop) in its three forms gives the very same floats over the whole
state space (hypothesis): the loop written with calls to BrakeActuator.step and tyre.mu_and_slope, the Python step
that inlines them (``PythonQuarterCar``), and the compiled kernel (``QuarterCar`` where it was built:
plant_hil/vehicle/_native/quarter_car_kernel.c)."""

from __future__ import annotations

import math
import os
import shutil
import sysconfig

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_hil.vehicle import model
from plant_hil.vehicle.model import PythonQuarterCar, QuarterCar
from plant_hil.vehicle.scenario import load_scenario
from plant_hil.vehicle.tyre import mu_and_slope

_SC = load_scenario("paper")


def _reference_advance(car: QuarterCar, torque_cmd_nm: float, b: float, c: float, d: float, e: float) -> None:
    """The loop as written before the inlining: one call to the actuator and one to the tyre per substep."""
    h = car._h
    r, j, m, fz, floor = car._r, car._j, car._m, car._fz, car._floor
    act = car.actuator
    v, w, x, ang, t = car.speed_mps, car.wheel_speed_radps, car.distance_m, car.wheel_angle_rad, car.time_s
    fx = 0.0
    slip = car.slip
    for _ in range(car._n):
        tb = act.step(torque_cmd_nm)
        if car.stopped:
            t += h
            continue
        wr = w * r
        den = v if v > wr else wr
        if den < floor:
            den = floor
        slip = (v - wr) / den
        mu, dmu = mu_and_slope(slip, b, c, d, e)
        fx = fz * mu
        dw = h * (r * fx - tb) / j
        k = r * r * fz * dmu / (j * den)
        if k > 0.0:
            dw /= 1.0 + h * k
        w_new = w + dw
        if w_new < 0.0:
            w_new = 0.0
        v_new = v - h * fx / m
        if v_new <= car._stop:
            frac = (v - car._stop) / (v - v_new) if v > v_new else 0.0
            x += frac * h * 0.5 * (v + car._stop)
            car.stop_time_s = t + frac * h
            v_new = 0.0
            w_new = 0.0
            car.stopped = True
        else:
            x += h * 0.5 * (v + v_new)
        ang += h * 0.5 * (w + w_new)
        v, w = v_new, w_new
        t += h
    car.speed_mps, car.wheel_speed_radps, car.distance_m, car.wheel_angle_rad, car.time_s = v, w, x, ang, t
    car.friction_force_n = fx
    car.slip = slip


def _car(substeps: int, cls: type = QuarterCar) -> QuarterCar:
    return cls(_SC.vehicle, _SC.actuator, _SC.run.control_period_s, substeps, 40.0)


def _state(car: QuarterCar) -> tuple:
    return (car.speed_mps, car.wheel_speed_radps, car.distance_m, car.wheel_angle_rad, car.time_s,
            car.friction_force_n, car.slip, car.stopped, car.stop_time_s, car.actuator.torque_nm)


_f = st.floats


@settings(max_examples=3000, deadline=None)
@given(v=_f(0.0, 60.0), w_ratio=_f(0.0, 1.5), torque0=_f(0.0, 3000.0), cmd=_f(-500.0, 5000.0),
       b=_f(1.0, 40.0), c=_f(0.5, 2.5), d=_f(0.05, 1.3), e=_f(-2.0, 1.0), substeps=st.sampled_from([1, 4, 7]),
       periods=st.integers(1, 5), stopped=st.booleans())
def test_advance_equals_the_loop_with_calls(v, w_ratio, torque0, cmd, b, c, d, e, substeps, periods, stopped):
    fast, py, ref = _car(substeps), _car(substeps, PythonQuarterCar), _car(substeps, PythonQuarterCar)
    for car in (fast, py, ref):
        car.speed_mps = v
        car.wheel_speed_radps = w_ratio * v / car._r
        car.actuator.torque_nm = torque0
        car.stopped = stopped
    for _ in range(periods):
        fast.advance(cmd, b, c, d, e)
        py.advance(cmd, b, c, d, e)
        _reference_advance(ref, cmd, b, c, d, e)
        assert repr(_state(py)) == repr(_state(ref))  # repr: bit-exact floats, NaN == NaN
        assert repr(_state(fast)) == repr(_state(ref))


def test_a_whole_stop_is_bit_identical():
    fast, py, ref = _car(4), _car(4, PythonQuarterCar), _car(4, PythonQuarterCar)
    for k in range(20000):
        if fast.stopped:
            break
        cmd = 400.0 + 1200.0 * ((k * 37) % 100) / 100.0
        for car in (fast, py):
            car.advance(cmd, 10.0, 1.9, 0.9 if k < 1500 else 0.2, 0.97)
        _reference_advance(ref, cmd, 10.0, 1.9, 0.9 if k < 1500 else 0.2, 0.97)
        assert repr(_state(fast)) == repr(_state(ref)) == repr(_state(py))
    assert fast.stopped and ref.stopped and py.stopped


def test_the_kernel_is_built_where_a_compiler_is():
    """setup.py builds the kernel as optional: a failed build must not pass unnoticed where it should work."""
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine: the vehicle runs its Python step")
    if os.environ.get("ABS_HIL_KERNELS") == "python":
        pytest.skip("ABS_HIL_KERNELS=python: the Python reference was asked for")
    assert model.KERNEL == "compiled", "a C compiler is here but vehicle/_native/quarter_car_kernel.c is not built"
    assert type(_car(4)).__mro__[2].__module__ == "plant_hil.vehicle._native.quarter_car_kernel"


@pytest.mark.parametrize("field, value, error", [("_floor", 0.0, ZeroDivisionError), ("_j", 0.0, ZeroDivisionError),
                                                 ("_m", 0.0, ZeroDivisionError)])
def test_the_kernel_raises_where_the_python_step_raises(field, value, error):
    states = []
    for cls in (QuarterCar, PythonQuarterCar):
        car = _car(4, cls)
        car.speed_mps = car.wheel_speed_radps = 0.0
        if field != "_floor":
            car.speed_mps = 10.0
            car.wheel_speed_radps = 10.0 / car._r
        setattr(car, field, value)
        with pytest.raises(error):
            car.advance(800.0, 10.0, 1.9, 0.9, 0.97)
        states.append(repr(_state(car)))
    assert states[0] == states[1]
    for cls in (QuarterCar, PythonQuarterCar):  # C = inf at a slip > 0: sin(inf)
        car = _car(4, cls)
        car.wheel_speed_radps *= 0.8
        with pytest.raises(ValueError, match="math domain error"):
            car.advance(800.0, 10.0, math.inf, 0.9, 0.97)


def test_the_kernel_takes_what_python_arithmetic_takes():
    fast, py = _car(4), _car(4, PythonQuarterCar)
    fast.advance(800, 10, 2, 1, 0)  # ints
    py.advance(800, 10, 2, 1, 0)
    assert repr(_state(fast)) == repr(_state(py))
    with pytest.raises(TypeError):
        fast.advance("800", 10.0, 1.9, 0.9, 0.97)
    with pytest.raises(TypeError):
        fast.advance(800.0, 10.0, 1.9, 0.9)


@settings(max_examples=300, deadline=None)
@given(positions=st.lists(st.floats(0.0, 12.0, allow_nan=False), min_size=1, max_size=60),
       by=st.sampled_from(["time", "distance"]), sort=st.booleans())
def test_the_road_segment_shortcut_is_index_at(positions, by, sort):
    """VehicleSim._segment skips road.index_at while the position stays in the segment it found last: the same
    index for any sequence of positions (monotone as in a run, or not)."""
    import dataclasses

    from plant_hil.vehicle.rig_vehicle import VehicleSim
    from plant_hil.vehicle.scenario import RoadProfile, RoadSegment

    road = RoadProfile(by=by, segments=(RoadSegment(0.0, 0.9, "dry"), RoadSegment(1.0, 0.2, "ice"),
                                        RoadSegment(4.0, 0.9, "dry"), RoadSegment(4.5, 0.5, "wet")))
    sim = VehicleSim(dataclasses.replace(_SC, road=road))
    hint = 0
    for pos in sorted(positions) if sort else positions:
        t, x = (pos, 99.0) if by == "time" else (99.0, pos)
        expected = road.index_at(t, x, hint)
        assert sim._segment(t, x) == expected, (pos, hint)
        hint = expected
