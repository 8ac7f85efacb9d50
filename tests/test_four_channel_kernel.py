"""The compiled four-channel logic (ecu/core/_native/four_channel_kernel.c) gives the very same floats as the Python one
(``PyFourChannelAbs``, the reference): period by period on random inputs (hypothesis: lost and invalid sensors,
NaN, pedal on and off, inertial gaps), and over whole four-wheel runs of every front strategy, of split mu, and
with sensors failing into each degraded mode."""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sysconfig

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig
from ecu.core import four_channel
from ecu.core.four_channel import FourChannelAbs, PyFourChannelAbs
from plant_hil.faults.wheel_sensor import SensorFault, SensorFaults
from plant_hil.runs import offline4w
from plant_hil.runs.offline4w import simulate_4w
from plant_hil.vehicle.scenario4w import load_scenario4w

compiled = pytest.mark.skipif(four_channel.KERNEL != "compiled", reason="the compiled four-channel logic was not built")

_STATE = ("pressure_cmd_bar", "slip", "mu_hat", "active_model", "abs_active", "sensor_fault", "switches",
          "switch_events", "load_n", "_wheel_ok", "_missing", "_zero_run", "_release_run", "_core_p", "_held",
          "_handback", "_lead", "_gov", "inertial_fault", "_inertial_missing", "_ax", "_ay", "ebd_active",
          "_ebd_limit", "degraded", "abs_warning_lamp", "ebd_warning_lamp", "mode", "cycle", "_prev_anchor",
          "_recover", "_recover_cap", "_floor_mean", "_floor_n", "_floor_off", "comm_lost", "_lost", "_frame_missing",
          "inertial_comm_lost", "_inertial_frame_missing", "_inertial_bad", "_frozen_run", "_last_w")
_REF = ("speed_mps", "accel_mps2", "offset_mps2", "anchor_wheel", "anchors", "drift_bound_mps", "wheel_speed_mps",
        "radius_scale", "_wheel_accel", "_skipped")
_CORE = ("slip", "mu_hat", "theta_hat", "theta_ls", "v_est", "active_model", "torque_cmd_nm", "mode", "slip_target")
_SEEK = ("targets", "on", "high", "quiet", "_halves", "_n", "_s", "_d")


def _state(a) -> str:
    """What the application, the trace and the next period read, as repr (bit-exact floats; NaN == NaN)."""
    out = [(n, getattr(a, n)) for n in _STATE]
    out += [("ref." + n, getattr(a.reference, n)) for n in _REF]
    out += [(f"core{i}.{n}", getattr(c, n)) for i, c in enumerate(a.cores) for n in _CORE]
    out += [("seek." + n, getattr(a.seek, n)) for n in _SEEK]
    return repr(out)


def test_the_kernel_is_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine: the four-channel logic runs its Python update")
    if os.environ.get("ABS_HIL_KERNELS") == "python":
        pytest.skip("ABS_HIL_KERNELS=python: the Python reference was asked for")
    assert four_channel.KERNEL == "compiled", "a C compiler is here but ecu/core/_native/four_channel_kernel.c is not built"
    assert FourChannelAbs is not PyFourChannelAbs
    assert type(FourChannelAbs(FourChannelConfig(), ControllerConfig()).update).__name__ == "builtin_function_or_method"


_wheel = st.one_of(st.floats(0.0, 1.1), st.just(0.0), st.just(math.nan))  # x the car's speed / r
_period = st.tuples(st.floats(0.0, 40.0), st.lists(_wheel, min_size=4, max_size=4),
                    st.lists(st.booleans(), min_size=4, max_size=4), st.sampled_from([0.0, 5.0, 60.0, 150.0, math.nan]),
                    st.floats(-11.0, 2.0), st.floats(-3.0, 3.0), st.booleans(), st.integers(1, 30),
                    st.one_of(st.none(), st.lists(st.booleans(), min_size=4, max_size=4)),
                    st.sampled_from([None, "frames", "none"]))


@compiled
@settings(max_examples=150, deadline=None)
@given(steps=st.lists(_period, min_size=1, max_size=25), strategy=st.sampled_from(["yaw_delay", "individual",
                                                                                     "select_low"]),
       seek=st.booleans())
def test_the_compiled_update_is_bit_identical(steps, strategy, seek):
    cfg = FourChannelConfig(front_strategy=strategy, peak_seek=seek)
    ctrl = ControllerConfig()
    fast, ref = FourChannelAbs(cfg, ctrl), PyFourChannelAbs(cfg, ctrl)
    r = cfg.car.wheel_radius_m
    assert _state(fast) == _state(ref)
    for v, ratios, valid, pedal, ax, ay, inertial, repeat, received, inertial_frames in steps:
        w = [x * v / r for x in ratios]
        for k in range(repeat):
            # the Inertial frame: every period (None), every 10th ("frames"), or none
            came = None if inertial_frames is None else (inertial_frames == "frames" and k % 10 == 0)
            out = [a.update(w, valid, pedal, ax, ay, 0.01, inertial and k % 10 == 0, received, came)
                   for a in (fast, ref)]
            assert repr(out[0]) == repr(out[1])
            assert _state(fast) == _state(ref)


def _failing(schedule, period_s):
    """The rig's sensor faults (plant_hil.faults.wheel_sensor) from (sensor, kind, first period) triples: from
    that period on the sensor reads invalid, 0 (flagged valid) or its value of that period (frozen)."""
    faults = SensorFaults([SensorFault(sensor=name, kind=kind, start_s=k * period_s) for name, kind, k in schedule],
                          period_s)
    assert [w[0] for w in faults._windows] == [k for _, _, k in schedule]  # the periods asked for, exactly
    return faults


_RUNS = [("paper_4w", {}, None), ("split_distance_4w", {}, None), ("r13h_split_mu", {}, None),
         ("r13h_split_mu", {"front_strategy": "select_low"}, None),
         ("r13h_split_mu", {"front_strategy": "individual"}, None), ("wet_ice_4w", {}, None),
         ("paper_4w", {}, [("rl", "invalid", 1200)]),
         ("paper_4w", {}, [("rl", "invalid", 1200), ("fl", "invalid", 1600)]),
         ("paper_4w", {}, [("fl", "invalid", 1200), ("fr", "invalid", 1300)]),
         ("ice_4w", {}, [("inertial", "invalid", 1100)]),
         ("paper_4w", {}, [("fl", "zero", 1300)]),  # a dead sensor while braking: released, then latched
         ("paper_4w", {}, [("rr", "frozen", 1300)]),  # a sensor that keeps its value while the car decelerates
         ("ice_4w", {"reference": {"anchor_drift_frac": 0.0005}}, None)]  # re-anchors and their recovery


@compiled
@pytest.mark.parametrize(("name", "abs_table", "faults"), _RUNS)
def test_whole_four_wheel_runs_are_bit_identical(name, abs_table, faults, monkeypatch):
    sc = load_scenario4w(name)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, max_time_s=min(sc.run.max_time_s, 4.0)),
                             abs={**dict(sc.abs), **abs_table})
    dt = sc.run.control_period_s
    fast = simulate_4w(sc, "acm", fault=_failing(faults, dt) if faults else None)
    monkeypatch.setattr(offline4w, "FourChannelAbs", PyFourChannelAbs)
    ref = simulate_4w(sc, "acm", fault=_failing(faults, dt) if faults else None)
    assert fast.trace.keys() == ref.trace.keys()
    for key in fast.trace:
        assert np.array_equal(fast.trace[key], ref.trace[key], equal_nan=True), key
    for key in ("switch_events", "anchors", "sensor_fault", "inertial_fault", "degraded_max"):
        assert fast.summary.get(key) == ref.summary.get(key), key
    if faults:  # the faults were there: a degraded mode or the inertial sensor's loss
        assert fast.summary["degraded_max"] > 0 or fast.trace["inertial_fault"].any()


@compiled
def test_a_whole_wet_stop_with_its_low_speed_floor_is_bit_identical(monkeypatch):
    # the whole stop down to the hand-back: the low-speed floor (below the cores' adaptation speed) engages on wet
    sc = load_scenario4w("wet_4w")
    fast = simulate_4w(sc, "acm")
    off = simulate_4w(dataclasses.replace(sc, abs={**dict(sc.abs), "low_speed_floor_frac": 0.0}), "acm")
    assert not np.array_equal(fast.trace["pressure_cmd_bar_fl"], off.trace["pressure_cmd_bar_fl"])  # it engaged
    monkeypatch.setattr(offline4w, "FourChannelAbs", PyFourChannelAbs)
    ref = simulate_4w(sc, "acm")
    for key in fast.trace:
        assert np.array_equal(fast.trace[key], ref.trace[key], equal_nan=True), key


@compiled
def test_a_state_that_is_not_as_built_is_refused():
    a = FourChannelAbs(FourChannelConfig(), ControllerConfig())
    a.slip = [0.0] * 3
    with pytest.raises(RuntimeError, match="not as built"):
        a.update([50.0] * 4, [True] * 4, 10.0, 0.0, 0.0, 0.0, True)
    a = FourChannelAbs(FourChannelConfig(), ControllerConfig())
    with pytest.raises(TypeError):
        a.update([50.0] * 4, [True] * 4, 10.0, 0.0, 0.0, 0.0)
    with pytest.raises(TypeError):
        a.update([50.0] * 4, [True] * 4, "10", 0.0, 0.0, 0.0, True)


class _PythonCalledCore(four_channel.AbsController):
    """A core whose update a subclass overrides: the compiled logic must call it through Python."""

    calls = 0

    def update(self, wheel_speed_radps: float, vehicle_speed_mps: float, brake_demand_nm: float) -> float:
        type(self).calls += 1
        return super().update(wheel_speed_radps, vehicle_speed_mps, brake_demand_nm)


class _PythonCalledSeek(four_channel.PeakSeek):
    """A peak seeking whose methods a subclass overrides: the compiled logic must call them through Python."""

    calls = 0

    def target(self, i: int, active: bool, v_ref: float) -> float:
        type(self).calls += 1
        return super().target(i, active, v_ref)

    def end(self) -> None:
        type(self).calls += 1
        super().end()


class _PythonCalledReference(four_channel.ReferenceSpeed):
    """A reference speed whose update a subclass overrides: the compiled logic must call it through Python."""

    calls = 0

    def update(self, wheel_speed_radps, wheel_ok, accel_x_mps2, accel_y_mps2, inertial_ok, braking, abs_any):
        type(self).calls += 1
        return super().update(wheel_speed_radps, wheel_ok, accel_x_mps2, accel_y_mps2, inertial_ok, braking,
                              abs_any)


@compiled
@pytest.mark.parametrize("slip_target", ["fixed", "peak"])
@pytest.mark.parametrize("seek", [False, True])
def test_cores_called_in_c_and_through_python_give_the_same_floats(slip_target, seek):
    """The compiled logic calls a compiled core, peak seeking and reference speed on C values (controller_api.h,
    peak_seek_api.h, reference_api.h) and any other (a subclass's or an instance's own method) through Python:
    the same floats either way, and the overrides are called."""
    cfg, ctrl = FourChannelConfig(peak_seek=seek), ControllerConfig(slip_target=slip_target)
    direct, by_class, by_instance = (FourChannelAbs(cfg, ctrl) for _ in range(3))
    by_class.cores = [_PythonCalledCore(ctrl, multiple_models=True) for _ in range(4)]
    by_class.seek = _PythonCalledSeek(cfg, ctrl)
    by_class.reference = _PythonCalledReference(cfg)
    by_class.reset()
    wrapped = {"core": 0, "seek": 0, "reference": 0}
    for core in by_instance.cores:
        def update(w: float, v: float, d: float, _bound=core.update) -> float:
            wrapped["core"] += 1
            return _bound(w, v, d)
        core.update = update
    # an instance's own method hides any of the compiled methods, not only the first the guard names
    def record(*args: float, _bound=by_instance.seek.record) -> None:
        wrapped["seek"] += 1
        _bound(*args)
    by_instance.seek.record = record

    def ref_update(*args: object, _bound=by_instance.reference.update) -> float:
        wrapped["reference"] += 1
        return _bound(*args)
    by_instance.reference.update = ref_update
    _PythonCalledCore.calls = _PythonCalledSeek.calls = _PythonCalledReference.calls = 0
    r = cfg.car.wheel_radius_m
    rng = np.random.default_rng(7)
    v, engaged = 30.0, 0
    for k in range(600):
        slip = [0.02 + 0.2 * rng.random() if k > 100 else 0.0 for _ in range(4)]
        w = [v * (1.0 - s) / r for s in slip]
        out = [repr(a.update(w, [True] * 4, 80.0 if k > 100 else 0.0, -7.0 if k > 100 else 0.0, 0.0, 0.0, True))
               for a in (direct, by_class, by_instance)]
        assert out[0] == out[1] == out[2], k
        assert _state(direct) == _state(by_class) == _state(by_instance), k
        v = max(v - (0.07 if k > 100 else 0.0), 2.0)
        engaged += any(direct.abs_active)
    assert _PythonCalledCore.calls > 0 and _PythonCalledReference.calls > 0
    assert wrapped["core"] > 0 and wrapped["reference"] > 0
    assert (_PythonCalledSeek.calls > 0) == seek and (wrapped["seek"] > 0) == seek
    assert engaged > 0  # the cores regulated: their commands, not only the driver's, were compared


class _HookedCore(four_channel.AbsController):
    """A core whose subclass hooks every attribute access: the compiled logic must not bypass the hook."""

    reads = 0

    def __getattribute__(self, name: str) -> object:
        type(self).reads += 1
        return super().__getattribute__(name)


@compiled
def test_a_core_that_hooks_attribute_access_is_called_through_python():
    """A subclass with its own __getattribute__ sees the compiled logic's accesses (Python's, not the C API's),
    with the same floats as the compiled cores."""
    cfg, ctrl = FourChannelConfig(), ControllerConfig()
    direct, hooked = FourChannelAbs(cfg, ctrl), FourChannelAbs(cfg, ctrl)
    hooked.cores = [_HookedCore(ctrl, multiple_models=True) for _ in range(4)]
    hooked.reset()
    r, v = cfg.car.wheel_radius_m, 30.0
    _HookedCore.reads = 0
    for k in range(200):
        w = [v * (1.0 - (0.15 if k > 50 else 0.0)) / r] * 4
        out = [repr(a.update(w, [True] * 4, 80.0 if k > 50 else 0.0, -7.0 if k > 50 else 0.0, 0.0, 0.0, True))
               for a in (direct, hooked)]
        assert out[0] == out[1], k
        v = max(v - 0.07, 2.0)
    assert _HookedCore.reads > 200  # every update read at least its method through the hook


def _dropouts(every):
    """A sensor-fault hook: each wheel misses one sample in every ``every`` periods (staggered), never long
    enough to be lost: the channels hold their commands through the gaps."""
    def fault(k, wheel_speed, wheel_valid, inertial_valid):
        for i in range(4):
            if (k + 7 * i) % every == 0:
                wheel_valid[i] = False
    return fault


@compiled
def test_a_whole_wet_stop_with_single_samples_missing_is_bit_identical(monkeypatch):
    """Down to the hand-back, the low-speed floor engaged and each wheel missing a sample every 23 periods: the
    held channels, their floor decisions on the reference's last wheel acceleration and their held pressures are
    the Python's."""
    sc = load_scenario4w("wet_4w")
    fault = _dropouts(23)
    fast = simulate_4w(sc, "acm", fault=fault)
    assert not any(fast.summary["sensor_fault"].values())  # gaps only, no sensor lost
    monkeypatch.setattr(offline4w, "FourChannelAbs", PyFourChannelAbs)
    ref = simulate_4w(sc, "acm", fault=fault)
    for key in fast.trace:
        assert np.array_equal(fast.trace[key], ref.trace[key], equal_nan=True), key


@compiled
@pytest.mark.parametrize("drop", [0.03, 0.06, 0.09])
def test_a_missing_sample_on_crossing_the_floor_speed_after_a_hard_wheel_deceleration_is_bit_identical(drop):
    """Every wheel regulated from 12 m/s down through the floor speed (3 m/s); in the last period above it the
    front-left wheel slows hard (its slip up by ``drop``, still below the floor's release slip), and in the first
    period below it misses its sample: the floor judges the held channel on the reference's last wheel
    acceleration, in C as in Python."""
    cfg, ctrl = FourChannelConfig(), ControllerConfig()
    fast, ref = FourChannelAbs(cfg, ctrl), PyFourChannelAbs(cfg, ctrl)
    r, dt, floor_v = cfg.car.wheel_radius_m, cfg.period_s, ctrl.adaptation_min_speed_mps
    decel = 7.0
    dropped = None
    for k in range(4000):
        braking = k >= 1000  # before: unbraked rolling, the reference and the offset settle
        v_k = max(0.5, 12.0 - decel * (k - 1000) * dt) if braking else 12.0
        slip = 0.2 if braking else 0.0
        w = [v_k * (1.0 - slip) / r] * 4
        valid = [True] * 4
        v_ref = fast.reference.speed_mps
        if dropped is None and braking and floor_v + decel * dt <= v_ref < floor_v + 2.0 * decel * dt:
            dropped = k
            w[0] = v_k * (1.0 - slip - drop) / r  # the last period above the floor speed
        elif dropped is not None and k == dropped + 1:
            valid[0] = False  # the first below it
        out = [a.update(w, valid, 120.0 if braking else 0.0, -decel if braking else 0.0, 0.0, 0.0, True)
               for a in (fast, ref)]
        assert repr(out[0]) == repr(out[1]), k
        assert _state(fast) == _state(ref), k
        if dropped is not None and k > dropped + 5:
            break
    assert dropped is not None and fast._floor_n[0] >= 100 and fast.abs_active[0]


@compiled
@pytest.mark.parametrize("short", ["wheel_speed", "wheel_valid", "wheel_received"])
def test_a_short_input_list_is_an_index_error_in_both(short):
    """Fewer than four items in a per-wheel argument: IndexError from the compiled update as from the Python one
    (the compiled one must not read past the list)."""
    args = {"wheel_speed": [90.0] * 4, "wheel_valid": [True] * 4, "wheel_received": [True] * 4}
    args[short] = args[short][:1]
    for a in (FourChannelAbs(FourChannelConfig(), ControllerConfig()),
              PyFourChannelAbs(FourChannelConfig(), ControllerConfig())):
        with pytest.raises(IndexError):
            a.update(args["wheel_speed"], args["wheel_valid"], 0.0, 0.0, 0.0, 0.0, True, args["wheel_received"])
