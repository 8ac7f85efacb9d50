"""The four-channel ECU's calibration: what it knows of the car, and every threshold of its production logic.

The per-wheel slip controllers keep the paper's :class:`ecu.config.ControllerConfig` (one quarter car); this
table holds what lies around them: the car the ECU is calibrated for (to turn pedal pressure into torque and to
estimate the dynamic wheel loads), the reference-speed estimator, activation thresholds, the axle strategies
(select-low, yaw-moment build-up delay, EBD) and the sensor supervision.  Values may be overridden from a TOML
table (section ``[abs4w]`` of a scenario or a file of its own) through :func:`load_four_channel_config`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from ecu.typed_config import from_mapping, param

FRONT_STRATEGIES = ("yaw_delay", "individual", "select_low")
_BMW = "CommonRoad vehicle models, vehicle 2 (BMW 320i), parameters_vehicle2.py"
_BOSCH = "Bosch Automotive Handbook, 'Antilock braking system': control cycle thresholds -a / +a and slip"


@dataclasses.dataclass(frozen=True)
class CarCalibration:
    """The car the ECU is calibrated for (may differ from the true vehicle on purpose)."""

    mass_kg: float = param(1093.3, gt=0, unit="kg", source=_BMW)
    cog_to_front_axle_m: float = param(1.156, gt=0, unit="m", source=_BMW + " (a)")
    cog_to_rear_axle_m: float = param(1.423, gt=0, unit="m", source=_BMW + " (b)")
    cog_height_m: float = param(0.614, ge=0, unit="m", source=_BMW + " (h_s, sprung-mass CoG height)")
    wheel_radius_m: float = param(0.344, gt=0, unit="m", source=_BMW)
    gravity_mps2: float = param(9.81, gt=0, unit="m/s^2", source="standard gravity")
    brake_gain_front_nm_per_bar: float = param(
        15.0, gt=0, unit="N m/bar",
        source="the test vehicle's front caliper: locks a dry front wheel under its 1 g dynamic load at ~100 bar")
    brake_gain_rear_nm_per_bar: float = param(
        15.0 * 0.34 / 0.66, gt=0, unit="N m/bar",
        source="front gain x (1 - T_sb) / T_sb, T_sb = 0.66 the front braking share of " + _BMW)

    @property
    def wheelbase_m(self) -> float:
        return self.cog_to_front_axle_m + self.cog_to_rear_axle_m


@dataclasses.dataclass(frozen=True)
class ReferenceSpeedConfig:
    """The vehicle reference speed estimator (:mod:`ecu.core.reference_speed`)."""

    observer_bandwidth_radps: float = param(
        5.0, gt=0, le=50.0, unit="rad/s",
        source="second-order speed/offset observer, critically damped: settles in ~4/omega = 0.8 s, inside the "
               "1 s of unbraked rolling every four-wheel scenario starts with")
    offset_max_mps2: float = param(0.3, gt=0, unit="m/s^2",
                                   source="6x the inertial sensor's specified offset of +-0.05 m/s^2")
    pedal_idle_bar: float = param(1.0, ge=0, unit="bar",
                                  source="master-cylinder pressure below which the car rolls unbraked (brake-light "
                                         "switch equivalent)")
    wheels_agree_frac: float = param(0.05, gt=0, le=0.5,
                                     source="free-rolling wheels agree within the tyre tolerance (+-3 %) and noise")
    straight_lat_accel_mps2: float = param(0.5, gt=0, unit="m/s^2",
                                           source="straight-ahead: inner and outer wheels differ by < 0.2 % below it")
    learn_min_speed_mps: float = param(5.0, ge=0, unit="m/s",
                                       source="wheel-speed resolution of a 48-tooth ring is coarse below it")
    radius_learn_tau_s: float = param(0.3, gt=0, unit="s",
                                      source="tuned here: learns a 3 % radius error within the 1 s unbraked roll")
    radius_scale_max_frac: float = param(0.03, gt=0, le=0.1, source="tyre radius tolerance +-3 % (ETRTO wear range)")
    up_gain_per_s: float = param(60.0, gt=0, unit="1/s",
                                 source="tuned here: a wheel above the reference lifts it with a 17 ms time constant")
    down_gain_per_s: float = param(3.0, ge=0, unit="1/s",
                                   source="tuned here: without the inertial sensor, pull towards the fastest wheel "
                                          "while it rolls stably (mild braking, no wheel in ABS)")
    stable_slip: float = param(0.03, gt=0, lt=0.5,
                               source="a braked wheel within 3 % of the reference rolls stably (linear tyre range)")
    implausible_frac: float = param(0.03, gt=0, le=0.5,
                                    source="a braked wheel cannot run faster than the car: above ref by this (+ the "
                                           "absolute margin) it is noise or a fault")
    implausible_abs_mps: float = param(0.3, ge=0, unit="m/s", source="wheel-speed noise margin at low speed")
    implausible_accept_s: float = param(0.05, gt=0, unit="s",
                                        source="a wheel above the reference this long is believed (the ref was low)")
    wheel_step_max_mps: float = param(1.0, gt=0, unit="m/s",
                                      source="per 1 ms: 1000 m/s^2, ~3x a wheel's fastest spin-up (r^2 mu Fz / J)")
    accel_drift_mps2: float = param(0.01, gt=0, unit="m/s^2",
                                    source="residual accelerometer offset after learning (observer noise floor)")
    wheel_drift_mps2: float = param(0.5, gt=0, unit="m/s^2",
                                    source="drift of a reference extrapolated from wheels only (no inertial sensor)")
    anchor_drift_frac: float = param(0.005, gt=0, le=0.1,
                                     source="re-anchor when the possible drift reaches half the 1 % error budget")
    anchor_min_speed_mps: float = param(
        10.0, ge=0, unit="m/s",
        source="re-anchoring is not needed near the stop: from 10 m/s to the 5 m/s where the error stops counting "
               "the drift bound grows by accel_drift x ~5 s on ice, 0.05 m/s, 1 % at 5 m/s; measured against 5 m/s: "
               "ice_4w ref-speed error 0.60 / 1.60 % (RMS / max, from 0.30 / 0.70; the ice budget 1.5 / 4 %), the "
               "stop 1.0110 x the limit from 1.0139, every other shipped road and robustness_4w row shorter")
    anchor_pressure_frac: float = param(0.0, ge=0, lt=1.0,
                                        source="the anchored rear wheel's pressure is dumped: a free-rolling wheel "
                                               "reads the car's speed, a partly braked one its slip too")
    anchor_max_s: float = param(
        0.3, gt=0, unit="s",
        source="bound on the under-braking (its cost in distance): on ice at 10 m/s a free wheel's spin-up time "
               "constant is J v / (r^2 dF/dlambda) ~ 80 ms, at 15 m/s ~ 120 ms, and from slip 0.35 it settles in "
               "~0.5 s; cut from 0.5 s, the rest of the spin-up extrapolated (ReferenceSpeed): measured "
               "wet_ice_4w 1.0601 -> 1.0566 x the limit (ref-speed error 0.33 / 0.76 -> 0.51 / 1.43 %, the ice "
               "budget 1.5 / 4 %), ice_4w 1.0110 -> 1.0084, every robustness_4w row shorter")
    anchor_settle_window_s: float = param(0.05, gt=0, unit="s",
                                          source="window of the spin-up test: wheel-speed noise 0.007 m/s over 50 ms "
                                                 "is 0.15 m/s^2")
    anchor_settle_accel_mps2: float = param(0.5, gt=0, unit="m/s^2",
                                            source="spin-up ended: the gap closes slower than this (0.4 % slip at "
                                                   "10 m/s on ice)")
    anchor_min_s: float = param(0.03, gt=0, unit="s", source="the wheel needs ~3 lag time constants to spin up")
    anchor_gain_per_s: float = param(100.0, gt=0, unit="1/s",
                                     source="tuned here: the anchored wheel sets the reference within ~10 ms")
    accel_filter_tau_s: float = param(0.02, gt=0, unit="s", source="reference-acceleration output filter")


@dataclasses.dataclass(frozen=True)
class FourChannelConfig:
    """Everything of the four-channel ECU beyond the per-wheel slip controller."""

    period_s: float = param(1e-3, gt=0, le=0.05, unit="s", source="fixed control period 1 ms")
    car: CarCalibration = dataclasses.field(default_factory=CarCalibration)
    reference: ReferenceSpeedConfig = dataclasses.field(default_factory=ReferenceSpeedConfig)
    activate_slip: float = param(0.08, gt=0, lt=1.0,
                                 source=_BOSCH + ": slip switching threshold (lambda_1), below the controller's target")
    activate_decel_mps2: float = param(16.0, gt=0, unit="m/s^2",
                                       source=_BOSCH + ": -a ~ 1.6 g of wheel circumferential deceleration")
    activate_decel_min_slip: float = param(0.03, ge=0, lt=1.0,
                                           source="-a counts only with some slip (a bump is not a lock)")
    release_accel_mps2: float = param(10.0, gt=0, unit="m/s^2",
                                      source=_BOSCH + ": +a ~ 1 g of wheel circumferential acceleration")
    release_slip: float = param(0.03, ge=0, lt=1.0,
                                source="ABS leaves a wheel once its slip stays below the stable range")
    release_s: float = param(0.1, gt=0, unit="s",
                             source="the driver's pressure must suffice this long before ABS leaves a wheel")
    handback_rate_bar_per_s: float = param(
        300.0, gt=0, unit="bar/s",
        source="tuned here: a wheel ABS has left returns to the driver's pressure at this rate (from a split-mu "
               "high-side pressure to a full pedal in ~0.3 s, the last metres of the stop)")
    wheel_accel_tau_s: float = param(0.005, gt=0, unit="s",
                                     source="wheel acceleration filter: 5 ms keeps -a ahead of the 10 ms brake lag")
    abs_min_speed_mps: float = param(1.5, gt=0, unit="m/s",
                                     source="ABS hands back to the driver below walking pace; below the 2 m/s "
                                            "where a locked wheel starts to count, with margin for the reference")
    front_strategy: str = param(
        "yaw_delay",
        source='front axle: "yaw_delay" (individual control, the high-mu wheel\'s build-up rate-limited), '
               '"individual" (each front wheel on its own), "select_low" (both at the lower pressure)')
    held_margin_bar: float = param(
        3.0, ge=0, unit="bar",
        source="a held wheel's core may ask this much above the pressure it was held at: ~one period of the "
               "modulator's build (2500 bar/s x 1 ms)")
    yaw_delay_rate_bar_per_s: float = param(
        60.0, gt=0, unit="bar/s",
        source="yaw-moment build-up delay (Bosch GMA): the high-mu front pressure's lead over the low-mu wheel grows "
               "at this rate; tuned here: halves the split-mu yaw of individual control")
    yaw_delay_lead_max_bar: float = param(
        250.0, gt=0, unit="bar",
        source="cap of the high-mu front wheel's lead over the low-mu one; the default (the master cylinder's range) "
               "never binds: a lower cap trades stop distance for less steady counter-steering")
    split_slip_max: float = param(
        0.1, gt=0, le=1.0,
        source="on split mu the high-mu front wheel's slip is held at or below this (1.0: off); tuned here: at 0.1 a "
               "dry tyre keeps ~95 % of its peak force and twice the lateral share of slip 0.2 (combined slip)")
    split_mu_ratio: float = param(2.0, gt=1.0,
                                  source="ECE R13-H Annex 6 split-mu surface: k_H / k_L >= 2")
    split_mu_low_max: float = param(0.35, gt=0, le=1.0,
                                    source="ECE R13-H split-mu low side k_L <= 0.3, + margin for the estimate")
    split_governor_rate_bar_per_s: float = param(
        100.0, gt=0, unit="bar/s",
        source="tuned here: the split-mu slip governor moves the high-mu front pressure at this rate")
    yaw_delay_min_speed_mps: float = param(
        3.0, ge=0, unit="m/s",
        source="below it the yaw moment is small and the delay is dropped; tuned here: dropping it at 8 m/s made the "
               "driver's largest counter-steering")
    ebd_slip_diff_on: float = param(0.02, gt=0, lt=0.5,
                                    source="EBD: rear slip 2 % above front holds the rear pressure (rear locks first)")
    ebd_slip_diff_dump: float = param(0.05, gt=0, lt=0.5, source="EBD: 5 % above front lowers the rear pressure")
    ebd_dump_rate_bar_per_s: float = param(100.0, gt=0, unit="bar/s", source="EBD pressure decrease rate")
    ebd_rise_rate_bar_per_s: float = param(50.0, gt=0, unit="bar/s",
                                           source="EBD pressure increase rate once the rear slip is back")
    peak_seek: bool = param(
        True,
        source="true (default): the front slip targets seek the peak of the front axle's force-slip curve "
               "(extremum seeking, the force measured by the car's deceleration: no brake gain, wheel inertia or "
               "mass in it), the rear ones follow; false: every core keeps the controller's fixed target_slip.  A "
               "fixed 0.2 gives 91 % of the wet peak (peak slip 0.09) and 93 % of the ice peak (peak slip 0.39) of "
               "the Magic Formula surfaces; seeking stops shorter on wet, snow, ice and the mu changes, within "
               "0.03 % on dry, and shorter on every robustness_4w row (the car off the calibration) without a lock")
    seek_dither_frac: float = param(
        0.1, gt=0, lt=0.5,
        source="square-wave dither of the front slip targets, +-this fraction of the target: costs ~0.3 % of the "
               "force on the sharpest (wet, peak slip 0.09) peak, less on the flatter ones; tuned here: 0.15 and "
               "0.2 lost more on dry and wet than they gained in a faster gradient")
    seek_half_period_s: float = param(
        0.1, gt=0, unit="s",
        source="half period of the dither: the closed slip loop lags its target by ~30-100 ms (measured on wet and "
               "ice), so a faster dither leaves too little slip swing to measure a gradient on")
    seek_gain: float = param(
        0.02, gt=0,
        source="tuned here: step of the target per dither period = gain x the relative force gradient "
               "(d ln F / d lambda): 0.01 per period on the wet curve at slip 0.2")
    seek_step_max: float = param(0.015, gt=0, le=0.1,
                                 source="bound on the target's move per dither period (a noisy gradient)")
    seek_slip_min: float = param(0.05, gt=0, lt=1.0,
                                 source="lowest slip target: the peak slip of a Magic Formula tyre on dry to ice is "
                                        "0.09-0.39; below 0.05 the wheel-speed noise is the signal")
    seek_slip_max: float = param(
        0.42, gt=0, lt=0.5,
        source="highest slip target (the dither's top; the centre's top is 0.42 / 1.1 = 0.38, the ice curve's "
               "peak slip 0.39: at 0.35 the centre stopped at 0.32, 99.5 % of the ice peak force); above 0.5 a "
               "wheel counts as locking: measured the highest slip above 2 m/s on ice_4w, wet_ice_4w and every "
               "robustness_4w row 0.39-0.43")
    seek_road_change_frac: float = param(
        0.25, gt=0, le=1.0,
        source="the two low halves of a gradient's stencil 0.2 s apart differ by more than this share of the mean "
               "deceleration: the road changed (a mu jump; in time or by distance), the targets restart from "
               "target_slip; on one road they differ by ~1-4 % (the accelerometer's noise, the slip loop's ring)")
    seek_seed_delay_s: float = param(
        0.1, ge=0, unit="s",
        source="the search starts from the grip the car's deceleration shows over this long with both front "
               "wheels in ABS (after a start or a road change): the pressure build of a panic application is ~0.15 s")
    seek_seed_decel_split_mps2: float = param(
        3.9, gt=0, unit="m/s^2",
        source="the car's mean deceleration over the seed's periods below it (0.4 g): a low-grip road (snow, ice: "
               "Magic Formula peaks at slip 0.31-0.39, mu <= 0.35), above it a high-grip one (wet, dry: peaks at "
               "0.09 and 0.18, mu >= 0.5); the deceleration measures the grip with no tyre model in it")
    seek_seed_low_grip: float = param(
        0.3, gt=0, lt=0.5,
        source="the first centre target on low grip: 100 % of the snow and 99 % of the ice curve's peak force, "
               "98.6 % of the dry shape's at low mu (Magic Formula shapes, docs/sources.md)")
    seek_seed_high_grip: float = param(
        0.14, gt=0, lt=0.5,
        source="the first centre target on high grip: 99 % of the dry and 96-97 % of the wet curve's peak force, "
               "where the paper's 0.2 gives 99.9 % and 91 %")
    seek_seed_filter_s: float = param(
        0.005, gt=0, unit="s",
        source="low-pass of the deceleration and the front slip in the seed's periods (one filter, the same lag): "
               "the accelerometer's noise of 0.05 m/s^2 to ~0.015 m/s^2, the slip's rise of ~0.01 per 5 ms")
    seek_seed_peak_drop_frac: float = param(
        0.02, gt=0, lt=0.5,
        source="the filtered deceleration ended the seed this share below its highest value: the first pressure "
               "build passed the force-slip curve's peak, at the slip of that highest value, which becomes the "
               "centre when it is below seek_seed_high_grip (a sharp peak: wet, 0.09); 2 % is ~10x the filtered "
               "noise, and a flat peak (dry: 99.5 % of the force from slip 0.13 to 0.24) seldom drops that far")
    seek_seed_sharp_min: float = param(
        0.12, gt=0, lt=0.5,
        source="the lowest centre the first build's peak sets: the paper's controller tracks a low target with a "
               "steady slip deficit while its mu-hat adapts to a car off its calibration (measured: target 0.08 "
               "held slip 0.04 with the mass +30 % on wet; 0.10 and 0.11 lost on the robustness_4w rows mass +30 % "
               "and brake gain -25 %, 0.12 on none); at 0.12 the wet curve keeps ~98 % of its peak")
    seek_seed_unpassed_max: float = param(
        0.24, gt=0, lt=0.5,
        source="the highest centre a first build that did not pass the peak sets: when the filtered deceleration "
               "still rose (or held within seek_seed_peak_drop_frac) while the slip went beyond "
               "seek_seed_high_grip, the peak lies at or beyond the slip of its highest value, which becomes the "
               "centre (dry peaks at 0.18, 0.14 gives 99.4 % of it); 0.24 is where the dry curve is back at "
               "99.5 %; at most seek_seed_high_grip turns this off")
    seek_resonance_ratio: float = param(
        2.0, gt=0,
        source="the slip's swing over a dither period above this many times the dither's own swing: the dither "
               "excites the slip loop, which rings with it; measured on the shipped four-wheel roads and the "
               "robustness_4w rows with the sourced 10 ms modulator lag: median 0.4-0.7, at most 1.54; with a 40 ms "
               "lag on wet 2.5-4.9")
    seek_min_speed_mps: float = param(
        10.0, ge=0, unit="m/s",
        source="below it the targets freeze, the dither stops and no target is below target_slip: the slip loop's "
               "input gain r / (J v) grows as 1 / v and the paper's controller, tuned at its target_slip, rings at "
               "a low target on a sharp peak (measured on wet below ~8 m/s); tuned here.  Measured again on wet_4w "
               "(stop 1.0393 x the limit): a floor of 0.12 / 0.14 / 0.16 for the frozen centre instead of target_slip "
               "stopped 1.0385 / 1.0406 / 1.0396 x the limit, rang from 6 to 4 m/s (slip RMS about its 50 ms mean "
               "0.03-0.04, 0.001 at target_slip; peak slip 0.49-0.51) and lengthened wet_4w with robustness_4w's "
               "mass +30 % (1.0401 -> 1.044-1.049); 8 and 6 m/s here put wet_4w's wheels at slip 0.53-0.57")
    low_speed_floor_frac: float = param(
        0.9, ge=0, le=1.0,
        source="below the controller's adaptation_min_speed_mps a wheel in ABS gets at least this share of its mean "
               "command above it (ecu.core.low_speed_floor; 0: off): a core whose mu-hat froze low settles at a "
               "small slip (wet: 0.02 at ~40 bar where the regulated stop held ~70); tuned here on wet_4w and its "
               "off-calibration rows (robustness_4w's on wet): 0.9 shortened every one (wet 1.0401 -> 1.0393 x the "
               "limit), 0.95 lengthened the brake gain +25 % row, 1.0 shortened the nominal one less (1.0398)")
    low_speed_floor_s: float = param(
        0.2, gt=0, unit="s",
        source="time constant of that mean (and the least time it must have learned): two dither periods of the "
               "peak seeking, a few cycles of the slip loop")
    low_speed_floor_release_slip: float = param(
        0.3, gt=0, lt=1.0,
        source="the floor lets go of a wheel whose slip passes this (or whose deceleration passes the -a "
               "threshold activate_decel_mps2): it is heading to a lock, its core's command returns")
    anchor_recover_lead_frac: float = param(
        0.5, ge=0,
        source="after a re-anchoring the freed rear wheel leaves select-low until its slip is back: its own core's "
               "pressure, at most this share above the other rear wheel's; held at the other's it creeps up the flat "
               "top of a low-mu curve for seconds (measured on ice: slip 0.03 -> 0.25 in 2 s); tuned here")
    anchor_recover_slip_frac: float = param(
        0.8, gt=0, le=1.0,
        source="the freed rear wheel is back under select-low once its slip reaches this share of the other rear "
               "wheel's (the pressure step back to the lower one then meets a wheel still below its target); tuned "
               "here")
    sensor_timeout_cycles: int = param(10, ge=1, le=1000,
                                       source="10 ms without a valid wheel-speed sample: the wheel-slip time constant")
    frame_timeout_cycles: int = param(
        10, ge=1, le=1000,
        source="10 periods without a wheel-speed frame of an axle: a message timeout (a comm fault, not the sensor's; "
               "recoverable), as short as the sensor timeout for the same wheel-slip time constant")
    lost_sensor_pressure_frac: float = param(
        0.9, gt=0, le=1.0,
        source="a wheel without its sensor gets this share of its axle neighbour's ABS pressure: 10 % below the "
               "neighbour's peak-slip pressure keeps it off the unstable side of the tyre curve")
    sensor_zero_s: float = param(0.5, gt=0, unit="s",
                                 source="a wheel reading ~0 while the reference is above 5 m/s unbraked this long")
    sensor_zero_released_s: float = param(
        0.15, gt=0, unit="s",
        source="a wheel reading ~0 while the reference is above 5 m/s and its channel commands <= 1 bar during "
               "braking this long: a wheel released from lock reads above 0.5 m/s within 0.08-0.12 s (the "
               "modulator dumps 150 bar in ~40 ms at 4000 bar/s, plus its 10-40 ms lag; then mu Fz r / J = "
               "0.08 x 2.75 kN x 0.344 m / 1.7 kg m^2 ~ 45 rad/s^2 on ice, 30-40 ms to 0.5 m/s with J up to "
               "+20 %), so 0.15 s is past a real lock and before the missing wheel's release costs the stop much")
    sensor_frozen_s: float = param(
        0.1, gt=0, unit="s",
        source="a wheel's value unchanged this long while the inertial sensor reads a deceleration above 1.5 m/s^2: "
               "a rolling wheel then moves ~1 step of its frame (0.005 rad/s, abs.dbc) per 1 ms period (4.4 "
               "rad/s^2 at r 0.344 m), ~90 steps in 0.1 s; a frozen sensor or a sender repeating its value never "
               "moves. On the shipped four-wheel roads no run of equal values is longer than 5 ms")
    inertial_timeout_cycles: int = param(50, ge=1, le=10000,
                                         source="5 lost 10 ms inertial frames")
    inertial_accel_max_mps2: float = param(15.0, gt=0, unit="m/s^2",
                                           source="|a_x| above 1.5 g is not a car on a road: sensor fault")

    def __post_init__(self) -> None:
        if self.front_strategy not in FRONT_STRATEGIES:
            raise ValueError(f"front_strategy: one of {FRONT_STRATEGIES}, got {self.front_strategy!r}")
        if self.release_slip >= self.activate_slip:
            raise ValueError(f"release_slip: < activate_slip ({self.activate_slip})")
        if self.ebd_slip_diff_dump <= self.ebd_slip_diff_on:
            raise ValueError(f"ebd_slip_diff_dump: > ebd_slip_diff_on ({self.ebd_slip_diff_on})")
        if self.seek_slip_min >= self.seek_slip_max:
            raise ValueError(f"seek_slip_min: < seek_slip_max ({self.seek_slip_max})")
        if self.reference.anchor_min_s >= self.reference.anchor_max_s:
            raise ValueError(f"reference.anchor_min_s: < reference.anchor_max_s ({self.reference.anchor_max_s})")


def load_four_channel_config(table: Mapping[str, Any] | None = None, *, source: str = "<abs4w>",
                             prefix: str = "") -> FourChannelConfig:
    """Build a FourChannelConfig from a TOML table (None: the defaults); ConfigError names source and field
    (``prefix`` + the field's path, e.g. ``abs.`` for a scenario's ``[abs]`` table)."""
    return from_mapping(FourChannelConfig, table or {}, source=source, prefix=prefix)
