"""The compiled controller writes its ECU trace row itself (``trace_row``, controller_kernel.c): the very bytes
the attribute-by-attribute pack (``EcuTrace._pack_python``, the reference) writes of the same state, with the same
switch events; in closed loop with switches (fixed and peak targets), on random input sequences with gaps and
non-finite samples, and a bank size other than the trace's falls back to the reference pack."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu.config import ControllerConfig
from ecu.core import controller as controller_mod
from ecu.core.controller import AbsController, EcuMode
from ecu.measurement import EcuTrace
from plant_hil.vehicle.model import PythonQuarterCar
from plant_hil.vehicle.scenario import load_scenario

compiled = pytest.mark.skipif(controller_mod.KERNEL != "compiled", reason="the compiled controller was not built here")


class _Pair:
    """Two traces of one controller: ``fast`` recorded by ``record`` (the kernel's row), ``ref`` by the reference
    pack."""

    def __init__(self, ctrl: AbsController, capacity: int) -> None:
        self.ctrl = ctrl
        n = len(ctrl.model_mu)
        self.fast, self.ref = EcuTrace(n, capacity), EcuTrace(n, capacity)

    def record(self, time_s: float) -> None:
        self.fast.record(time_s, self.ctrl)
        self.ref._pack_python(self.ref.n, time_s, self.ctrl)

    def check(self) -> None:
        assert self.fast.n == self.ref.n
        nbytes = self.fast.n * self.fast._row_bytes
        assert bytes(self.fast._bytes[:nbytes]) == bytes(self.ref._bytes[:nbytes])
        assert repr(self.fast.switch_events) == repr(self.ref.switch_events)
        assert self.fast._count[0] == self.ref._count[0] == self.fast.n


@compiled
@pytest.mark.parametrize("target", ["fixed", "peak"])
def test_closed_loop_rows_with_switches_are_the_reference_bytes(target):
    sc = load_scenario("paper")
    cfg = sc.controller if target == "fixed" else dataclasses.replace(sc.controller, slip_target="peak")
    ctrl = AbsController(cfg, True)
    car = PythonQuarterCar(sc.vehicle, sc.actuator, sc.run.control_period_s, sc.run.vehicle_substeps,
                           sc.run.initial_speed_mps)
    steps = int(sc.run.max_time_s / cfg.period_s)
    pair = _Pair(ctrl, steps)
    demand = sc.driver.brake_demand_nm
    for k in range(steps):
        if car.stopped:
            break
        seg = sc.road.segments[sc.road.index_at(k * cfg.period_s, car.distance_m)].shape
        u = ctrl.update(car.wheel_speed_radps, car.speed_mps, demand)
        car.advance(u if ctrl.mode is EcuMode.ACTIVE else demand, seg.b, seg.c, seg.d, seg.e)
        pair.record(k * cfg.period_s)
    pair.check()
    assert len(pair.fast.switch_events) >= 2 and pair.fast.n > 1000


_sample = st.one_of(
    st.tuples(st.just("update"), st.floats(0.0, 150.0), st.floats(0.0, 40.0), st.floats(-100.0, 3000.0)),
    st.tuples(st.just("update"), st.sampled_from([math.nan, math.inf]), st.just(10.0), st.just(1500.0)),
    st.tuples(st.just("sample_gap")), st.tuples(st.just("reset")))


@compiled
@settings(max_examples=200, deadline=None)
@given(steps=st.lists(_sample, min_size=1, max_size=60), multiple_models=st.booleans())
def test_random_rows_are_the_reference_bytes(steps, multiple_models):
    base = ControllerConfig()
    cfg = dataclasses.replace(base, window_s=2 * base.period_s, switch_dwell_s=0.0, excitation_min=1e-12)
    ctrl = AbsController(cfg, multiple_models)
    pair = _Pair(ctrl, len(steps))
    for i, step in enumerate(steps):
        if step[0] == "update":
            _, w_ratio, v, demand = step
            ctrl.update(w_ratio / 100.0 * v / ctrl._r if w_ratio == w_ratio and v else w_ratio, v, demand)
        else:
            getattr(ctrl, step[0])()
        pair.record(i * 1e-3)
    pair.check()


@compiled
def test_a_bank_other_than_the_traces_falls_back_to_the_reference_pack():
    ctrl = AbsController(ControllerConfig(), True)
    ctrl.update(90.0, 30.0, 1500.0)
    trace = EcuTrace(len(ctrl.model_mu) + 2, 4)  # two V columns more than the controller has
    assert ctrl.trace_row(trace._bytes, 0, 0.0, len(ctrl.model_mu) + 3) == -1  # nothing written
    trace.record(0.5, ctrl)
    assert trace.n == 1
    row = trace.columns()
    assert row["time_s"][0] == 0.5 and math.isnan(row[f"V_model_{len(ctrl.model_mu) + 2}"][0])


@compiled
def test_a_row_that_does_not_fit_is_refused():
    ctrl = AbsController(ControllerConfig(), True)
    trace = EcuTrace(len(ctrl.model_mu), 2)
    with pytest.raises(ValueError):
        ctrl.trace_row(trace._bytes, trace._row_bytes * 2 - 8, 0.0, len(ctrl.model_mu) + 1)
    with pytest.raises(ValueError):
        ctrl.trace_row(trace._bytes, -8, 0.0, len(ctrl.model_mu) + 1)
