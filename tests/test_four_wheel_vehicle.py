"""The four-wheel vehicle conserves what it should, brakes and yaws as physics says, and its limit is right."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_hil.vehicle.four_wheel import COLUMNS, FourWheelVehicle
from plant_hil.vehicle.limit4w import limit_stop4w
from plant_hil.vehicle.physical_limit import peak_friction
from plant_hil.vehicle.scenario4w import scenario4w_from_mapping
from plant_hil.vehicle.tyre import mu as mf_mu

G = 9.81
DRY = (10.0, 1.9, 0.9, 0.97)  # B C D E of the dry shape with peak 0.9


def scenario(road=None, **sections):
    """A four-wheel scenario from a plain table (road: both sides dry 0.9 unless given)."""
    data = {"vehicle": "four_wheel", "road": road or {"segments": [{"start": 0.0, "mu_peak": 0.9}]}}
    data.update(sections)
    return scenario4w_from_mapping(data, source="test")


SPLIT = {"left": {"segments": [{"start": 0.0, "mu_peak": 0.9}]},
         "right": {"segments": [{"start": 0.0, "mu_peak": 0.2}]}}
FAST_BRAKE = {"modulator": {"tau_s": 0.0, "build_rate_barps": 1e7, "dump_rate_barps": 1e7},
              "driver": {"pedal_rate_barps": 1e7}}


def run(veh, controller=None, periods=None):
    """Step ``veh`` until it finishes (or ``periods``); ``controller(veh)`` returns the four commands or None."""
    n = veh.max_periods if periods is None else periods
    for _ in range(n):
        if veh.finished:
            break
        veh.measure()
        veh.apply(None if controller is None else controller(veh))
    return veh


def slip_controller(target=0.12, gain=30.0, rear_select_low=True):
    """A truth-fed integral slip controller (test stand-in for an ABS): rear axle select-low if asked."""
    cmd = [0.0] * 4

    def ctl(veh):
        s = list(veh.slip_true)
        if rear_select_low:
            s[2] = s[3] = max(s[2], s[3])
        for i in range(4):
            cmd[i] = min(veh.master_pressure_bar, max(0.0, cmd[i] + gain * (target - s[i])))
        return cmd

    return ctl


def test_unbraked_car_keeps_speed_and_goes_straight():
    sc = scenario(run={"initial_speed_mps": 30.0}, driver={"pedal_target_bar": 0.0},
                  chassis={"tyre_radius_scale": [1.03, 0.97, 1.0, 1.01]})
    veh = run(FourWheelVehicle(sc), periods=3000)
    assert veh.k == 3000 and not veh.finished
    assert veh.speed_mps == 30.0
    assert veh.lateral_offset_m == 0.0 and veh.heading_rad == 0.0 and veh.yaw_rate_true_radps == 0.0
    assert veh.steering_angle_rad == 0.0
    for w, r in zip(veh.wheel_speed_true_radps, (1.03, 0.97, 1.0, 1.01)):
        assert w * 0.344 * r == pytest.approx(30.0, rel=1e-12)
    tr = veh.trace()
    assert np.all(tr["vehicle_speed_mps"] == 30.0) and np.all(tr["wheel_pressure_bar_fl"] == 0.0)


def test_rolling_before_the_pedal_and_time_counts_from_the_run_start():
    sc = scenario(driver={"brake_start_s": 1.5})
    veh = FourWheelVehicle(sc)
    run(veh, periods=1500)
    assert veh.time_s == pytest.approx(1.5) and veh.braking_started_s == 1.5
    tr = veh.trace()
    assert np.all(tr["master_pressure_bar"] == 0.0) and np.all(tr["vehicle_speed_mps"] == 40.0)
    run(veh, periods=100)
    assert veh.master_pressure_bar > 0.0 and veh.speed_mps < 40.0 and veh.distance_m > 0.0


def test_locked_wheel_stop_on_dry_ends_near_the_locked_tyre_limit():
    v0 = 25.0
    sc = scenario(run={"initial_speed_mps": v0}, **FAST_BRAKE)
    veh = run(FourWheelVehicle(sc))
    assert veh.stopped
    # every wheel locked slides at mu(1) of the road: a = mu(1) g whatever the load transfer
    hand = v0 * v0 / (2.0 * mf_mu(1.0, *DRY) * G)
    assert veh.distance_m == pytest.approx(hand, rel=0.02)
    assert veh.distance_m == pytest.approx(limit_stop4w(sc, "locked")[0], rel=0.02)
    o = veh.outcome()
    assert o["peak_yaw_rate_radps"] < 1e-9 and o["max_lateral_offset_m"] < 1e-9


def test_master_cylinder_pressure_on_a_homogeneous_road_stops_longer_than_the_limit():
    for road in ({"segments": [{"start": 0.0, "mu_peak": 0.9}]},
                 {"segments": [{"start": 0.0, "surface": "snow"}]}):
        sc = scenario(road=road, run={"initial_speed_mps": 30.0})
        veh = run(FourWheelVehicle(sc))
        limit = limit_stop4w(sc)[0]
        assert veh.stopped and veh.distance_m > limit * 1.03, (veh.distance_m, limit)
        assert veh.outcome()["fallback_periods"] == veh.k


def test_axle_loads_sum_to_weight_and_shift_forward_by_m_a_h_over_l():
    sc = scenario(**FAST_BRAKE)
    ch = sc.chassis
    veh = FourWheelVehicle(sc)
    f0, r0 = ch.static_axle_loads_n()
    assert f0 + r0 == pytest.approx(ch.mass_kg * G, rel=1e-12)
    assert f0 == pytest.approx(ch.mass_kg * G * ch.cog_to_rear_axle_m / ch.wheelbase_m, rel=1e-12)
    assert sum(veh.normal_load_n) == pytest.approx(ch.mass_kg * G, rel=1e-12)
    run(veh, periods=1500)  # 0.5 s of braking on locked wheels: a constant deceleration
    fz = veh.normal_load_n
    a = veh.accel_x_true_mps2
    assert a < -5.0
    assert sum(fz) == pytest.approx(ch.mass_kg * G, rel=1e-12)
    shift = -ch.mass_kg * a * ch.cog_height_m / ch.wheelbase_m
    assert fz[0] + fz[1] - f0 == pytest.approx(shift, rel=1e-9)
    assert r0 - (fz[2] + fz[3]) == pytest.approx(shift, rel=1e-9)
    assert fz[0] == pytest.approx(fz[1], rel=1e-12) and fz[2] == pytest.approx(fz[3], rel=1e-12)


def test_split_mu_pulls_towards_the_high_mu_side_and_the_driver_holds_the_lane():
    hands_off = run(FourWheelVehicle(scenario(road=SPLIT, run={"initial_speed_mps": 30.0},
                                              driver={"lane_keeping": False})), slip_controller())
    driver = run(FourWheelVehicle(scenario(road=SPLIT, run={"initial_speed_mps": 30.0})), slip_controller())
    # left (high mu) brakes harder: positive yaw, heading to the left, the car drifts left
    tr = hands_off.trace()
    brk = tr["braking"] > 0.5
    assert tr["yaw_rate_true_radps"][brk][:500].mean() > 0.0
    assert hands_off.heading_rad > 0.05 and hands_off.outcome()["max_lateral_offset_m"] > 1.0
    assert np.all(tr["steering_angle_rad"] == 0.0)
    oh, od = hands_off.outcome(), driver.outcome()
    assert od["max_heading_rad"] < 0.5 * oh["max_heading_rad"]
    assert od["max_lateral_offset_m"] < 0.5 * oh["max_lateral_offset_m"]
    assert od["peak_yaw_rate_radps"] < 0.5 * oh["peak_yaw_rate_radps"]
    assert driver.trace()["steering_angle_rad"].min() < -0.01, "the driver counter-steers to the right"


def test_locked_wheels_lose_the_lateral_force_and_the_car_yaws_on_split_mu():
    veh = run(FourWheelVehicle(scenario(road=SPLIT, run={"initial_speed_mps": 30.0}, driver={"lane_keeping": False})))
    assert veh.stopped and veh.outcome()["max_heading_rad"] > 0.5  # nothing holds the car: it spins to the left


def test_modulator_respects_rates_and_the_master_cylinder():
    sc = scenario(modulator={"tau_s": 0.01, "build_rate_barps": 2000.0, "dump_rate_barps": 3000.0})
    veh = FourWheelVehicle(sc)
    rng = np.random.default_rng(3)
    steps = [0.0, 250.0, 0.0, 80.0, 300.0, 5.0]

    def ctl(v):
        k = v.k
        if k % 200 == 0:
            ctl.cmd = [float(x) for x in rng.choice(steps, 4)]
        return ctl.cmd

    ctl.cmd = [0.0] * 4
    run(veh, ctl, periods=3000)
    tr = veh.trace()
    dt = sc.run.control_period_s
    for w in ("fl", "fr", "rl", "rr"):
        p = tr[f"wheel_pressure_bar_{w}"]
        dp = np.diff(p)
        assert dp.max() <= 2000.0 * dt + 1e-9 and dp.min() >= -3000.0 * dt - 1e-9
        assert dp.max() > 0.9 * 2000.0 * dt, "the build rate binds on a large step"
        assert np.all(p <= tr["master_pressure_bar"] + 1e-12) and np.all(p >= 0.0)
        assert np.all(tr[f"pressure_cmd_bar_{w}"] <= tr["master_pressure_bar"])
    assert tr["master_pressure_bar"].max() == pytest.approx(150.0)


def test_modulator_lag_is_first_order_on_small_steps():
    sc = scenario(modulator={"tau_s": 0.01}, driver={"pedal_rate_barps": 1e7})
    veh = FourWheelVehicle(sc)
    run(veh, periods=1001)  # the pedal is at full pressure
    run(veh, lambda v: [10.0] * 4, periods=10)  # one time constant, a step well inside the rate limits
    assert veh.wheel_pressure_bar[0] == pytest.approx(10.0 * (1.0 - math.exp(-1.0)), rel=1e-6)


def _hand_limit(sc, dt=5e-4):
    """Independent: explicit integration of v' = -a, a from a fixed-point iteration of sum mu_i F_z,i(a) / m."""
    ch = sc.chassis
    m, h, L, a_f, b = ch.mass_kg, ch.cog_height_m, ch.wheelbase_m, ch.cog_to_front_axle_m, ch.cog_to_rear_axle_m
    v, x, t = sc.run.initial_speed_mps, 0.0, 0.0
    for _ in range(1_000_000):
        mus = []
        for i in range(4):
            prof = sc.road.side_of_wheel(i)
            pos = t if prof.by == "time" else x - (0.0 if i < 2 else L)
            seg = [s for s in prof.segments if s.start <= pos] or [prof.segments[0]]
            mus.append(peak_friction(seg[-1].shape)[0])
        a = 0.0
        for _ in range(50):
            fzf = m * (G * b + a * h) / L / 2
            fzr = m * (G * a_f - a * h) / L / 2
            a = ((mus[0] + mus[1]) * fzf + (mus[2] + mus[3]) * fzr) / m
        if v - a * dt <= 0.0:
            return x + v * v / (2 * a)
        x += v * dt - 0.5 * a * dt * dt
        v -= a * dt
        t += dt
    raise AssertionError("no stop")


@pytest.mark.parametrize("road,v0", [
    ({"segments": [{"start": 0.0, "mu_peak": 0.9}]}, 30.0),
    ({"segments": [{"start": 0.0, "mu_peak": 0.9}, {"start": 1.0, "mu_peak": 0.2}, {"start": 4.0, "mu_peak": 0.9}]},
     40.0),
    ({"by": "distance", "segments": [{"start": 0.0, "mu_peak": 0.9},
                                     {"start": 20.0, "mu_peak": 0.3, "surface": "snow"}]}, 27.78),
    ({"left": {"segments": [{"start": 0.0, "mu_peak": 0.9}]},
      "right": {"by": "distance", "segments": [{"start": 0.0, "mu_peak": 0.2}, {"start": 30.0, "mu_peak": 0.9}]}},
     30.0),
])
def test_limit_against_an_independent_integration(road, v0):
    sc = scenario(road=road, run={"initial_speed_mps": v0})
    assert limit_stop4w(sc)[0] == pytest.approx(_hand_limit(sc), rel=2e-3)


def test_limit_on_a_homogeneous_road_is_v2_over_2_mu_g():
    for mu_peak in (0.9, 0.5, 0.2):
        sc = scenario(road={"segments": [{"start": 0.0, "mu_peak": mu_peak}]}, run={"initial_speed_mps": 30.0})
        dist, time_s = limit_stop4w(sc)
        assert dist == pytest.approx(30.0 ** 2 / (2 * mu_peak * G), rel=1e-9)
        assert time_s == pytest.approx(30.0 / (mu_peak * G), rel=1e-9)


def test_distance_segments_reach_the_rear_axle_a_wheelbase_later():
    road = {"by": "distance", "segments": [{"start": 0.0, "mu_peak": 0.9}, {"start": 10.0, "surface": "ice"}]}
    veh = run(FourWheelVehicle(scenario(road=road, run={"initial_speed_mps": 20.0})), slip_controller())
    tr = veh.trace()
    x = tr["distance_m"]
    front = x[np.argmax(tr["mu_true_fl"] < 0.5)]
    rear = x[np.argmax(tr["mu_true_rl"] < 0.5)]
    assert front == pytest.approx(10.0, abs=0.05)
    assert rear == pytest.approx(10.0 + 2.579, abs=0.05)


def sine_pressure(veh):
    """Open-loop commands through lock and recovery: 3 Hz between 0 and 120 bar front, 0 and 50 bar rear."""
    a = math.sin(2.0 * math.pi * 3.0 * veh.time_s)
    return [60.0 + 60.0 * a, 60.0 + 60.0 * a, 25.0 + 25.0 * a, 25.0 + 25.0 * a]


@pytest.mark.parametrize("road,make_ctl", [(None, lambda: sine_pressure), (SPLIT, lambda: sine_pressure),
                                           (None, lambda: slip_controller(gain=10.0))])
def test_substeps_converge(road, make_ctl):
    outs = []
    for n in (4, 32):
        sc = scenario(road=road, run={"initial_speed_mps": 20.0, "vehicle_substeps": n})
        veh = run(FourWheelVehicle(sc), make_ctl())
        assert veh.stopped
        outs.append((veh.distance_m, veh.outcome()["max_heading_rad"], veh.trace()))
    (d4, h4, t4), (d32, h32, t32) = outs
    assert d4 == pytest.approx(d32, rel=2e-3)
    assert h4 == pytest.approx(h32, rel=1e-2, abs=1e-9)
    k = min(len(t4["time_s"]), len(t32["time_s"])) - 50  # the last periods: one run has stopped
    assert np.max(np.abs(t4["vehicle_speed_mps"][:k] - t32["vehicle_speed_mps"][:k])) < 0.05


def test_deterministic_for_a_seed_and_the_seed_matters():
    def sensed(seed):
        veh = FourWheelVehicle(scenario(sensor={"seed": seed}))
        rows = []
        for _ in range(1500):
            veh.measure()
            rows.append((*veh.wheel_speed_radps, veh.pedal_pressure_bar, veh.accel_x_mps2, veh.accel_y_mps2,
                         veh.yaw_rate_radps))
            veh.apply(None)
        return np.array(rows), veh.trace()

    a, ta = sensed(7)
    b, tb = sensed(7)
    c, _ = sensed(8)
    assert np.array_equal(a, b)
    assert all(np.array_equal(ta[n], tb[n]) for n in COLUMNS)
    assert not np.array_equal(a, c)


def test_sensors_carry_the_offsets_and_the_noise():
    sc = scenario(sensor={"accel_x_offset_mps2": 0.05, "accel_y_offset_mps2": -0.04, "accel_noise_std_mps2": 0.05,
                          "yaw_rate_offset_radps": 0.002}, driver={"brake_start_s": 2.0})
    veh = FourWheelVehicle(sc)
    ax, ay, yr, ws = [], [], [], []
    for _ in range(1900):  # unbraked rolling: true accelerations and yaw rate are 0
        veh.measure()
        ax.append(veh.accel_x_mps2)
        ay.append(veh.accel_y_mps2)
        yr.append(veh.yaw_rate_radps)
        ws.append(veh.wheel_speed_radps[0])
        veh.apply(None)
    assert np.mean(ax) == pytest.approx(0.05, abs=0.006) and np.mean(ay) == pytest.approx(-0.04, abs=0.006)
    assert np.std(ax) == pytest.approx(0.05, rel=0.1)
    assert np.mean(yr) == pytest.approx(0.002, abs=0.0006)
    assert np.mean(ws) == pytest.approx(40.0 / 0.344, abs=0.003) and np.std(ws) > 0.0


def test_trace_columns_are_named_per_wheel_and_preallocated():
    veh = run(FourWheelVehicle(scenario()), periods=10)
    tr = veh.trace()
    assert set(tr) == set(COLUMNS) and all(len(c) == 10 for c in tr.values())
    for g in ("wheel_pressure_bar", "slip_true", "mu_true", "normal_load_n"):
        assert all(f"{g}_{w}" in tr for w in ("fl", "fr", "rl", "rr"))
    assert veh.max_periods == round((1.0 + 20.0) / 1e-3) + 1
    done = run(FourWheelVehicle(scenario(run={"max_time_s": 0.01})))
    assert done.finished and not done.stopped and done.k == done.max_periods
    with pytest.raises(RuntimeError):
        done.apply(None)


def test_compiled_loop_is_bit_identical_to_the_python_reference(monkeypatch):
    from plant_hil.vehicle import four_wheel

    if four_wheel.KERNEL != "compiled":
        pytest.skip("four_wheel_kernel is not built here (setup.py builds it where a C compiler is found)")
    cases = [(None, lambda: sine_pressure), (SPLIT, lambda: sine_pressure), (SPLIT, slip_controller),
             (None, lambda: None),
             ({"by": "distance", "segments": [{"start": 0.0, "mu_peak": 0.9}, {"start": 15.0, "surface": "ice"}]},
              slip_controller)]
    for road, make_ctl in cases:
        sc = scenario(road=road, run={"initial_speed_mps": 20.0})
        compiled = run(FourWheelVehicle(sc), make_ctl()).trace()
        with monkeypatch.context() as mp:
            mp.setattr(four_wheel, "_kernel", None)
            python = run(FourWheelVehicle(sc), make_ctl()).trace()
        assert all(np.array_equal(compiled[n], python[n]) for n in COLUMNS), road


@pytest.mark.parametrize("v0", [10.0, 20.0])
def test_steady_cornering_matches_the_linear_single_track_model(v0):
    """Equal cornering stiffness per load front and rear is neutral steer: yaw rate v delta / L, a_y = v r."""
    delta = 0.005
    sc = scenario(run={"initial_speed_mps": v0},
                  driver={"lane_keeping": False, "fixed_steering_rad": delta, "pedal_target_bar": 0.0})
    veh = run(FourWheelVehicle(sc), periods=3000)
    v = veh.speed_mps
    assert veh.yaw_rate_true_radps == pytest.approx(v * delta / sc.chassis.wheelbase_m, rel=0.01)
    assert veh.accel_y_true_mps2 == pytest.approx(v * veh.yaw_rate_true_radps, rel=0.01)
    assert veh.steering_angle_rad == delta and veh.heading_rad > 0.0  # held, and turning left
