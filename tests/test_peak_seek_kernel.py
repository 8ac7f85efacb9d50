"""The compiled peak seeking (ecu/core/_native/peak_seek_kernel.c) gives the very same floats as the Python one
(``PyPeakSeek``, the reference): period by period on random calls (hypothesis), through the gradient steps, road
changes and the resonance stop of a seek on a synthetic force-slip curve, and the whole four-channel ECU with
every kernel against every Python reference over whole four-wheel runs."""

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
from ecu.core import peak_seek as seek_mod
from ecu.core.four_channel import PyFourChannelAbs
from ecu.core.peak_seek import PeakSeek, PyPeakSeek
from ecu.core.reference_speed import PyReferenceSpeed
from plant_hil.runs import offline4w
from plant_hil.runs.offline4w import simulate_4w
from plant_hil.vehicle.scenario4w import load_scenario4w

compiled = pytest.mark.skipif(seek_mod.KERNEL != "compiled", reason="the compiled peak seeking was not built here")

_STATE = ("targets", "on", "high", "quiet", "_phase", "_n", "_s", "_d", "_share", "_halves", "seeded", "_entered",
          "_seed_d", "_seed_df", "_seed_sf", "_seed_dmax", "_seed_smax", "_seed_s0", "_fresh")


def _state(pk) -> str:
    return repr([(n, getattr(pk, n)) for n in _STATE])


def _pair(**fields):
    cfg = dataclasses.replace(FourChannelConfig(), **fields)
    return PeakSeek(cfg, ControllerConfig()), PyPeakSeek(cfg, ControllerConfig())


def _both(fast, ref, name, *args):
    out = [getattr(pk, name)(*args) for pk in (fast, ref)]
    assert repr(out[0]) == repr(out[1]), (name, args)
    assert _state(fast) == _state(ref), (name, args)


def test_the_kernel_is_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine: the peak seeking runs its Python methods")
    if os.environ.get("ABS_HIL_KERNELS") == "python":
        pytest.skip("ABS_HIL_KERNELS=python: the Python reference was asked for")
    assert seek_mod.KERNEL == "compiled", "a C compiler is here but ecu/core/_native/peak_seek_kernel.c was not built"
    assert type(PeakSeek(FourChannelConfig(), ControllerConfig()).target).__name__ == "builtin_function_or_method"


_period = st.tuples(st.booleans(), st.booleans(), st.floats(0.0, 1.2), st.floats(0.0, 1.2), st.booleans(),
                    st.lists(st.booleans(), min_size=4, max_size=4), st.floats(0.0, 40.0), st.floats(0.0, 0.5),
                    st.floats(-2.0, 12.0), st.floats(0.3, 0.8), st.booleans(), st.integers(1, 80))


@compiled
@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.one_of(_period, st.just("reset")), min_size=1, max_size=20))
def test_the_compiled_methods_are_bit_identical(steps):
    fast, ref = _pair()
    k = 0
    for step in steps:
        if step == "reset":
            fast.reset()
            ref.reset()
            assert _state(fast) == _state(ref)
            continue
        braking, front_active, m0, m1, inertial, active, v, slip, decel, share, rec, repeat = step
        for _ in range(repeat):
            k += 1
            _both(fast, ref, "begin", k, braking, front_active, [m0, m1, 0.5, 0.5], inertial)
            for i in range(4):
                _both(fast, ref, "target", i, active[i], v)
            if rec:
                _both(fast, ref, "record", slip, decel, share, v)
            _both(fast, ref, "end")


@compiled
@pytest.mark.parametrize("swing", [1.0, 6.0])  # the slip follows the dither, or rings far beyond it (resonance)
def test_a_seek_on_a_force_curve_is_bit_identical(swing):
    """The slip follows the target on a Magic-Formula-like curve whose grip drops by a third at period 4000 (a
    road change under the stencil)."""
    fast, ref = _pair()
    lam0 = fast.target0
    quiet = seeded = False
    for k in range(1, 8000):
        grip = 9.0 if k < 4000 else 6.0
        _both(fast, ref, "begin", k, True, True, [0.8, 0.8], True)
        t = [fast.target(i, True, 25.0) for i in range(4)]
        assert [repr(x) for x in t] == [repr(ref.target(i, True, 25.0)) for i in range(4)]
        slip = lam0 + swing * (t[0] - fast.targets[0])
        _both(fast, ref, "record", slip, grip * math.sin(1.9 * math.atan(12.0 * slip)), 0.62, 25.0)
        _both(fast, ref, "end")
        quiet |= fast.quiet
        seeded |= fast.seeded
    assert seeded  # the search started from the measured grip
    if swing == 1.0:
        assert fast.targets[0] != lam0  # it stepped
    else:
        assert quiet  # the resonance stop was taken (a road change or a new seed clears it again)


@compiled
@pytest.mark.parametrize("name", ["paper_4w", "wet_4w", "r13h_high_to_low", "r13h_split_mu"])
def test_every_kernel_against_every_reference_over_whole_runs(name, monkeypatch):
    sc = load_scenario4w(name)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, max_time_s=min(sc.run.max_time_s, 5.0)))
    fast = simulate_4w(sc, "acm")
    monkeypatch.setattr(offline4w, "FourChannelAbs", PyFourChannelAbs)
    monkeypatch.setattr(four_channel, "PeakSeek", PyPeakSeek)
    monkeypatch.setattr(four_channel, "ReferenceSpeed", PyReferenceSpeed)
    ref = simulate_4w(sc, "acm")
    for key in fast.trace:
        assert np.array_equal(fast.trace[key], ref.trace[key], equal_nan=True), key
    assert fast.summary["switch_events"] == ref.summary["switch_events"]
