"""Peak seeking of the front slip targets (ecu.core.peak_seek) on a synthetic car: the centre target must settle
near the peak slip of the curve the front wheels run on, from either side of the controller's fixed target, with
the car's deceleration as the only force measurement (so no brake gain, wheel inertia or mass enters it), ignore a
deceleration that drifts, restart on a road change, and hold the fixed target on split mu and without the
inertial sensor."""

from __future__ import annotations

import math

import pytest

from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig
from ecu.core.peak_seek import PeakSeek

G = 9.81
FRONT_SHARE = 0.65


def _mf(slip: float, b: float, c: float, d: float) -> float:
    """Magic Formula with E = 1 (the wet and ice shapes of the plant)."""
    return d * math.sin(c * math.atan(math.atan(b * slip)))


def _mf_e(slip: float, b: float, c: float, d: float, e: float) -> float:
    """Magic Formula with its curvature E (the dry shape of the plant: 0.97)."""
    bl = b * slip
    return d * math.sin(c * math.atan(bl - e * (bl - math.atan(bl))))


def _run(b: float, c: float, d: float, seconds: float, drift_mps3: float = 0.0,
         pk: PeakSeek | None = None) -> list[float]:
    cfg = FourChannelConfig()
    pk = PeakSeek(cfg, ControllerConfig()) if pk is None else pk
    slip = [pk.target0, pk.target0]
    dt = cfg.period_s
    for k in range(1, int(seconds / dt)):
        pk.begin(k, True, True, (0.8, 0.8))
        for i in range(2):
            lam = pk.target(i, True, 30.0)
            slip[i] += 0.1 * (lam - slip[i])  # the slip loop: a 10 ms lag behind its target
        s = 0.5 * (slip[0] + slip[1])
        # the car's deceleration: the front axle on its curve, the rear (no dither) at the curve's peak, and a drift
        decel = G * (FRONT_SHARE * _mf(s, b, c, d) + (1.0 - FRONT_SHARE) * d) - drift_mps3 * k * dt
        pk.record(s, decel, FRONT_SHARE, 30.0)
        pk.end()
    return pk.targets[:2]


@pytest.mark.parametrize(("shape", "peak_slip"), [((12.0, 2.3, 0.82), 0.088), ((4.0, 2.0, 0.1), 0.389)])
def test_target_settles_near_the_peak_slip(shape: tuple[float, float, float], peak_slip: float) -> None:
    b, c, d = shape
    targets = _run(b, c, d, 4.0)
    top = FourChannelConfig().seek_slip_max / (1.0 + FourChannelConfig().seek_dither_frac)
    for lam in targets:
        # within the step the gradient takes near the peak, or at the bound below the lock criterion
        assert min(peak_slip, top) - 0.03 <= lam <= min(peak_slip, top) + 0.03
        # and the friction there is within 2 % of the peak
        assert _mf(lam, b, c, d) >= 0.98 * d


def test_a_drifting_deceleration_is_no_gradient() -> None:
    """The drag falls with the speed (~0.3 m/s^3 at 30 m/s on wet): the three-point stencil cancels a linear drift,
    a single period's high-minus-low would read it as a gradient and push the target above the peak."""
    b, c, d = 12.0, 2.3, 0.82
    for lam in _run(b, c, d, 4.0, drift_mps3=0.3):
        assert abs(lam - 0.088) <= 0.03


def test_a_road_change_restarts_the_search() -> None:
    pk = PeakSeek(FourChannelConfig(), ControllerConfig())
    _run(12.0, 2.3, 0.82, 3.0, pk=pk)  # wet: the target has moved down to the wet peak
    assert pk.targets[0] < pk.target0 - 0.05
    pk._halves[:] = [1.0, 0.08, 7.5, FRONT_SHARE, 1.0, 0.09, 4.0, FRONT_SHARE, 1.0, 0.1, 0.9, FRONT_SHARE]
    pk._step_targets()  # the deceleration fell from 7.5 to 0.9 m/s^2 within the stencil: wet -> ice
    assert pk.targets == [pk.target0] * 4


def test_split_mu_released_pedal_and_no_inertial_sensor_keep_the_fixed_target() -> None:
    pk = PeakSeek(FourChannelConfig(), ControllerConfig())
    pk.targets[0] = 0.1
    pk.begin(1, True, True, (0.9, 0.2))  # front mu-hat 0.9 / 0.2: split mu
    assert not pk.on
    assert [pk.target(i, True, 30.0) for i in range(4)] == [pk.target0] * 4
    pk.targets[0] = 0.1
    pk.begin(2, False, False, (0.8, 0.8))
    assert [pk.target(i, False, 30.0) for i in range(4)] == [pk.target0] * 4
    pk.targets[0] = 0.1
    pk.begin(3, True, True, (0.8, 0.8), inertial_ok=False)  # nothing measures the force
    assert not pk.on and [pk.target(i, True, 30.0) for i in range(4)] == [pk.target0] * 4


def test_a_slip_loop_ringing_with_the_dither_stops_it() -> None:
    """A slip swing far beyond the dither's (a slow modulator's loop resonating with it): the dither stops and the
    targets hold, until the road changes."""
    pk = PeakSeek(FourChannelConfig(), ControllerConfig())
    pk.on = True
    lam = pk.target0
    swing = 2.0 * FourChannelConfig().seek_dither_frac * lam
    pk._halves[:] = [1.0, lam - 1.5 * swing, 7.5, FRONT_SHARE, 1.0, lam + 1.5 * swing, 7.3, FRONT_SHARE,
                     1.0, lam - 1.5 * swing, 7.5, FRONT_SHARE]
    pk._step_targets()  # 3x the dither's swing
    assert pk.quiet and pk.targets[0] == lam
    assert pk.target(0, True, 30.0) == lam  # no dither
    pk._halves[:] = [1.0, lam, 7.5, FRONT_SHARE, 1.0, lam, 4.0, FRONT_SHARE, 1.0, lam, 0.9, FRONT_SHARE]
    pk._step_targets()  # wet -> ice: the search restarts, with the dither
    assert not pk.quiet and pk.target(0, True, 30.0) > lam


@pytest.mark.parametrize(("decel_mps2", "seed"), [(0.9, "seek_seed_low_grip"), (2.9, "seek_seed_low_grip"),
                                                  (8.0, "seek_seed_high_grip")])
def test_the_search_starts_from_the_grip_the_deceleration_shows(decel_mps2: float, seed: str) -> None:
    """Ice (0.1 g), snow (0.3 g): the peak lies at a high slip; wet, dry (0.8 g): at a low one.  The seed comes
    after seek_seed_delay_s of recorded periods, once per (re)start: a road change or a released pedal clears it."""
    cfg = FourChannelConfig()
    pk = PeakSeek(cfg, ControllerConfig())
    n = round(cfg.seek_seed_delay_s / cfg.period_s)
    for k in range(1, n + 1):
        pk.begin(k, True, True, (0.8, 0.8))
        assert [pk.target(i, True, 30.0) for i in (2, 3)] == [pk.target0] * 2 and not pk.seeded
        pk.record(pk.target0, decel_mps2, FRONT_SHARE, 30.0)
        pk.end()
    assert pk.seeded and pk.targets[:2] == [getattr(cfg, seed)] * 2
    assert [pk.target(i, True, 30.0) for i in (2, 3)] == [getattr(cfg, seed)] * 2  # the rear follows its side
    pk.begin(n + 1, False, False, (0.8, 0.8))  # the pedal released: the next stop seeds afresh
    assert not pk.seeded and pk.targets == [pk.target0] * 4


def _first_build(b: float, c: float, d: float, e: float) -> tuple[PeakSeek, FourChannelConfig]:
    """The seed's periods of a panic application: the front slip rises from 0.03 by 0.0025 per period (the pressure
    build), the car's deceleration is the front axle on its curve and the rear at the same slip."""
    cfg = FourChannelConfig()
    pk = PeakSeek(cfg, ControllerConfig())
    n = round(cfg.seek_seed_delay_s / cfg.period_s)
    for k in range(1, n + 1):
        pk.begin(k, True, True, (0.8, 0.8))
        s = 0.03 + 0.0025 * k
        bl = b * s
        mu = d * math.sin(c * math.atan(bl - e * (bl - math.atan(bl))))
        pk.record(s, G * mu, FRONT_SHARE, 30.0)
        pk.end()
    assert pk.seeded
    return pk, cfg


def test_a_first_build_past_a_sharp_peak_seeds_the_search_at_its_slip() -> None:
    """Wet (peak slip 0.088): the deceleration peaked and fell while the slip rose to 0.28: the centre starts at
    that slip, floored at seek_seed_sharp_min, below the high-grip seed that would cost ~3 % of the force there."""
    pk, cfg = _first_build(12.0, 2.3, 0.82, 1.0)
    assert cfg.seek_seed_sharp_min < cfg.seek_seed_high_grip
    assert pk.targets[:2] == [cfg.seek_seed_sharp_min] * 2
    cfg2 = FourChannelConfig(seek_seed_sharp_min=0.05)  # no floor in the way: the peak's own slip, + the filter's lag
    pk2 = PeakSeek(cfg2, ControllerConfig())
    n = round(cfg2.seek_seed_delay_s / cfg2.period_s)
    for k in range(1, n + 1):
        pk2.begin(k, True, True, (0.8, 0.8))
        s = 0.03 + 0.0025 * k
        pk2.record(s, G * _mf(s, 12.0, 2.3, 0.82), FRONT_SHARE, 30.0)
        pk2.end()
    assert 0.08 <= pk2.targets[0] <= 0.10


def test_a_first_build_that_did_not_pass_the_peak_seeds_the_search_where_the_force_was_highest() -> None:
    """Dry (peak slip 0.18, flat: the deceleration did not fall 2 % by slip 0.28): the build swept the slip from 0.03
    through the high-grip seed with the force still rising there, so the centre starts at the slip of the highest
    filtered deceleration, near the curve's peak (the filter lags both signals alike), not at 0.14 below it."""
    pk, cfg = _first_build(10.0, 1.9, 0.9, 0.97)
    assert cfg.seek_seed_high_grip < 0.16 <= pk.targets[0] <= 0.20 <= cfg.seek_seed_unpassed_max
    assert pk.targets[1] == pk.targets[0]


def test_a_curve_still_rising_at_the_build_s_end_seeds_at_most_the_unpassed_bound() -> None:
    """A curve that peaks at slip 0.39 still rises at the build's 0.28: its highest force lies at the build's top,
    and the centre is that, at most seek_seed_unpassed_max; a bound at or below the high-grip seed turns the rule
    off (the high-grip seed, as a sharp peak's floor does not lift it)."""
    pk, cfg = _first_build(4.0, 2.0, 0.9, 1.0)
    assert pk.targets[:2] == [cfg.seek_seed_unpassed_max] * 2
    cfg2 = FourChannelConfig(seek_seed_unpassed_max=0.1)
    pk2 = PeakSeek(cfg2, ControllerConfig())
    n = round(cfg2.seek_seed_delay_s / cfg2.period_s)
    for k in range(1, n + 1):
        pk2.begin(k, True, True, (0.8, 0.8))
        s = 0.03 + 0.0025 * k
        pk2.record(s, G * _mf_e(s, 10.0, 1.9, 0.9, 0.97), FRONT_SHARE, 30.0)
        pk2.end()
    assert pk2.targets[:2] == [cfg2.seek_seed_high_grip] * 2


def _seed_after_road_change(s0: float, fresh: bool) -> float:
    """The seed of a dry build from slip ``s0`` (up by 0.0025 per period), after a road change's restart (``fresh``
    False) or the pedal's application."""
    cfg = FourChannelConfig()
    pk = PeakSeek(cfg, ControllerConfig())
    if not fresh:
        lam = pk.target0
        pk.seeded = True
        pk._halves[:] = [1.0, lam, 2.0, FRONT_SHARE, 1.0, lam, 5.0, FRONT_SHARE, 1.0, lam, 8.0, FRONT_SHARE]
        pk.begin(1, True, True, (0.8, 0.8))
        pk._step_targets()  # ice -> dry: the search restarts
        assert not pk.seeded
    n = round(cfg.seek_seed_delay_s / cfg.period_s)
    for k in range(1, n + 1):
        pk.begin(k, True, True, (0.8, 0.8))
        s = s0 + 0.0025 * k
        pk.record(s, G * _mf_e(s, 10.0, 1.9, 0.9, 0.97), FRONT_SHARE, 30.0)
        pk.end()
    assert pk.seeded
    return float(pk.targets[0])


def test_only_the_pedal_s_build_from_below_the_seed_moves_it_up() -> None:
    """After a road change the rear wheels reach the new surface a wheelbase after the front ones, so the car's
    deceleration rises with them, not with the front slip: the same dry build seeds at the high-grip seed; so does
    a build that began above the seed (it swept nothing below it)."""
    cfg = FourChannelConfig()
    assert _seed_after_road_change(0.03, fresh=True) > cfg.seek_seed_high_grip
    assert _seed_after_road_change(0.03, fresh=False) == cfg.seek_seed_high_grip
    assert _seed_after_road_change(0.15, fresh=True) == cfg.seek_seed_high_grip
