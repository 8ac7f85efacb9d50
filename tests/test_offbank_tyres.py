"""slip_target = "peak" off the model bank: tyres in no (shape, peak) model of the bank, and calibrations that
are not the vehicle's.  The switch keeps (42)'s margin for every switch, resets theta_hat from the LS estimate
when that is far from every model of its shape, probes only after a change of surface or grip, and falls back to
the fixed target when the surface keeps changing (a limit cycle between shapes).  Offline runs are
deterministic; each stop from 30 m/s costs ~0.1-0.3 s."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import pytest

from plant_hil.runs.offline import simulate
from plant_hil.vehicle.scenario import RoadProfile, Scenario, load_scenario

TYRES = load_scenario("offbank_tyres")
NAMES = [seg.surface for seg in TYRES.road.segments]


def _mode(sc: Scenario, mode: str) -> Scenario:
    return dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, slip_target=mode))


def uniform(name: str) -> Scenario:
    """The tyre ``name`` of offbank_tyres alone, a panic stop from 30 m/s."""
    seg = TYRES.road.segments[NAMES.index(name)]
    return dataclasses.replace(TYRES, name=name, road=RoadProfile("time", (dataclasses.replace(seg, start=0.0),)),
                               run=dataclasses.replace(TYRES.run, initial_speed_mps=30.0))


@cache
def run(name: str, mode: str) -> dict:
    sc = TYRES if name == "offbank_tyres" else uniform(name)
    return simulate(_mode(sc, mode), "acm").summary


@pytest.mark.parametrize("name", NAMES + ["offbank_tyres"])
def test_at_most_two_switches_per_road_change(name):
    n_changes = len(TYRES.road.segments) if name == "offbank_tyres" else 1
    sw = run(name, "peak")["switches"]
    assert len(sw) <= 2 * n_changes, sw


@pytest.mark.parametrize("name", NAMES + ["offbank_tyres"])
def test_never_longer_than_the_fixed_target_by_half_a_percent(name):
    peak, fixed = run(name, "peak"), run(name, "fixed")
    assert peak["stop_distance_m"] <= 1.005 * fixed["stop_distance_m"], (peak["stop_distance_m"],
                                                                         fixed["stop_distance_m"])


ONSET = pytest.mark.xfail(strict=True, reason="the onset at the bank's first peak slip (dry 0.18) until the first "
                                              "identification (~0.1 s) costs ~0.9 % of this 30 m/s stop on a curve "
                                              "peaking at 0.65 and the climb beyond ice's 0.39 ~0.3 %: with the "
                                              "target known from the start the slip loop stops at 1.011x")


@pytest.mark.parametrize("name", ["dry", "gravel", "snow", "wet", pytest.param("flat-topped", marks=ONSET),
                                  "late-peak ice"])
def test_stops_within_two_percent_of_the_physical_limit(name):
    ratio = run(name, "peak")["stop_distance_ratio_to_limit"]
    assert ratio <= 1.02, ratio


def test_the_grip_of_a_shape_off_its_peaks_is_the_ls_estimate():
    """Snow at 0.5 (the bank's snow peaks are 0.2 and 0.35): one switch, to the snow shape, and theta_hat then
    near 0.5 rather than the 0.35 model: the LS reset, not the nearest model."""
    res = simulate(_mode(uniform("snow"), "peak"), "acm")
    sw = res.summary["switches"]
    assert len(sw) == 1 and res.summary["model_bank_surface"][sw[0][1] - 1] == "snow"
    tr = res.trace
    k = int((sw[0][0] + 0.2) / TYRES.run.control_period_s)
    assert abs(tr["mu_hat"][k] - 0.5) < 0.03, tr["mu_hat"][k]


def test_a_limit_cycle_between_shapes_falls_back_to_the_fixed_target():
    """Wet road, the wheel radius 3 % above the ECU's calibration: the slip the ECU computes is off, so at the wet
    target the dry shape fits and at the dry target the wet one (a limit cycle that no margin on V stops).  After
    ``surface_changes_max`` changes within ``surface_chatter_s`` the fixed target holds; the changes of surface
    stay few over the stop and the stop is no longer than the fixed target's."""
    sc = load_scenario("wet")
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, initial_speed_mps=30.0),
                             vehicle=dataclasses.replace(sc.vehicle, wheel_radius_m=sc.vehicle.wheel_radius_m * 1.03))
    peak = simulate(_mode(sc, "peak"), "acm")
    fixed = simulate(_mode(sc, "fixed"), "acm").summary
    surf = peak.summary["model_bank_surface"]
    shapes = [surf[j - 1] for _, j in peak.summary["switches"]]
    changes = sum(1 for a, b in zip(shapes, shapes[1:]) if a != b)
    t_stop = peak.summary["stop_time_s"]
    cfg = sc.controller
    bound = (cfg.surface_changes_max + 1) * (1.0 + math.log2(t_stop / cfg.surface_chatter_s + 1.0))
    assert changes <= bound, (shapes, bound)
    held = (peak.trace["slip_target"] == cfg.target_slip) & (peak.trace["abs_active"] > 0.5)
    assert held.sum() * cfg.period_s >= cfg.surface_chatter_s  # the fixed target held at least one hold long
    assert peak.summary["stop_distance_m"] <= 1.005 * fixed["stop_distance_m"]


@pytest.mark.parametrize("name", ["flat-topped", "late-peak ice"])
def test_a_curve_peaking_beyond_the_bank_is_braked_beyond_the_banks_peak_slip(name):
    """The climb (ecu/core/peak_climb.py): on the bank's latest-peaking shape (ice, 0.39) the target steps beyond
    and the stretched shape fitted through the two measured frictions gives the target: past 0.55 on both curves
    (peaks 0.60-0.65), never above the calibrated ceiling, with no switch for it."""
    res = simulate(_mode(uniform(name), "peak"), "acm")
    cfg = TYRES.controller
    tr = res.trace
    braking = (tr["abs_active"] > 0.5) & (tr["vehicle_speed_mps"] > 10.0) & (tr["time_s"] > 0.5)
    targets = tr["slip_target"][braking]
    assert targets.min() > 0.55 and targets.max() <= cfg.peak_slip_max, (targets.min(), targets.max())
    assert len(res.summary["switches"]) == 1


def test_the_climb_comes_back_on_a_bank_curve():
    """Ice itself (a bank shape): the step beyond its peak finds no rise, the fit gives the bank's own peak, and
    the target is ice's peak slip again within a few settle times."""
    from ecu.core.slip_model import peak_slip

    sc = load_scenario("ice")
    res = simulate(_mode(sc, "peak"), "acm")
    cfg = sc.controller
    ice = next(s for s in cfg.surfaces if s.name == "ice")
    tr = res.trace
    late = (tr["abs_active"] > 0.5) & (tr["time_s"] > 1.0) & (tr["vehicle_speed_mps"] > 5.0)
    assert abs(tr["slip_target"][late] - peak_slip(ice.b, ice.c, ice.e)).max() < 0.01


def test_the_fit_recovers_a_stretched_shape_and_the_banks_own_peak():
    """fitted_peak: through two points of a curve that is the ice shape stretched along the slip axis it gives that
    curve's peak; through two points of the ice curve itself, the ice peak; a steeper rise than a curve peaking at
    the ceiling gives the ceiling."""
    from ecu.core.peak_climb import fitted_peak
    from ecu.core.slip_model import mf_shape, peak_slip

    ice = (4.0, 2.0, 1.0)
    p = peak_slip(*ice)
    for b_road in (2.6, 3.0, 3.5):
        road = (b_road, 2.0, 1.0)
        ratio = mf_shape(0.47, *road) / mf_shape(0.389, *road)
        assert fitted_peak(ice, p, 0.389, 0.47, ratio, 0.8) == pytest.approx(peak_slip(*road), abs=1e-6)
    ratio = mf_shape(0.47, *ice) / mf_shape(0.3, *ice)
    assert fitted_peak(ice, p, 0.3, 0.47, ratio, 0.65) == pytest.approx(p, abs=1e-6)
    assert fitted_peak(ice, p, 0.389, 0.47, 0.47 / 0.389, 0.65) == 0.65


def test_the_climb_follows_a_road_change_onto_a_late_peak():
    """The whole offbank_tyres road: after the change from gravel to the flat-topped curve (by distance, 55 m) the
    probe runs, then the climb; on the second half of that segment the target is beyond 0.55."""
    res = simulate(_mode(TYRES, "peak"), "acm")
    tr = res.trace
    seg = [s.start for s in TYRES.road.segments]
    i = NAMES.index("flat-topped")
    lo, hi = seg[i], seg[i + 1]
    on = (tr["distance_m"] >= 0.5 * (lo + hi)) & (tr["distance_m"] < hi)
    assert on.any() and tr["slip_target"][on].min() > 0.55, tr["slip_target"][on].min()


def test_a_ceiling_at_the_banks_latest_peak_disables_the_climb():
    """peak_slip_max at or below the bank's latest peak slip: the target never goes beyond the bank's peaks."""
    from ecu.core.slip_model import peak_slip

    sc = _mode(uniform("late-peak ice"), "peak")
    latest = max(peak_slip(s.b, s.c, s.e) for s in sc.controller.surfaces)
    sc = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller, peak_slip_max=latest))
    tr = simulate(sc, "acm").trace
    assert tr["slip_target"].max() <= latest
    with_climb = run("late-peak ice", "peak")["stop_distance_m"]
    assert with_climb < simulate(sc, "acm").summary["stop_distance_m"]
