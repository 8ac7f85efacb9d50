"""The four-wheel limit with the driver's pressure build-up (plant_hil.vehicle.apply_limit4w): a bound between the
peak-friction limit and every stop the model makes."""

import dataclasses

import pytest

from plant_hil.runs.offline4w import simulate_4w
from plant_hil.vehicle.apply_limit4w import apply_limit_stop4w
from plant_hil.vehicle.limit4w import limit_stop4w
from plant_hil.vehicle.scenario4w import load_scenario4w

ROADS = ("dry_4w", "wet_4w", "snow_4w", "ice_4w", "r13h_high_mu", "r13h_low_mu", "r13h_split_mu",
         "r13h_high_to_low", "r13h_low_to_high", "split_distance_4w", "wet_ice_4w", "paper_4w")


@pytest.mark.parametrize("name", ROADS)
def test_the_build_up_only_lengthens_the_limit_and_its_closed_form_end_is_exact(name):
    sc = load_scenario4w(name)
    limit, _ = limit_stop4w(sc)
    closed, closed_t = apply_limit_stop4w(sc)
    stepped, stepped_t = apply_limit_stop4w(sc, closed_form=False)
    assert closed > limit
    # the closed-form end (limit4w from the state where every brake outweighs its friction) equals integrating to
    # standstill to within what one 1 ms period moves the car at the switch (~v dt) and the Euler steps' error
    assert closed == pytest.approx(stepped, abs=0.05, rel=2e-4)
    assert closed_t == pytest.approx(stepped_t, abs=2e-3)


def test_an_instant_brake_application_gives_the_peak_friction_limit():
    sc = load_scenario4w("dry_4w")
    sc = dataclasses.replace(sc, driver=dataclasses.replace(sc.driver, pedal_rate_barps=1e9),
                             modulator=dataclasses.replace(sc.modulator, tau_s=0.0, build_rate_barps=1e9))
    limit, _ = limit_stop4w(sc)
    bound, _ = apply_limit_stop4w(sc)
    # only the first 1 ms period (no pressure yet) and the wheels' inertia separate them
    assert limit < bound < limit + sc.run.initial_speed_mps * sc.run.control_period_s + 0.1


def test_a_pedal_too_weak_to_reach_the_peak_is_brake_limited_all_the_way():
    """At 20 bar no wheel reaches its peak on dry: the stop is what the brakes alone give, a = sum F_brake / m."""
    sc = load_scenario4w("dry_4w")
    sc = dataclasses.replace(sc, driver=dataclasses.replace(sc.driver, pedal_target_bar=20.0))
    ch, br = sc.chassis, sc.brake
    r = ch.wheel_radius_m
    torque = sum(g * 20.0 for g in br.gains_nm_per_bar())
    a = torque / r / (ch.mass_kg + 4 * ch.wheel_inertia_kgm2 / r ** 2)  # the wheels' inertia rides with the car
    v0 = sc.run.initial_speed_mps
    bound, _ = apply_limit_stop4w(sc)
    assert bound == pytest.approx(v0 * v0 / (2 * a), rel=0.01)  # + the ~20 ms build, 0.5 % of the time here
    assert bound > 1.5 * limit_stop4w(sc)[0]


@pytest.mark.parametrize("name", ("dry_4w", "wet_4w", "r13h_high_mu", "wet_ice_4w"))
def test_no_stop_beats_the_bound(name):
    s = simulate_4w(load_scenario4w(name), "acm").summary
    assert s["stop_distance_m"] > s["apply_limit_stop_m"] > s["physical_limit_stop_m"]
    assert s["ratio_to_apply_limit"] == pytest.approx(s["stop_distance_m"] / s["apply_limit_stop_m"], rel=1e-12)
    assert s["apply_limit_ratio_to_limit"] == pytest.approx(s["apply_limit_stop_m"] / s["physical_limit_stop_m"],
                                                            rel=1e-12)
