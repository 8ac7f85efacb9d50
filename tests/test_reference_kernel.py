"""The compiled reference speed (ecu/core/_native/reference_kernel.c) gives the very same floats as the Python one
(``PyReferenceSpeed``, the reference): period by period on random inputs (hypothesis: lost sensors, spikes,
inertial on and off, braking and rolling, resets), through the re-anchoring of long stops with and without the
inertial sensor, and over whole four-wheel runs."""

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

from ecu.config4w import FourChannelConfig
from ecu.core import four_channel
from ecu.core import reference_speed as ref_mod
from ecu.core.reference_speed import PyReferenceSpeed, ReferenceSpeed
from plant_hil.runs.offline4w import simulate_4w
from plant_hil.vehicle.scenario4w import load_scenario4w

compiled = pytest.mark.skipif(ref_mod.KERNEL != "compiled", reason="the compiled reference speed was not built here")

_STATE = ("speed_mps", "accel_mps2", "offset_mps2", "learning", "anchor_wheel", "anchors", "drift_bound_mps",
          "_started", "_a_hold", "_anchor_n", "_anchor_measure", "_since_anchor", "_v_before", "_next_anchor",
          "wheel_speed_mps", "radius_scale", "spike", "_prev", "_spike_run", "_above_run", "_prev_v", "_skipped",
          "_wheel_accel", "_gap_ring")
_R = FourChannelConfig().car.wheel_radius_m


def _state(ref) -> str:
    """Everything the four-channel logic reads and the next update starts from, as repr (bit-exact floats)."""
    return repr([(n, getattr(ref, n)) for n in _STATE])


def _pair(config: FourChannelConfig | None = None):
    config = config or FourChannelConfig()
    return ReferenceSpeed(config), PyReferenceSpeed(config)


def _step(fast, ref, args) -> None:
    out = [r.update(*args) for r in (fast, ref)]
    assert repr(out[0]) == repr(out[1]), args
    assert _state(fast) == _state(ref), args


def test_the_kernel_is_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine: the reference speed runs its Python update")
    if os.environ.get("ABS_HIL_KERNELS") == "python":
        pytest.skip("ABS_HIL_KERNELS=python: the Python reference was asked for")
    assert ref_mod.KERNEL == "compiled", "a C compiler is here but ecu/core/_native/reference_kernel.c is not built"
    assert ReferenceSpeed is not PyReferenceSpeed
    assert type(ReferenceSpeed(FourChannelConfig()).update).__name__ == "builtin_function_or_method"


_wheel = st.one_of(st.floats(0.0, 1.2), st.just(0.0), st.just(5.0))  # x the car's speed; 5x: a spike
_period = st.tuples(st.just("update"), st.floats(0.0, 45.0), st.lists(_wheel, min_size=4, max_size=4),
                    st.lists(st.booleans(), min_size=4, max_size=4), st.floats(-12.0, 3.0), st.floats(-5.0, 5.0),
                    st.booleans(), st.booleans(), st.booleans(), st.integers(1, 40))


@compiled
@settings(max_examples=300, deadline=None)
@given(steps=st.lists(st.one_of(_period, st.tuples(st.just("reset"))), min_size=1, max_size=40),
       ok_bias=st.booleans())
def test_the_compiled_update_is_bit_identical(steps, ok_bias):
    fast, ref = _pair()
    assert _state(fast) == _state(ref)
    for step in steps:
        if step[0] == "reset":
            fast.reset()
            ref.reset()
            assert _state(fast) == _state(ref)
            continue
        _, v, ratios, ok, ax, ay, inertial_ok, braking, abs_any, repeat = step
        if ok_bias:
            ok = [True] * 4
        w = [x * v / _R for x in ratios]
        for _ in range(repeat):  # held inputs over several periods: the runs (spikes, implausible) count up
            _step(fast, ref, (w, ok, ax, ay, inertial_ok, braking, abs_any))


@compiled
@pytest.mark.parametrize("inertial_ok", [True, False])
def test_a_long_stop_with_re_anchoring_is_bit_identical(inertial_ok):
    """Braked wheels slipping 4 % at -6 m/s^2 from 30 m/s: nothing observes the speed, so the drift bound grows
    and the rear wheels are re-anchored in turn (with the inertial sensor or from the wheels alone; down to 5 m/s,
    as the inertial sensor's slow drift reaches the threshold only below the default 10 m/s in these 4 s)."""
    cfg = FourChannelConfig()
    fast, ref = _pair(dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, anchor_min_speed_mps=5.0)))
    dt = FourChannelConfig().period_s
    v = 30.0
    ok = [True] * 4
    for _ in range(500):  # rolling unbraked first: observer and radius learning
        _step(fast, ref, ([v / _R * s for s in (1.0, 1.001, 0.999, 1.0)], ok, 0.02, 0.0, inertial_ok, False, False))
    anchored = 0
    for k in range(int(4.0 / dt)):
        v = max(0.0, v - 6.0 * dt)
        aw = fast.anchor_wheel
        slip = [0.04, 0.05, 0.03, 0.035]
        if aw >= 0:
            slip[aw] = 0.0  # the under-braked wheel rolls free
            anchored += 1
        _step(fast, ref, ([v * (1.0 - s) / _R for s in slip], ok, -6.0 + 0.03 * math.sin(k / 50), 0.1, inertial_ok,
                          True, True))
    assert fast.anchors >= 1 and anchored > 0


@compiled
def test_a_state_that_is_not_as_built_is_refused():
    r = ReferenceSpeed(FourChannelConfig())
    r.radius_scale = [1.0] * 3
    with pytest.raises(RuntimeError, match="not as built"):
        r.update([50.0] * 4, [True] * 4, 0.0, 0.0, True, False, False)
    r = ReferenceSpeed(FourChannelConfig())
    with pytest.raises(TypeError):
        r.update([50.0] * 4, [True] * 4, 0.0, 0.0, True, False)
    with pytest.raises(TypeError):
        r.update([50.0] * 4, [True] * 4, "0", 0.0, True, False, False)


@compiled
@pytest.mark.parametrize("name", ["paper_4w", "ice_4w", "r13h_split_mu"])
def test_whole_four_wheel_runs_are_bit_identical(name, monkeypatch):
    sc = load_scenario4w(name)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, max_time_s=min(sc.run.max_time_s, 6.0)))
    fast = simulate_4w(sc, "acm")
    monkeypatch.setattr(four_channel, "ReferenceSpeed", PyReferenceSpeed)
    assert type(four_channel.FourChannelAbs(FourChannelConfig(), sc.controller).reference) is PyReferenceSpeed
    ref = simulate_4w(sc, "acm")
    assert fast.trace.keys() == ref.trace.keys()
    for key in fast.trace:
        assert np.array_equal(fast.trace[key], ref.trace[key], equal_nan=True), key
    assert fast.summary["anchors"] == ref.summary["anchors"]
