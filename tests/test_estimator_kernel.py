"""The compiled estimator (ecu/core/_native/estimator_kernel.c) gives the very same floats as the Python one
(``PyParameterErrorEstimator``, the reference) on every sample sequence: one shape and several, gaps, resets, the
periodic rebuild of the running sums, NaN and infinite inputs; and whole ACM runs are bit-identical either way."""

from __future__ import annotations

import math
import os
import shutil
import sysconfig

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu.core import controller as controller_mod
from ecu.core import lyapunov_switching as ls
from ecu.core.lyapunov_switching import ParameterErrorEstimator, PyParameterErrorEstimator
from plant_hil.runs.offline import simulate
from plant_hil.vehicle.scenario import load_scenario

compiled = pytest.mark.skipif(ls.KERNEL != "compiled", reason="the compiled estimator was not built here")


def _state(est) -> str:
    """Everything the controller reads, as repr (bit-exact floats; NaN == NaN)."""
    return repr((list(est.theta_all), list(est.resid_all), list(est.bias_all), list(est.exc_all), est.excitation,
                 est.theta_ls, est.window_full, [est.spread(s) for s in range(len(est.theta_all))]))


def test_the_kernel_is_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine: the controller runs the Python estimator")
    if os.environ.get("ABS_HIL_KERNELS") == "python":
        pytest.skip("ABS_HIL_KERNELS=python: the Python reference was asked for")
    assert ls.KERNEL == "compiled", "a C compiler is here but ecu/core/_native/estimator_kernel.c is not built"
    assert ParameterErrorEstimator is not PyParameterErrorEstimator
    assert ls._kernel.RESUM_EVERY == ls._RESUM_EVERY


_x = st.floats(-50.0, 50.0)
_step = st.one_of(
    st.tuples(st.just("push"), st.floats(-0.5, 1.5), st.lists(_x, min_size=3, max_size=3), _x, st.floats(0.0, 50.0)),
    st.tuples(st.just("gap")), st.tuples(st.just("reset")))


@compiled
@settings(max_examples=600, deadline=None)
@given(steps=st.lists(_step, min_size=1, max_size=120), n_shapes=st.sampled_from([1, 3]),
       window=st.sampled_from([1, 5, 50]), filter_a=st.sampled_from([0.0, 100.0, 2000.0]))
def test_the_compiled_estimator_is_bit_identical(steps, n_shapes, window, filter_a):
    fast = ParameterErrorEstimator(1e-3, filter_a, window, n_shapes)
    ref = PyParameterErrorEstimator(1e-3, filter_a, window, n_shapes)
    assert _state(fast) == _state(ref)
    for st_ in steps:
        if st_[0] == "push":
            _, slip, phis, bu, unc = st_
            for est in (fast, ref):
                if n_shapes == 1:
                    est.update(slip, phis[0], bu, unc)
                else:
                    est.update_shapes(slip, phis, bu, unc)
        else:
            for est in (fast, ref):
                getattr(est, st_[0])()
        assert _state(fast) == _state(ref)


@compiled
@pytest.mark.parametrize("n_shapes", [1, 2])
def test_the_running_sums_are_rebuilt_the_same(n_shapes):
    """Past _RESUM_EVERY pushes both rebuild their sums from the ring, left to right."""
    fast = ParameterErrorEstimator(1e-3, 100.0, 37, n_shapes)
    ref = PyParameterErrorEstimator(1e-3, 100.0, 37, n_shapes)
    for k in range(2 * ls._RESUM_EVERY + 100):
        slip = 0.1 + 0.05 * math.sin(k * 0.013)
        phis = [-30.0 * (1.0 + 0.1 * s) * math.cos(k * 0.007 + s) for s in range(n_shapes)]
        for est in (fast, ref):
            est.update_shapes(slip, phis, 3.0 + math.sin(k * 0.02), 0.1)
        if k % 97 == 0 or ls._RESUM_EVERY - 2 <= k % ls._RESUM_EVERY <= ls._RESUM_EVERY:
            assert _state(fast) == _state(ref), k
    assert fast._pushes == ref._pushes < 200  # rebuilt twice


@compiled
def test_non_finite_inputs_propagate_the_same():
    fast, ref = ParameterErrorEstimator(1e-3, 100.0, 5), PyParameterErrorEstimator(1e-3, 100.0, 5)
    for x in (0.1, math.nan, 0.2, math.inf, -math.inf, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8):
        for est in (fast, ref):
            est.update(x, -20.0, 2.0, 0.0)
        assert _state(fast) == _state(ref)


@compiled
def test_bad_calls_are_refused():
    est = ParameterErrorEstimator(1e-3, 100.0, 5, 2)
    with pytest.raises(ValueError, match="update_shapes"):
        est.update(0.1, -20.0, 2.0)
    with pytest.raises(IndexError):
        est.update_shapes(0.1, [-20.0], 2.0)
    with pytest.raises(TypeError):
        est.update_shapes(0.1, -20.0, 2.0)
    with pytest.raises(TypeError):
        est.update_shapes(0.1, ["x", 1.0], 2.0)
    with pytest.raises(ValueError, match="window_samples"):
        ParameterErrorEstimator(1e-3, 100.0, 0)
    est.theta_all.append(1.0)  # a list the kernel writes into was resized: refused, never written out of bounds
    with pytest.raises(RuntimeError, match="resized"):
        est.update_shapes(0.1, [-20.0, -21.0], 2.0)
    with pytest.raises(AttributeError):
        est.theta_all = [0.0, 0.0]


@compiled
@pytest.mark.parametrize("scenario", ["paper", "mixed_time"])  # one shape ("fixed"); several ("peak")
def test_a_whole_acm_run_is_bit_identical_with_either_estimator(scenario, monkeypatch):
    sc = load_scenario(scenario)
    assert type(controller_mod.AbsController(sc.controller, True)._estimator) is ParameterErrorEstimator
    fast = simulate(sc, "acm")
    monkeypatch.setattr(controller_mod, "ParameterErrorEstimator", PyParameterErrorEstimator)
    assert type(controller_mod.AbsController(sc.controller, True)._estimator) is PyParameterErrorEstimator
    ref = simulate(sc, "acm")
    assert fast.switch_events == ref.switch_events and fast.switch_events
    assert fast.trace.keys() == ref.trace.keys()
    for col in fast.trace:
        assert fast.trace[col].tobytes() == ref.trace[col].tobytes(), col
