"""The compiled controller update (ecu/core/_native/controller_kernel.c) gives the very same floats as the
Python one (``PyAbsController``, the reference): sample by sample on random input sequences (hypothesis), ACS and
ACM, with gaps, stalls, resets, non-finite samples and calibration rebuilds; and whole runs of the shipped
scenarios are bit-identical either way. With slip_target = "peak" the compiled controller runs the Python update."""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sysconfig

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu.config import ControllerConfig
from ecu.core import controller as controller_mod
from ecu.core import lyapunov_switching as ls
from ecu.core.controller import AbsController, EcuMode, PyAbsController
from ecu.diag.calibration import rebuild_controller
from plant_hil.runs import offline
from plant_hil.vehicle.model import PythonQuarterCar
from plant_hil.vehicle.scenario import load_scenario

compiled = pytest.mark.skipif(controller_mod.KERNEL != "compiled", reason="the compiled controller was not built here")

_STATE = ("slip", "error", "mu_hat", "theta_hat", "theta_ls", "v_est", "active_model", "switched_to",
          "switch_delta_v", "u_a", "u_s", "torque_cmd_nm", "torque_est_nm", "torque_unc_nm", "mode", "slip_target",
          "shape", "ls_trusted", "ls_spread", "ls_bias", "rejected_inputs", "clipped", "phi", "_phis", "_cmd_hist",
          "_lag", "_dwell_left", "_probe_left")


def _state(ctrl) -> str:
    """Everything the ECU and its trace read, and the state the next update starts from, as repr (bit-exact
    floats; NaN == NaN); the estimator's outputs too."""
    est = ctrl._estimator
    out = [(n, getattr(ctrl, n)) for n in _STATE]
    if est is not None:
        out.append(("est", (est.theta_all, est.resid_all, est.bias_all, est.excitation, est.window_full)))
    return repr(out)


def _pair(config: ControllerConfig, multiple_models: bool) -> tuple[AbsController, PyAbsController]:
    fast, ref = AbsController(config, multiple_models), PyAbsController(config, multiple_models)
    # the same estimator class in both (the compiled estimator is tested on its own, tests/test_estimator_kernel.py)
    if multiple_models:
        ref._estimator = ls.PyParameterErrorEstimator(config.period_s, config.filter_a, config.window_samples, 1)
        fast._estimator = ls.PyParameterErrorEstimator(config.period_s, config.filter_a, config.window_samples, 1)
    return fast, ref


def test_the_kernel_is_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine: the controller runs its Python update")
    if os.environ.get("ABS_HIL_KERNELS") == "python":
        pytest.skip("ABS_HIL_KERNELS=python: the Python reference was asked for")
    assert controller_mod.KERNEL == "compiled", "a C compiler is here but ecu/core/_native/controller_kernel.c is not built"
    assert AbsController is not PyAbsController
    assert type(AbsController(ControllerConfig(), True).update).__name__ == "builtin_function_or_method"


_sample = st.one_of(
    st.tuples(st.just("update"), st.floats(0.0, 150.0), st.floats(0.0, 40.0), st.floats(-100.0, 3000.0)),
    st.tuples(st.just("update_nonfinite"), st.sampled_from([math.nan, math.inf, -math.inf]), st.integers(0, 2)),
    st.tuples(st.just("sample_gap")), st.tuples(st.just("torque_unknown")), st.tuples(st.just("reset")))


def _drive(fast, ref, steps) -> None:
    for step in steps:
        if step[0] == "update":
            _, w_ratio, v, demand = step
            w = w_ratio / 100.0 * v / fast._r
            out = [ctrl.update(w, v, demand) for ctrl in (fast, ref)]
        elif step[0] == "update_nonfinite":
            _, bad, which = step
            args = [30.0, 10.0, 1500.0]
            args[which] = bad
            out = [ctrl.update(*args) for ctrl in (fast, ref)]
        else:
            out = [getattr(ctrl, step[0])() for ctrl in (fast, ref)]
        assert repr(out[0]) == repr(out[1]), step
        assert _state(fast) == _state(ref), step


@compiled
@settings(max_examples=400, deadline=None)
@given(steps=st.lists(_sample, min_size=1, max_size=80), multiple_models=st.booleans(),
       window=st.sampled_from([2, 10]), dwell_s=st.sampled_from([0.0, 0.005]), tau_max_s=st.sampled_from([0.0, 0.04]))
def test_the_compiled_update_is_bit_identical(steps, multiple_models, window, dwell_s, tau_max_s):
    base = ControllerConfig()
    cfg = dataclasses.replace(base, window_s=window * base.period_s, switch_dwell_s=dwell_s, excitation_min=1e-12,
                              actuator_tau_max_s=tau_max_s)
    fast, ref = _pair(cfg, multiple_models)
    assert _state(fast) == _state(ref)
    _drive(fast, ref, steps)


@compiled
@pytest.mark.skipif(ls.ParameterErrorEstimator is ls.PyParameterErrorEstimator, reason="no compiled estimator")
@settings(max_examples=200, deadline=None)
@given(steps=st.lists(_sample, min_size=1, max_size=80), window=st.sampled_from([2, 10]),
       dwell_s=st.sampled_from([0.0, 0.005]))
def test_the_compiled_estimator_called_in_c_gives_the_same_floats(steps, window, dwell_s):
    """With the compiled estimator the compiled update calls it on doubles (estimator_api.h), the Python update
    through its methods and attributes: the same floats."""
    base = ControllerConfig()
    cfg = dataclasses.replace(base, window_s=window * base.period_s, switch_dwell_s=dwell_s, excitation_min=1e-12)
    fast, ref = AbsController(cfg, True), PyAbsController(cfg, True)
    assert type(fast._estimator) is type(ref._estimator) is ls.ParameterErrorEstimator
    assert _state(fast) == _state(ref)
    _drive(fast, ref, steps)


class _EstimatorUpdateOverridden(ls.ParameterErrorEstimator):
    """A subclass's own update: the compiled controller must call it through Python."""

    calls = 0

    def update(self, slip: float, phi: float, bu: float, bu_unc: float = 0.0) -> None:
        type(self).calls += 1
        super().update(slip, phi, bu, bu_unc)


class _EstimatorAttributeOverridden(ls.ParameterErrorEstimator):
    """A subclass's own window_full (an attribute, not a method): the compiled controller must read it through
    Python."""

    calls = 0

    @property
    def window_full(self) -> bool:
        type(self).calls += 1
        return bool(super().window_full)


class _EstimatorWithDict(ls.ParameterErrorEstimator):
    """A subclass with an instance dict, so that an instance's own update can hide the method."""


@compiled
@pytest.mark.skipif(ls.ParameterErrorEstimator is ls.PyParameterErrorEstimator, reason="no compiled estimator")
def test_an_estimator_whose_methods_or_attributes_are_overridden_is_called_through_python():
    """The compiled update calls the compiled estimator on doubles only where Python would run the compiled type's
    own methods and attributes (api_guard.h): a subclass's update, a subclass's window_full and an instance's own
    update are called, and the floats are those of the estimator called on doubles."""
    cfg = ControllerConfig()
    wrapped = [0]
    by_instance = _EstimatorWithDict(cfg.period_s, cfg.filter_a, cfg.window_samples, 1)

    def update(slip: float, phi: float, bu: float, bu_unc: float = 0.0, _bound=by_instance.update) -> None:
        wrapped[0] += 1
        _bound(slip, phi, bu, bu_unc)

    by_instance.update = update
    estimators = [_EstimatorUpdateOverridden(cfg.period_s, cfg.filter_a, cfg.window_samples, 1),
                  _EstimatorAttributeOverridden(cfg.period_s, cfg.filter_a, cfg.window_samples, 1), by_instance]
    _EstimatorUpdateOverridden.calls = _EstimatorAttributeOverridden.calls = 0
    called = [0, 0, 0]  # by the controller's update only (_state reads the attributes from Python too)
    for i, est in enumerate(estimators):
        direct, other = AbsController(cfg, True), AbsController(cfg, True)
        assert type(direct._estimator) is ls.ParameterErrorEstimator
        other._estimator = est
        for k in range(300):
            v = 25.0 - 0.01 * k
            before = _EstimatorUpdateOverridden.calls + _EstimatorAttributeOverridden.calls + wrapped[0]
            out = [ctrl.update(0.9 * v / direct._r, v, 1500.0) for ctrl in (direct, other)]
            called[i] += _EstimatorUpdateOverridden.calls + _EstimatorAttributeOverridden.calls + wrapped[0] - before
            assert repr(out[0]) == repr(out[1]), k
            assert _state(direct) == _state(other), k
        assert direct._estimator.window_full  # the window filled: its results, not only its NaNs, were compared
    assert all(n > 0 for n in called), called


@compiled
def test_a_closed_loop_stop_with_switches_is_bit_identical():
    """Each controller brakes its own quarter car on the paper's road (dry, wet-icy from 1 s to 4 s): the switch,
    clipping and projection paths, compared sample by sample."""
    sc = load_scenario("paper")
    cfg = sc.controller
    fast, ref = _pair(cfg, True)
    cars = [PythonQuarterCar(sc.vehicle, sc.actuator, sc.run.control_period_s, sc.run.vehicle_substeps,
                             sc.run.initial_speed_mps) for _ in range(2)]
    demand = sc.driver.brake_demand_nm
    switches = 0
    for k in range(int(sc.run.max_time_s / cfg.period_s)):
        if cars[0].stopped:
            break
        seg = sc.road.segments[sc.road.index_at(k * cfg.period_s, cars[0].distance_m)].shape
        out = []
        for ctrl, car in zip((fast, ref), cars):
            u = ctrl.update(car.wheel_speed_radps, car.speed_mps, demand)
            car.advance(u if ctrl.mode is EcuMode.ACTIVE else demand, seg.b, seg.c, seg.d, seg.e)
            out.append(u)
        assert repr(out[0]) == repr(out[1]), k
        assert _state(fast) == _state(ref), k
        switches += fast.switched_to != 0
    assert cars[0].stopped and switches >= 2


@compiled
def test_a_calibration_rebuild_carries_on_the_same():
    cfg = ControllerConfig()
    fast, ref = _pair(cfg, True)
    _drive(fast, ref, [("update", 90.0, 25.0 - 0.01 * k, 1500.0) for k in range(300)])
    new_cfg = dataclasses.replace(cfg, gamma=cfg.gamma * 2.0)
    fast2, ref2 = rebuild_controller(fast, new_cfg), rebuild_controller(ref, new_cfg)
    assert type(fast2) is AbsController and type(ref2) is AbsController  # the rebuild makes a compiled one
    _drive(fast2, ref2, [("update", 88.0, 22.0 - 0.01 * k, 1500.0) for k in range(300)])


@compiled
def test_the_compiled_update_raises_where_the_python_one_raises():
    for field in ("_r", "_m", "_gamma"):
        errors = []
        for cls in (AbsController, PyAbsController):
            ctrl = cls(ControllerConfig(), True)
            for _ in range(60):  # fill the window
                ctrl.update(80.0, 20.0, 1500.0)
            setattr(ctrl, field, 0.0)
            with pytest.raises(ZeroDivisionError) as info:
                ctrl.update(80.0, 20.0, 1500.0)
            errors.append(str(info.value))
        assert errors[0] == errors[1] == "float division by zero", field
    for cls in (AbsController, PyAbsController):
        ctrl = cls(ControllerConfig(), False)
        ctrl._shapes = ((10.0, math.inf, 0.97),)
        with pytest.raises(ValueError, match="math domain error"):
            ctrl.update(80.0, 20.0, 1500.0)


@compiled
def test_a_state_that_is_not_as_built_is_refused_not_written_out_of_bounds():
    ctrl = AbsController(ControllerConfig(), True)
    ctrl._lag = ctrl._lag[:-1]
    with pytest.raises(RuntimeError, match="not as built"):
        ctrl.update(80.0, 20.0, 1500.0)
    ctrl = AbsController(ControllerConfig(), True)
    ctrl.v_est.append(0.0)
    with pytest.raises(RuntimeError, match="not as built"):
        ctrl.update(80.0, 20.0, 1500.0)
    with pytest.raises(TypeError):
        ctrl.update(80.0, 20.0)
    with pytest.raises(TypeError):
        ctrl.update("80", 20.0, 1500.0)


@compiled
def test_the_modes_are_the_enum_members():
    ctrl = AbsController(ControllerConfig(), True)
    assert ctrl.mode is EcuMode.PASSIVE
    ctrl.update(80.0, 20.0, 1500.0)
    assert ctrl.mode is EcuMode.ACTIVE and isinstance(ctrl.update(80.0, 20.0, 1500.0), float)
    ctrl.update(80.0, 20.0, 0.0)
    assert ctrl.mode is EcuMode.PASSIVE


@compiled
@pytest.mark.parametrize("scenario", ["paper", "dry", "ice", "alternating", "paper_sensor", "split_distance",
                                      "mixed_time", "mixed_time:peak"])
@pytest.mark.parametrize("kind", ["acs", "acm"])
def test_whole_runs_are_bit_identical_with_either_controller(scenario, kind, monkeypatch):
    name, _, target = scenario.partition(":")
    sc = load_scenario(name)
    if target:  # several regressor shapes: the compiled controller runs the Python update
        sc = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, slip_target=target))
        assert AbsController(sc.controller, kind == "acm")._peak == (kind == "acm")
    fast = offline.simulate(sc, kind)
    monkeypatch.setattr(offline, "AbsController", PyAbsController)
    monkeypatch.setattr(controller_mod, "ParameterErrorEstimator", ls.PyParameterErrorEstimator)
    assert type(offline.make_controller(kind, sc.controller)) is PyAbsController
    ref = offline.simulate(sc, kind)
    assert fast.switch_events == ref.switch_events
    assert fast.trace.keys() == ref.trace.keys()
    for col in fast.trace:
        assert fast.trace[col].tobytes() == ref.trace[col].tobytes(), col
