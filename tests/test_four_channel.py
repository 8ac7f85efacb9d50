"""The four-channel ECU logic on synthetic inputs (ecu.core.four_channel): axle strategies, thresholds, EBD,
degraded modes, and that its output depends on its inputs only."""

from __future__ import annotations

import dataclasses

import pytest

from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig, load_four_channel_config
from ecu.core.controller import EcuMode
from ecu.core.four_channel import Degraded, FourChannelAbs, PyFourChannelAbs
from ecu.typed_config import ConfigError

R = 0.344
DT = 1e-3
ROLL = 1000  # periods of unbraked rolling first (the reference and offset settle)


class Feed:
    """Drives a FourChannelAbs with a synthetic car: speed v(k), wheel slips slip(k, i), pedal(k)."""

    def __init__(self, abs4, v0=25.0, decel=0.0):
        self.abs4 = abs4
        self.v0 = v0
        self.decel = decel
        self.k = 0
        self.valid = [True] * 4
        self.w = [0.0] * 4

    def speed(self, k):
        return max(0.0, self.v0 - self.decel * max(0, k - ROLL) * DT)

    def step(self, slip=lambda k, i: 0.0, pedal=0.0, valid=None, inertial=True, wheel_override=None, received=None):
        k = self.k
        v = self.speed(k)
        for i in range(4):
            self.w[i] = v * (1.0 - slip(k, i)) / R
        if wheel_override is not None:
            wheel_override(self.w)
        a = (self.speed(k + 1) - v) / DT
        out = self.abs4.update(self.w, valid or self.valid, pedal, a, 0.0, 0.0, inertial, received)
        self.k += 1
        return list(out)

    def roll(self, n=ROLL):
        for _ in range(n):
            self.step()


def make(**abs_overrides):
    cfg = load_four_channel_config(abs_overrides)
    return FourChannelAbs(cfg, ControllerConfig(), "acm")


def test_rear_axle_select_low():
    abs4 = make()
    f = Feed(abs4, decel=3.0)
    f.roll()
    outs = [f.step(slip=lambda k, i: 0.3 if i == 2 else 0.01, pedal=60.0) for _ in range(200)]
    assert abs4.abs_active[2] and not abs4.abs_active[3]
    assert all(o[2] == o[3] for o in outs[50:])
    assert outs[-1][3] < 60.0 - 1.0  # the stable rear wheel follows its locking neighbour down
    assert outs[-1][0] == outs[-1][1] == 60.0  # the fronts keep the driver's pressure


def test_front_yaw_moment_build_up_delay_rate():
    rate = FourChannelConfig().yaw_delay_rate_bar_per_s
    abs4 = make()
    f = Feed(abs4, decel=3.0)
    f.roll()
    outs = []
    for _ in range(400):
        outs.append(f.step(slip=lambda k, i: 0.3 if i == 0 else 0.005, pedal=150.0))
    k_on = next(n for n, o in enumerate(outs) if o[0] < 150.0 - 1e-9)
    leads = [o[1] - o[0] for o in outs[k_on:]]
    for n, lead in enumerate(leads):
        assert lead <= rate * (n + 1) * DT + 1e-9
    assert outs[-1][1] < 150.0 - 10.0  # FR is held although it rolls stably
    assert leads[-1] > leads[100] > 0.0  # and its pressure keeps rising


def test_individual_control_has_no_delay():
    abs4 = make(front_strategy="individual")
    f = Feed(abs4, decel=3.0)
    f.roll()
    outs = [f.step(slip=lambda k, i: 0.3 if i == 0 else 0.005, pedal=150.0) for _ in range(300)]
    assert outs[-1][0] < 140.0 and outs[-1][1] == 150.0


def test_select_low_on_the_front_axle_for_the_comparison():
    abs4 = make(front_strategy="select_low")
    f = Feed(abs4, decel=3.0)
    f.roll()
    outs = [f.step(slip=lambda k, i: 0.3 if i == 0 else 0.005, pedal=150.0) for _ in range(300)]
    assert outs[-1][0] == outs[-1][1] < 140.0


def test_ebd_limits_the_rear_pressure_on_slip_difference():
    abs4 = make()
    f = Feed(abs4, decel=3.0)
    f.roll()
    k0 = f.k
    ramp = lambda k: min(1.0, (k - k0) / 200.0)  # noqa: E731  (slow: no -a)
    outs = [f.step(slip=lambda k, i: 0.01 * ramp(k) if i < 2 else 0.07 * ramp(k), pedal=80.0) for _ in range(400)]
    assert not any(abs4.abs_active)  # 0.07 is below the ABS threshold: EBD's job
    assert abs4.ebd_active
    assert outs[-1][2] == outs[-1][3] < 80.0 - 5.0 and outs[-1][0] == 80.0
    # the difference gone: the limit rises back to the driver's pressure and EBD ends
    for _ in range(3000):
        out = f.step(slip=lambda k, i: 0.01, pedal=80.0)
    assert not abs4.ebd_active and out[2] == 80.0


def test_minus_a_threshold_activates_before_the_slip_threshold():
    cfg = FourChannelConfig()
    abs4 = make()
    f = Feed(abs4, v0=25.0)
    f.roll()
    # FL decelerates at 25 m/s^2 (above -a = 16) and reaches only slip 0.06 (< 0.08)
    k0 = f.k
    slip_fl = lambda k, i: min(0.06, 25.0 * (k - k0) * DT / 25.0) if i == 0 else 0.0  # noqa: E731
    for _ in range(80):
        f.step(slip=slip_fl, pedal=100.0)
    assert abs4.abs_active[0]
    assert abs4.slip[0] < cfg.activate_slip
    # the same slip reached slowly (5 m/s^2) does not activate
    abs4b = make()
    g = Feed(abs4b, v0=25.0)
    g.roll()
    k1 = g.k
    for _ in range(400):
        g.step(slip=lambda k, i: min(0.06, 5.0 * (k - k1) * DT / 25.0) if i == 0 else 0.0, pedal=100.0)
    assert not abs4b.abs_active[0]


def test_release_after_the_wheel_recovered():
    cfg = FourChannelConfig()
    abs4 = make()
    f = Feed(abs4, decel=2.0)
    f.roll()
    for _ in range(100):
        f.step(slip=lambda k, i: 0.25 if i == 0 else 0.0, pedal=30.0)
    assert abs4.abs_active[0]
    n_release = int(cfg.release_s / DT)
    steps = 0
    while abs4.abs_active[0] and steps < 10 * n_release:
        f.step(slip=lambda k, i: 0.0, pedal=30.0)
        steps += 1
    assert n_release <= steps < 10 * n_release


@pytest.mark.parametrize("cls", [FourChannelAbs, PyFourChannelAbs])
def test_a_missing_sample_holds_the_channel_in_abs_until_the_sensor_times_out(cls):
    """Every wheel regulated, then one period without any wheel sample (a frame lost on the bus, a cycle run at
    its deadline without it): each channel stays in ABS on its last command and the ECU stays ACTIVE; the
    driver's pressure returns to a wheel only when its sensor is lost (sensor_timeout_cycles)."""
    cfg = FourChannelConfig()
    abs4 = cls(load_four_channel_config({}), ControllerConfig(), "acm")
    f = Feed(abs4, decel=6.0)
    f.roll()
    for _ in range(150):
        last = f.step(slip=lambda k, i: 0.25, pedal=100.0)
    assert all(abs4.abs_active) and abs4.mode == EcuMode.ACTIVE and max(last) < 95.0
    none = [False] * 4
    held = f.step(slip=lambda k, i: 0.25, pedal=100.0, valid=none)
    assert all(abs4.abs_active) and abs4.mode == EcuMode.ACTIVE
    assert held == last
    for _ in range(cfg.sensor_timeout_cycles - 1):
        assert f.step(slip=lambda k, i: 0.25, pedal=100.0, valid=none) == last
    assert all(abs4.abs_active) and not any(abs4.sensor_fault)
    for _ in range(2):
        f.step(slip=lambda k, i: 0.25, pedal=100.0, valid=none)
    assert all(abs4.sensor_fault) and not any(abs4.abs_active)


@pytest.mark.parametrize("cls", [FourChannelAbs, PyFourChannelAbs])
def test_a_lost_frame_is_a_comm_fault_that_ends_when_frames_return(cls):
    """Every wheel regulated, then no front frame for 40 periods (a stalled sender, frames refused by E2E): the
    front wheels hold their commands for the frame timeout, then count as lost (no axle pair: the driver's
    pressure, FAILSAFE, the lamps) without latching a sensor fault; with the frames back, ABS regulates again."""
    cfg = FourChannelConfig()
    abs4 = cls(load_four_channel_config({}), ControllerConfig(), "acm")
    f = Feed(abs4, decel=6.0)
    f.roll()
    slip = lambda k, i: 0.25  # noqa: E731
    for _ in range(150):
        last = f.step(slip=slip, pedal=100.0)
    assert all(abs4.abs_active) and max(last) < 95.0
    rear_only = [False, False, True, True]
    for _ in range(cfg.frame_timeout_cycles):  # the front wheels' samples unusable too: no frame carried them
        out = f.step(slip=slip, pedal=100.0, valid=rear_only, received=rear_only)
        assert out[:2] == last[:2] and abs4.mode == EcuMode.ACTIVE and not any(abs4.comm_lost)
    for _ in range(30):
        out = f.step(slip=slip, pedal=100.0, valid=rear_only, received=rear_only)
        assert abs4.comm_lost == [True, True, False, False] and not any(abs4.sensor_fault)
        assert abs4.degraded == Degraded.NO_FUNCTION and abs4.mode == EcuMode.FAILSAFE and out == [100.0] * 4
        assert abs4.abs_warning_lamp and abs4.ebd_warning_lamp
    out = f.step(slip=slip, pedal=100.0)
    assert not any(abs4.comm_lost) and abs4.degraded == Degraded.NORMAL and not abs4.abs_warning_lamp
    for _ in range(100):
        out = f.step(slip=slip, pedal=100.0)
    assert all(abs4.abs_active) and abs4.mode == EcuMode.ACTIVE and max(out) < 95.0


@pytest.mark.parametrize("cls", [FourChannelAbs, PyFourChannelAbs])
def test_the_sensor_timeout_counts_the_frames_that_came_with_an_invalid_sample_only(cls):
    """A wheel whose frames come flagged invalid is lost after sensor_timeout_cycles of them, however many periods
    without a frame lie between them (those are the frame timeout's); the frame timeout starts again with each
    frame that comes, valid or not."""
    cfg = FourChannelConfig()
    abs4 = cls(load_four_channel_config({}), ControllerConfig(), "acm")
    f = Feed(abs4, decel=3.0)
    f.roll()
    bad = [True, False, True, True]
    for _ in range(cfg.sensor_timeout_cycles):
        f.step(valid=bad)
        for _ in range(cfg.frame_timeout_cycles):
            f.step(valid=bad, received=bad)  # FR's frame missing: neither timeout is reached
        assert not any(abs4.sensor_fault) and not any(abs4.comm_lost) and abs4.degraded == Degraded.NORMAL
    f.step(valid=bad)
    assert abs4.sensor_fault == [False, True, False, False] and not any(abs4.comm_lost)
    assert abs4.degraded == Degraded.REDUCED_ABS


def test_lost_wheel_sensor_reduced_abs_with_the_lamp():
    cfg = FourChannelConfig()
    abs4 = make()
    f = Feed(abs4, decel=3.0)
    f.roll()
    assert not abs4.abs_warning_lamp
    lost = [True, False, True, True]
    for n in range(cfg.sensor_timeout_cycles + 1):
        f.step(valid=lost)
        assert not abs4.sensor_fault[1] or n >= cfg.sensor_timeout_cycles
    f.step(valid=lost)
    assert abs4.sensor_fault == [False, True, False, False]
    assert abs4.degraded == Degraded.REDUCED_ABS and abs4.abs_warning_lamp and not abs4.ebd_warning_lamp
    outs = [f.step(slip=lambda k, i: 0.3 if i == 0 else 0.0, valid=lost, pedal=100.0) for _ in range(200)]
    assert abs4.abs_active[0] and outs[-1][0] < 90.0
    share = FourChannelConfig().lost_sensor_pressure_frac
    assert all(o[1] == share * o[0] for o in outs)  # FR has no sensor: a share of FL's
    # the sensor coming back does not clear the fault (a DTC is latched for the drive cycle)
    f.step(pedal=100.0)
    assert abs4.sensor_fault[1] and abs4.abs_warning_lamp


def test_two_lost_sensors_ebd_only_and_no_axle_fail_safe():
    abs4 = make()
    f = Feed(abs4, decel=3.0)
    f.roll()
    valid = [False, True, False, True]
    for _ in range(20):
        f.step(valid=valid)
    assert abs4.degraded == Degraded.EBD_ONLY and abs4.abs_warning_lamp
    k0 = f.k
    ramp = lambda k: min(1.0, (k - k0) / 200.0)  # noqa: E731
    outs = [f.step(slip=lambda k, i: 0.3 * ramp(k) if i == 1 else (0.4 * ramp(k) if i == 3 else 0.0), valid=valid,
                   pedal=80.0) for _ in range(300)]
    assert not any(abs4.abs_active)
    assert outs[-1][1] == 80.0  # no ABS: the locking front wheel gets the driver's pressure
    assert abs4.ebd_active and outs[-1][3] < 80.0
    abs4b = make()
    g = Feed(abs4b, decel=3.0)
    g.roll()
    for _ in range(20):
        out = g.step(valid=[False, False, True, True], pedal=50.0)
    assert abs4b.degraded == Degraded.NO_FUNCTION and abs4b.mode == EcuMode.FAILSAFE
    assert abs4b.ebd_warning_lamp and out == [50.0] * 4


def test_a_sensor_reading_zero_while_rolling_is_a_fault():
    cfg = FourChannelConfig()
    abs4 = make()
    f = Feed(abs4)
    f.roll()

    def dead(w):
        w[3] = 0.0

    for _ in range(int(cfg.sensor_zero_s / DT) + 2):
        f.step(wheel_override=dead)
    assert abs4.sensor_fault == [False, False, False, True]


def test_a_sensor_reading_zero_while_braked_and_released_is_a_fault_a_wheel_under_pressure_is_not():
    """While braking, a wheel that reads ~0 is a sensor fault only once its channel has let it go (commanding at most
    1 bar) for ``sensor_zero_released_s``: a locked wheel spins up within 0.08-0.12 s of its release, a dead
    sensor does not. Before the channel releases it, the same reading is a lock the ABS is still answering."""
    cfg = FourChannelConfig()
    abs4 = make()
    f = Feed(abs4, decel=6.0)
    f.roll()

    def dead(w):
        w[0] = 0.0

    outs, faulted_at = [], None
    for n in range(int(cfg.sensor_zero_s / DT)):
        outs.append(f.step(slip=lambda k, i: 0.05, pedal=120.0, wheel_override=dead))
        if abs4.sensor_fault[0] and faulted_at is None:
            faulted_at = n
    released = next(n for n, o in enumerate(outs) if o[0] <= 1.0)
    assert outs[0][0] > 1.0  # the first period the wheel was still braked: its zero reading is a lock to answer
    assert faulted_at == released + int(round(cfg.sensor_zero_released_s / DT)) + 1, (released, faulted_at)
    assert abs4.sensor_fault == [True, False, False, False] and abs4.abs_warning_lamp
    # A wheel that really locks while its channel still commands pressure is never judged, however long: with FL
    # and RL lost the ABS is off (EBD only) and FR gets the driver's pressure; FR locked reads 0 throughout.
    abs4 = make()
    g = Feed(abs4, decel=6.0)
    g.roll()
    lost = [False, True, False, True]
    for _ in range(cfg.sensor_timeout_cycles + 1):
        g.step(pedal=120.0, valid=lost)
    assert abs4.sensor_fault == [True, False, True, False] and abs4.degraded == Degraded.EBD_ONLY

    def locked(w):
        w[1] = 0.0

    for _ in range(3 * int(cfg.sensor_zero_s / DT)):
        out = g.step(pedal=120.0, valid=lost, wheel_override=locked)
    assert out[1] > 1.0 and abs4.sensor_fault == [True, False, True, False]


def test_a_sensor_whose_value_does_not_move_while_the_car_decelerates_is_a_fault():
    """A frozen wheel-speed value (a stuck sensor, a sender repeating its last frame's value): lost after
    ``sensor_frozen_s`` of equal samples while the inertial sensor reads a deceleration above 1.5 m/s^2, and left
    out of the reference from then on. The same equal samples at a steady speed (no deceleration,
    no way to tell a frozen value from a steady wheel) are never judged."""
    cfg = FourChannelConfig()
    n_frozen = int(round(cfg.sensor_frozen_s / DT))
    abs4 = make()
    f = Feed(abs4, decel=6.0)
    f.roll()
    held = f.speed(f.k) / R

    def frozen(w):
        w[2] = held

    for n in range(n_frozen + 5):
        f.step(pedal=30.0, wheel_override=frozen)
        if n == n_frozen - 1:
            assert not abs4.sensor_fault[2]  # one period before its time: not yet
    assert abs4.sensor_fault == [False, False, True, False] and abs4.abs_warning_lamp
    # From then on the reference no longer follows it: it keeps the offset the frozen wheel gave it before it was
    # lost (the car slowed 0.6 m/s in 0.1 s; the re-anchoring of controller.md removes such drift under ABS), while
    # the frozen value runs away from the car (10 % fast 0.3 s later)
    errs = []
    for _ in range(300):
        f.step(pedal=30.0, wheel_override=frozen)
        v = f.speed(f.k - 1)
        errs.append((abs4.reference_speed_mps - v) / v)
    assert max(errs) < 0.03 and held * R / v - 1.0 > 0.1, (max(errs), held * R / v)

    steady = make()
    g = Feed(steady, decel=0.0)
    g.roll()
    for _ in range(5 * n_frozen):
        g.step(pedal=0.0)
    assert not any(steady.sensor_fault)


def test_inertial_sensor_lost_reference_from_the_wheels():
    cfg = FourChannelConfig()
    abs4 = make()
    f = Feed(abs4, decel=4.0)
    f.roll()
    for _ in range(cfg.inertial_timeout_cycles + 1):
        f.step(inertial=False)
    assert abs4.inertial_fault and not any(abs4.sensor_fault)
    for _ in range(1000):
        f.step(slip=lambda k, i: 0.01, inertial=False, pedal=20.0)
    v = f.speed(f.k - 1)
    assert abs(abs4.reference_speed_mps - v) / v < 0.03


def _sequence(abs4, n=2500):
    f = Feed(abs4, decel=6.0)
    rows = []
    for k in range(n):
        out = f.step(slip=lambda k, i: (0.02 + 0.1 * ((k // 37 + i) % 3)) if k > ROLL else 0.0,
                     pedal=min(150.0, max(0.0, (k - ROLL) * 1.0)))
        rows.append((tuple(out), abs4.reference_speed_mps, tuple(abs4.abs_active), abs4.mode))
    return rows


def test_output_depends_on_the_inputs_only():
    """Two ECUs fed the same inputs give the same outputs, whatever else ran in between; reset() is power-up."""
    a, b = make(), make()
    ra = _sequence(a)
    _sequence(make(), 700)  # another instance running in between changes nothing
    rb = _sequence(b)
    assert ra == rb
    a.reset()
    assert _sequence(a) == ra
    assert any(any(r[2]) for r in ra)  # the sequence did exercise the ABS


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="front_strategy"):
        load_four_channel_config({"front_strategy": "both"}, source="x.toml")
    with pytest.raises(ConfigError, match="x.toml.*reference.radius_scale_max_frac"):
        load_four_channel_config({"reference": {"radius_scale_max_frac": -1.0}}, source="x.toml")
    with pytest.raises(ConfigError, match="s.toml: field 'abs.front_strategy'"):
        load_four_channel_config({"front_strategy": "both"}, source="s.toml", prefix="abs.")
    with pytest.raises(ConfigError, match="release_slip"):
        load_four_channel_config({"release_slip": 0.5}, source="x.toml")
    with pytest.raises(ValueError, match="controller"):
        FourChannelAbs(FourChannelConfig(), ControllerConfig(), "pid")
    assert dataclasses.asdict(load_four_channel_config(None)) == dataclasses.asdict(FourChannelConfig())


class _RampFeed(Feed):
    """A 1 g stop reached in 0.1 s (the pedal's ramp): v = v0 - a t^2 / (2 T) during the ramp."""

    def speed(self, k):
        t = max(0, k - ROLL) * DT
        ramp = 0.1
        if t < ramp:
            return self.v0 - self.decel * t * t / (2 * ramp)
        return max(0.0, self.v0 - self.decel * (t - ramp / 2))


def test_inertial_frames_every_10_ms_integrate_like_fresh_samples():
    """The inertial sensor's 10 ms frame: valid on one period in ten, its sample held in between.  During the
    onset the held sample lags; the trapezoid correction on the next frame keeps the reference where 1 kHz samples
    put it (without it: 0.25 % off at 25 m/s)."""
    results = []
    for every in (1, 10):
        abs4 = make()
        f = _RampFeed(abs4, v0=25.0, decel=9.0)
        f.roll()
        errs = []
        for _ in range(1500):
            k = f.k
            f.step(slip=lambda k, i: 0.15, pedal=150.0, inertial=(k % every == 0))
            v = f.speed(f.k - 1)
            errs.append(abs(abs4.reference_speed_mps - v) / v)
        assert not abs4.inertial_fault
        results.append(max(errs))
    fresh, held = results
    assert held < fresh + 0.0005


def test_hand_back_to_the_driver_is_a_ramp():
    """Below abs_min_speed_mps ABS leaves the wheel; its pressure rises to the driver's at the hand-back rate."""
    cfg = FourChannelConfig()
    step = cfg.handback_rate_bar_per_s * DT
    abs4 = make()
    f = Feed(abs4, v0=2.5, decel=3.0)
    f.roll()
    outs, active = [], []
    for _ in range(1500):
        outs.append(f.step(slip=lambda k, i: 0.3 if i == 0 else 0.0, pedal=150.0)[0])
        active.append(abs4.abs_active[0])
    k_off = next(k for k in range(1, len(active)) if active[k - 1] and not active[k])
    assert outs[k_off - 1] < 100.0  # ABS held FL well below the pedal
    rise = outs[k_off:]
    assert rise[-1] == 150.0
    for a, b in zip([outs[k_off - 1]] + rise, rise):
        assert b - a <= step + 1e-9


def test_a_reanchored_rear_wheel_spins_back_down_on_its_own_pressure():
    """After a re-anchoring the freed rear wheel leaves select-low, at most anchor_recover_lead_frac above the
    other rear wheel's pressure, until its slip is back: on ice that returns it to its slip in a fraction of the
    seconds it creeps up the flat top of the curve at the other wheel's pressure, and the stop is shorter."""
    import dataclasses

    import numpy as np

    from plant_hil.runs.offline4w import simulate_4w
    from plant_hil.vehicle.scenario4w import load_scenario4w

    sc = load_scenario4w("ice_4w")
    runs = {}
    for lead in (0.5, 0.0):
        s = dataclasses.replace(sc, abs={**dict(sc.abs), "anchor_recover_lead_frac": lead})
        runs[lead] = simulate_4w(s, "acm")
    tr = runs[0.5].trace
    p_rl, p_rr = tr["ecu_pressure_cmd_bar_rl"], tr["ecu_pressure_cmd_bar_rr"]
    free = (tr["anchor_wheel"] < 0) & (tr["abs_active_rl"] > 0.5) & (tr["abs_active_rr"] > 0.5)
    apart = free & (np.abs(p_rl - p_rr) > 1e-9)
    assert runs[0.5].summary["anchors"] >= 1 and apart.any()  # the recovery ran
    hi, lo = np.maximum(p_rl, p_rr)[apart], np.minimum(p_rl, p_rr)[apart]
    assert np.all(hi <= 1.5 * lo + 1e-9)  # bounded above the other wheel's
    t0 = runs[0.0].trace  # no lead: select-low holds the freed wheel at the other's pressure
    free0 = (t0["anchor_wheel"] < 0) & (t0["abs_active_rl"] > 0.5) & (t0["abs_active_rr"] > 0.5)
    assert runs[0.0].summary["anchors"] >= 1
    assert np.array_equal(t0["ecu_pressure_cmd_bar_rl"][free0], t0["ecu_pressure_cmd_bar_rr"][free0])
    assert runs[0.5].summary["stop_distance_m"] < runs[0.0].summary["stop_distance_m"]
    assert max(runs[0.5].summary["lock_longest_s"].values()) <= 0.02


def test_the_application_unpacks_the_wheel_frames_in_their_codec_field_order():
    """ecu.app4w's command unpacks an accepted WheelSpeedFront / WheelSpeedRear whole: in the codec's order."""
    from ecu import app4w
    from ecu.comms import codec

    assert codec.WheelSpeedFront._fields == app4w._FRONT_FIELDS
    assert codec.WheelSpeedRear._fields == app4w._REAR_FIELDS


def test_the_low_speed_floor_holds_a_share_of_the_regulated_pressure_until_a_lock_threatens():
    cfg, ctrl = FourChannelConfig(), ControllerConfig()
    a = PyFourChannelAbs(cfg, ctrl)
    v_hi, v_lo = ctrl.adaptation_min_speed_mps + 2.0, ctrl.adaptation_min_speed_mps - 0.5
    on_decel = -cfg.activate_decel_mps2
    active, slips, w_acc = [True] * 4, [0.2] * 4, [0.0] * 4
    n_learn = int(round(cfg.low_speed_floor_s / cfg.period_s))
    for _ in range(n_learn):  # the regulated stop above the speed: 70 bar on every wheel
        out = [70.0] * 4
        a._floor(out, 150.0, v_hi, active, slips, w_acc, on_decel, -1)
        assert out == [70.0] * 4  # above the speed the floor only learns
    out = [40.0, 40.0, 80.0, 40.0]
    a._floor(out, 150.0, v_lo, active, [0.02, 0.02, 0.02, 0.02], w_acc, on_decel, 3)
    floor = cfg.low_speed_floor_frac * 70.0
    assert out[0] == out[1] == pytest.approx(floor)  # raised to the floor
    assert out[2] == 80.0  # above the floor: the core's command
    assert out[3] == 40.0  # the re-anchored wheel's pressure is the reference's
    out = [40.0] * 4
    a._floor(out, 50.0, v_lo, active, [0.02] * 4, w_acc, on_decel, -1)
    assert out[0] == 50.0  # never above the driver's pressure
    # a slip heading to a lock (wheel 0) or a deceleration past -a (wheel 1) lets go of the wheel for the stop
    out = [40.0] * 4
    a._floor(out, 150.0, v_lo, active, [cfg.low_speed_floor_release_slip + 0.01, 0.02, 0.02, 0.02],
             [0.0, on_decel - 1.0, 0.0, 0.0], on_decel, -1)
    assert out[0] == out[1] == 40.0 and out[2] == pytest.approx(floor)
    out = [40.0] * 4
    a._floor(out, 150.0, v_lo, active, [0.02] * 4, w_acc, on_decel, -1)
    assert out[0] == out[1] == 40.0 and out[2] == pytest.approx(floor)


def test_the_low_speed_floor_needs_a_learned_mean_and_can_be_turned_off():
    cfg, ctrl = FourChannelConfig(), ControllerConfig()
    v_hi, v_lo = ctrl.adaptation_min_speed_mps + 2.0, ctrl.adaptation_min_speed_mps - 0.5
    a = PyFourChannelAbs(cfg, ctrl)
    for _ in range(5):  # too short a regulated phase to know its pressure
        a._floor([70.0] * 4, 150.0, v_hi, [True] * 4, [0.2] * 4, [0.0] * 4, -16.0, -1)
    out = [40.0] * 4
    a._floor(out, 150.0, v_lo, [True] * 4, [0.02] * 4, [0.0] * 4, -16.0, -1)
    assert out == [40.0] * 4
    assert PyFourChannelAbs(FourChannelConfig(low_speed_floor_frac=0.0), ctrl)._floor_frac == 0.0


def _inertial_run(cls, pattern):
    """A car rolling at 25 m/s, the wheels' frames every period, the Inertial's as ``pattern`` says per period:
    "v" a valid frame, "i" one with InertialStatus 0, "-" none. Returns the core after the pattern."""
    abs4 = cls(load_four_channel_config({}), ControllerConfig(), "acm")
    w = [25.0 / R] * 4
    for k in range(ROLL):
        abs4.update(w, [True] * 4, 0.0, 0.0, 0.0, 0.0, k % 10 == 0, None, k % 10 == 0)
    for c in pattern:
        abs4.update(w, [True] * 4, 0.0, 0.0, 0.0, 0.0, c == "v", None, c != "-")
    return abs4


@pytest.mark.parametrize("cls", [FourChannelAbs, PyFourChannelAbs])
def test_the_inertial_sensor_is_lost_only_by_its_frames_without_a_valid_sample(cls):
    """As for a wheel: silence is its frame's timeout (ends with the next frame), frames without a valid sample for
    inertial_timeout_cycles from the first of them the sensor's (latched); a frame timeout restarts that count."""
    n = FourChannelConfig().inertial_timeout_cycles
    # one invalid frame, then silence shorter than the timeout: neither fault
    a = _inertial_run(cls, "i" + "-" * (n - 5))
    assert not a.inertial_fault and not a.inertial_comm_lost
    # ... and longer: the frame is lost, not the sensor
    a = _inertial_run(cls, "i" + "-" * (n + 5))
    assert a.inertial_comm_lost and not a.inertial_fault
    # an outage, then the first frame back invalid, then valid ones: nothing latched, the frame found again
    a = _inertial_run(cls, "-" * (n + 20) + "i" + "-" * 9 + ("v" + "-" * 9) * 3)
    assert not a.inertial_fault and not a.inertial_comm_lost
    # frames that come invalid after an outage: the frame is there (not lost), the sensor lost after its timeout
    a = _inertial_run(cls, "-" * (n + 20) + ("i" + "-" * 9) * 3)
    assert not a.inertial_comm_lost and not a.inertial_fault
    a = _inertial_run(cls, "-" * (n + 20) + ("i" + "-" * 9) * 6)
    assert not a.inertial_comm_lost and a.inertial_fault


@pytest.mark.parametrize("cls", [FourChannelAbs, PyFourChannelAbs])
@pytest.mark.parametrize("gap", [10, 40, 120])
def test_a_wheel_back_after_missing_samples_reads_its_own_deceleration(cls, gap):
    """A braked car at 9 m/s^2 with every wheel at the car's speed; the front frames missing for ``gap`` periods:
    the front wheels' acceleration the reference reports when they return is the car's, not the step over the gap
    divided by one period, and their first sample back is taken (not refused as a spike)."""
    abs4 = cls(load_four_channel_config({}), ControllerConfig(), "acm")
    f = Feed(abs4, v0=30.0, decel=9.0)
    f.roll()
    for _ in range(200):
        f.step(pedal=30.0)
    rear = [False, False, True, True]
    for _ in range(gap):
        f.step(pedal=30.0, valid=rear, received=rear)
    f.step(pedal=30.0)
    acc = abs4.reference.wheel_accel_mps2
    assert abs4._wheel_ok[0] and not abs4.reference.spike[0]
    assert acc[0] == pytest.approx(acc[2], abs=2.0) and -12.0 < acc[0] < -6.0
