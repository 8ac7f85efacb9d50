"""The four-channel ECU in closed loop with the four-wheel vehicle (plant_hil.runs.offline4w)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ecu.config4w import FourChannelConfig
from ecu.core.four_channel import Degraded
from plant_hil.runs.offline4w import LOCK_MIN_SPEED_MPS, LOCK_SLIP, simulate_4w
from plant_hil.runs.report4w import split_mu_comparison
from plant_hil.vehicle.limit4w import limit_stop4w
from plant_hil.vehicle.scenario4w import load_scenario4w

# (scenario, RMS bound, worst bound) of the reference-speed error while ABS regulates above 5 m/s
REF_TARGETS = [("r13h_high_mu", 0.01, 0.03), ("r13h_high_to_low", 0.01, 0.03), ("r13h_low_to_high", 0.01, 0.03),
               ("r13h_split_mu", 0.01, 0.03), ("r13h_low_mu", 0.015, 0.04)]
LOCK_MAX_S = 0.02


def _bounded(name, max_time_s=15.0):
    sc = load_scenario4w(name)
    return dataclasses.replace(sc, run=dataclasses.replace(sc.run, max_time_s=max_time_s))


@pytest.mark.parametrize(("name", "rms_max", "worst_max"), REF_TARGETS)
def test_stops_without_lock_and_the_reference_within_target(name, rms_max, worst_max):
    res = simulate_4w(_bounded(name), "acm")
    s, t = res.summary, res.trace
    assert s["stop_distance_m"] is not None  # it stopped within the bound
    assert s["reference_speed_error_periods"] > 1000  # measured over the stop, not a few frames
    assert s["reference_speed_error_rms"] <= rms_max
    assert s["reference_speed_error_max"] <= worst_max
    for w, longest in s["lock_longest_s"].items():
        assert longest <= LOCK_MAX_S, w
    # the summary's lock figure is what the trace says
    fast = t["vehicle_speed_mps"] > LOCK_MIN_SPEED_MPS
    assert s["lock_time_s"] == pytest.approx(
        float(np.sum(np.any([(t[f"slip_true_{w}"] > LOCK_SLIP) & fast for w in ("fl", "fr", "rl", "rr")], axis=0)))
        * 1e-3)
    # no physical limit is beaten, and where both sides share a road ABS beats the locked-wheel stop (on split mu
    # locked wheels stop shorter, with the car spinning)
    assert s["physical_limit_stop_m"] <= s["stop_distance_m"]
    sc = _bounded(name)
    if sc.road.left == sc.road.right:
        assert s["stop_distance_m"] < limit_stop4w(sc, "locked")[0]
    assert s["fallback_periods"] == 0


def test_paper_4w_stops_on_the_estimated_speed():
    res = simulate_4w(_bounded("paper_4w"), "acm")
    s = res.summary
    assert s["stop_distance_m"] is not None and s["ratio_to_limit"] < 1.05
    assert s["reference_speed_error_rms"] <= 0.01 and s["reference_speed_error_max"] <= 0.03
    assert max(s["lock_longest_s"].values()) <= LOCK_MAX_S
    assert abs(s["accel_offset_learnt_mps2"] - 0.05) < 0.01  # the vehicle's accelerometer offset, learnt
    # the ECU's reference is not the vehicle's speed: it differs, a little, all the way
    t = res.trace
    brk = (t["braking"] > 0.5) & (t["vehicle_speed_mps"] > 5.0)
    assert np.all(t["reference_speed_mps"][brk] != t["vehicle_speed_mps"][brk])


def test_a_radius_error_is_learnt_before_the_pedal():
    sc = _bounded("r13h_high_mu")
    sc = dataclasses.replace(sc, chassis=dataclasses.replace(sc.chassis, tyre_radius_scale=(1.0, 1.0, 1.03, 1.0)))
    s = simulate_4w(sc, "acm").summary
    assert abs(s["radius_scale_learnt"]["rl"] - 1.03) < 0.005
    assert s["reference_speed_error_rms"] <= 0.01


class _Identity:
    def to_ecu(self, *values):
        return values

    def to_plant(self, pressure, mode):
        return list(pressure)


def test_a_link_that_changes_nothing_changes_nothing():
    a = simulate_4w(_bounded("r13h_high_mu", 2.0), "acm")
    b = simulate_4w(_bounded("r13h_high_mu", 2.0), "acm", link=_Identity())
    for name in ("vehicle_speed_mps", "pressure_cmd_bar_fl", "reference_speed_mps", "wheel_pressure_bar_rr"):
        assert np.array_equal(a.trace[name], b.trace[name])


def test_a_lost_wheel_sensor_mid_stop_degrades_and_still_stops():
    def lose_fr(k, w, valid, inertial):
        if k >= 1500:
            valid[1] = False

    res = simulate_4w(_bounded("r13h_high_mu"), "acm", fault=lose_fr)
    s, t = res.summary, res.trace
    assert s["sensor_fault"] == {"fl": False, "fr": True, "rl": False, "rr": False}
    assert s["degraded_max"] == Degraded.REDUCED_ABS
    after = np.arange(len(t["time_s"])) > 1520
    assert np.all(t["abs_warning_lamp"][after] == 1.0)
    share = FourChannelConfig().lost_sensor_pressure_frac
    assert np.allclose(t["ecu_pressure_cmd_bar_fr"][after], share * t["ecu_pressure_cmd_bar_fl"][after], rtol=1e-12)
    assert s["stop_distance_m"] is not None and max(s["lock_longest_s"].values()) <= LOCK_MAX_S


def test_split_mu_yaw_delay_between_individual_and_select_low():
    r = split_mu_comparison(_bounded("r13h_split_mu", 25.0), "acm", FourChannelConfig())  # select-low: ~16 s
    c = r["cases"]
    assert c["yaw_delay"]["peak_yaw_rate_above_2mps_radps"] < c["individual"]["peak_yaw_rate_above_2mps_radps"]
    assert c["yaw_delay"]["max_steering_rad"] < c["individual"]["max_steering_rad"]
    assert c["individual"]["stop_distance_m"] < c["yaw_delay"]["stop_distance_m"] < c["select_low"]["stop_distance_m"]
    assert r["shorter_than_select_low"]
    # the split-mu targets: yaw and counter-steering at most half of individual control's (above 2 m/s and
    # over the whole stop), the stop at most 10 % longer
    assert r["yaw_ratio_to_individual"] <= 0.5 and r["yaw_ratio_to_individual_whole_stop"] <= 0.5
    assert r["steering_ratio_to_individual"] <= 0.5 and r["steering_ratio_to_individual_whole_stop"] <= 0.5
    assert r["stop_ratio_to_individual"] <= 1.10


def test_mild_braking_without_abs_keeps_the_reference():
    """A 0.5 g stop: no wheel in ABS, every wheel slips ~3 %; the reference does not follow the slipping wheels."""
    sc = _bounded("r13h_high_mu", 20.0)
    sc = dataclasses.replace(sc, driver=dataclasses.replace(sc.driver, pedal_target_bar=40.0))
    res = simulate_4w(sc, "acm")
    t = res.trace
    brk = (t["braking"] > 0.5) & (t["vehicle_speed_mps"] > 5.0)
    assert brk.sum() > 2000
    for w in ("fl", "fr", "rl", "rr"):
        assert not t[f"abs_active_{w}"][brk].any()
        assert t[f"slip_true_{w}"][brk].max() > 0.02  # the wheels do slip: following them would be 2-3 % low
    err = (t["reference_speed_mps"][brk] - t["vehicle_speed_mps"][brk]) / t["vehicle_speed_mps"][brk]
    assert np.sqrt(np.mean(err * err)) <= 0.01 and np.abs(err).max() <= 0.03


def test_inertial_sensor_lost_the_reference_comes_from_the_wheels():
    def lose_inertial(k, w, valid, inertial):
        if k >= 500:
            inertial[0] = False

    sc = _bounded("r13h_low_mu", 25.0)
    with_sensor = simulate_4w(sc, "acm").summary
    s = simulate_4w(sc, "acm", fault=lose_inertial).summary
    assert s["inertial_fault"] and not any(s["sensor_fault"].values())
    assert s["stop_distance_m"] is not None and max(s["lock_longest_s"].values()) <= LOCK_MAX_S
    # without the accelerometer only the under-braked wheel observes the speed: it is re-anchored far more often
    assert s["anchors"] > 3 * with_sensor["anchors"]


def test_peak_seeking_holds_with_the_brakes_off_their_calibration():
    """With the car's brakes 25 % stronger than the ECU's calibration, seeking must not stop longer than the fixed
    target does: the issue's robustness bound is 1.05x the limit, and the fixed target is the baseline."""
    sc = load_scenario4w("ice_4w")
    sc = dataclasses.replace(sc, brake=dataclasses.replace(sc.brake, front_gain_nm_per_bar=1.25 * 15.0))
    fixed = simulate_4w(sc, "acm", config=FourChannelConfig(peak_seek=False)).summary
    seek = simulate_4w(sc, "acm", config=FourChannelConfig(peak_seek=True)).summary
    assert seek["stop_distance_m"] <= fixed["stop_distance_m"], (seek["stop_distance_m"], fixed["stop_distance_m"])


@pytest.mark.parametrize(("path", "value"), [("brake.front_gain_nm_per_bar", 18.75),
                                             ("brake.front_gain_nm_per_bar", 11.25),
                                             ("chassis.wheel_inertia_kgm2", 2.04), ("chassis.mass_kg", 1421.29),
                                             ("modulator.tau_s", 0.04)])
def test_peak_seeking_on_wet_ice_with_the_car_off_its_calibration(path, value):
    """robustness_4w's rows (the ECU keeps its calibration): the car's deceleration measures the force, so seeking
    stops shorter than the fixed target with the brakes, the wheels or the car off the calibration, and no wheel
    locks; with a slow modulator the slip loop rings with the dither, which then stops."""
    sc = load_scenario4w("wet_ice_4w")
    sec, field = path.split(".")
    sc = dataclasses.replace(sc, **{sec: dataclasses.replace(getattr(sc, sec), **{field: value})})
    fixed = simulate_4w(sc, "acm", config=FourChannelConfig(peak_seek=False)).summary
    seek = simulate_4w(sc, "acm", config=FourChannelConfig(peak_seek=True)).summary
    assert seek["stop_distance_m"] < fixed["stop_distance_m"], (seek["stop_distance_m"], fixed["stop_distance_m"])
    assert max(seek["lock_longest_s"].values()) <= LOCK_MAX_S


@pytest.mark.parametrize("name", ["wet_4w", "ice_4w", "wet_ice_4w"])
def test_the_seeded_search_stops_shorter_than_one_from_the_fixed_target(name):
    """The wet peak (slip 0.09) and the ice peak (0.39) lie far from the controller's 0.2: a search that starts
    where the deceleration says the peak lies stops shorter than one that climbs there from 0.2 (a seed delay
    longer than the stop never seeds)."""
    sc = load_scenario4w(name)
    seeded = simulate_4w(sc, "acm").summary
    unseeded = simulate_4w(sc, "acm", config=FourChannelConfig(seek_seed_delay_s=1e3)).summary
    assert seeded["stop_distance_m"] < unseeded["stop_distance_m"], (seeded["stop_distance_m"],
                                                                      unseeded["stop_distance_m"])
    assert max(seeded["lock_longest_s"].values()) <= LOCK_MAX_S
