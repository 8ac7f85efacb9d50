"""Requirements of the four-channel ABS on the four-wheel vehicle: a reference speed the ECU estimates from its
wheels (it is told no speed), every wheel kept off lock, and the ECE R13-H split-mu test.

Scenarios (packaged): ``paper_4w``, full pedal from 36 m/s on the paper's road; ``r13h_split_mu``, R13-H Annex 6
split adhesion, left wheels on dry tarmac (0.9), right on a wet-icy surface (0.2), full pedal from 30 m/s. REQ-4W-5
runs open loop: ``plant="stimulus"`` puts the rig's stimulus node in the vehicle's place, sending the four sensor
frames of a car rolling unbraked at the scenario's initial speed, and the test writes their signals.
Per-wheel values of the ECU's multiplexed AbsWheelStatus frame are named by channel: ``AbsWheelStatus.Slip[FL]``.

The requirements judged by the rig's window checks (``assert_never``, ``wait_for``) run in the session's mode, in
real time too (``--abs-mode realtime``), where a stall of the rig makes them inconclusive. The two that judge a
recorded history (the reference speed against the truth, the largest steering correction) run in lockstep in
every session: a vehicle stall in real time changes the history itself, and no window check covers it.
"""

import math

import pytest

from plant_hil.testing import sig

WHEELS = ("FL", "FR", "RL", "RR")
#: the reference speed within 2 % of the vehicle's: the slip error it causes is ~0.8x that (1 - slip), 0.016 at
#: slip 0.2; a reference off by 3 % multiplies the paper run's slip-tracking error six-fold
REF_SPEED_TOL = 0.02
REF_SPEED_MIN_MPS = 5.0  # near the stop the relative error of any estimate diverges; ABS hands back below ~2 m/s
#: ECE R13-H Annex 6, split mu: steering correction within 120 deg in the first 2 s and 240 deg in all (at the
#: steering wheel); the rig's vehicle has a 16:1 overall steering ratio (its [driver] steering_ratio)
STEERING_2S_MAX_DEG, STEERING_MAX_DEG = 120.0, 240.0
#: ECE R13-H Annex 6: on split mu z_MALS >= 0.75 (4 k_L + k_H) / 5 (k_H 0.9, k_L 0.2 in r13h_split_mu)
K_H, K_L, G_MPS2 = 0.9, 0.2, 9.81
Z_MALS_MIN = 0.75 * (4 * K_L + K_H) / 5


def _braking_start_s(rig) -> float:
    return rig.scenario.driver.brake_start_s


@pytest.mark.requirement("REQ-4W-1")
@pytest.mark.abs_mode("lockstep")
def test_reference_speed_tracks_the_vehicle_within_2_percent(abs_rig):
    """REQ-4W-1: while ABS brakes (above 5 m/s) the ECU's reference speed (AbsVehicleState, estimated from the
    four wheel speeds and the accelerometer) is within 2 % of the vehicle's true speed (the rig's truth)."""
    rig = abs_rig("paper_4w")
    start = _braking_start_s(rig)
    rig.run_until(start)
    rig.wait_for(sig("AbsVehicleState.AbsActive") != 0, within_s=0.3)
    rig.wait_for(sig("VehicleTruth4W.VehicleSpeed_mps") <= REF_SPEED_MIN_MPS,
                 within_s=rig.scenario.run.max_time_s - rig.now_s)
    truth = {round(s.time_s, 6): s.value for s in rig.history("VehicleTruth4W.VehicleSpeed_mps", start)}
    # the ECU's state frame of cycle k is stamped a period after the truth of period k (lockstep)
    pairs = [(s.time_s, s.value, truth.get(round(s.time_s - rig.period_s, 6)))
             for s in rig.history("AbsVehicleState.RefSpeed_mps", start)]
    pairs = [(t, ref, v) for t, ref, v in pairs if v is not None and v > REF_SPEED_MIN_MPS]
    assert len(pairs) > 100, f"only {len(pairs)} reference/truth pairs while braking above {REF_SPEED_MIN_MPS} m/s"
    t, ref, v = max(pairs, key=lambda p: abs(p[1] - p[2]) / p[2])
    assert abs(ref - v) <= REF_SPEED_TOL * v, (
        f"AbsVehicleState.RefSpeed_mps = {ref:.3f} m/s at {t:.3f} s against the vehicle's {v:.3f} m/s "
        f"({(ref - v) / v:+.2%}, allowed +-{REF_SPEED_TOL:.0%}; {len(pairs)} pairs checked)")


@pytest.mark.requirement("REQ-4W-2")
def test_no_wheel_regulated_towards_lock(abs_rig):
    """REQ-4W-2: from 0.2 s after the pedal, for 2 s of ABS braking, the ECU keeps every wheel's slip below 0.5
    (each channel of AbsWheelStatus judged on its own frames)."""
    rig = abs_rig("paper_4w")
    rig.run_until(_braking_start_s(rig) + 0.2)
    slip_at_lock = sig(f"AbsWheelStatus.Slip[{WHEELS[0]}]") >= 0.5
    for w in WHEELS[1:]:
        slip_at_lock = slip_at_lock | (sig(f"AbsWheelStatus.Slip[{w}]") >= 0.5)
    rig.assert_never(slip_at_lock, for_s=2.0)


@pytest.mark.requirement("REQ-4W-3")
@pytest.mark.abs_mode("lockstep")
def test_split_mu_steering_correction_within_r13h(abs_rig):
    """REQ-4W-3 (ECE R13-H Annex 6): on split mu the driver holds the lane with a steering correction within
    120 deg in the first 2 s of braking and 240 deg until the car is down to 1 m/s."""
    rig = abs_rig("r13h_split_mu")
    start = _braking_start_s(rig)
    ratio = rig.scenario.driver.steering_ratio
    road_wheel = sig("VehicleTruth4W.SteeringAngle_rad")
    lim_2s = math.radians(STEERING_2S_MAX_DEG) / ratio
    lim = math.radians(STEERING_MAX_DEG) / ratio
    rig.run_until(start)
    rig.assert_always(road_wheel.between(-lim_2s, lim_2s), for_s=2.0)
    stop = rig.wait_for(sig("VehicleTruth4W.VehicleSpeed_mps") <= 1.0, within_s=rig.scenario.run.max_time_s - rig.now_s)
    steering = rig.history("VehicleTruth4W.SteeringAngle_rad", start, stop.time_s)
    worst = max(steering, key=lambda s: abs(s.value))
    assert abs(worst.value) <= lim, (
        f"steering correction {math.degrees(abs(worst.value)) * ratio:.1f} deg at the steering wheel "
        f"(VehicleTruth4W.SteeringAngle_rad = {worst.value:.4f} at {worst.time_s:.3f} s) between the pedal at "
        f"{start:.3f} s and 1 m/s at {stop.time_s:.3f} s; R13-H allows {STEERING_MAX_DEG:.0f} deg")


@pytest.mark.requirement("REQ-4W-4")
def test_split_mu_adhesion_utilisation_within_r13h(abs_rig):
    """REQ-4W-4 (ECE R13-H Annex 6): on split mu the mean deceleration from the pedal to 5 m/s is at least
    z_MALS = 0.75 (4 k_L + k_H) / 5 g: the car reaches 5 m/s within (30 - 5) / (z_MALS g) s of the pedal."""
    rig = abs_rig("r13h_split_mu")
    start = _braking_start_s(rig)
    v0 = rig.scenario.run.initial_speed_mps
    rig.run_until(start)
    rig.wait_for(sig("VehicleTruth4W.VehicleSpeed_mps") <= 5.0, within_s=(v0 - 5.0) / (Z_MALS_MIN * G_MPS2))


#: a wheel-speed sensor that reads 0 while the car rolls is reported, but a dropout shorter than this is not
DEAD_SENSOR_NOT_BEFORE_S = 0.4
DEAD_SENSOR_WITHIN_S = 0.6


@pytest.mark.requirement("REQ-4W-5")
def test_a_dead_wheel_sensor_is_reported_but_not_a_short_dropout(abs_rig):
    """REQ-4W-5: a wheel-speed sensor that reads 0 rad/s (flagged valid) while the car rolls unbraked above 5 m/s
    is reported within 0.6 s (its bit in AbsVehicleState.SensorFault, the ABS warning lamp on) and not within
    0.4 s; the other three sensors stay good. Open loop: the stimulus node sends the sensor frames."""
    rig = abs_rig("paper_4w", plant="stimulus")
    rig.run_until(1.0)
    rig.assert_always((sig("AbsVehicleState.SensorFault") == 0) & (sig("AbsVehicleState.AbsWarningLamp") == 0),
                      for_s=0.1)
    rig.set("WheelSpeedFront.WheelSpeedFL_radps", 0.0)  # takes effect at the next period
    rig.assert_never(sig("AbsVehicleState.SensorFault") != 0, for_s=DEAD_SENSOR_NOT_BEFORE_S)
    rig.wait_for(sig("AbsVehicleState.SensorFault") == 1,  # FL's bit, and no other
                 within_s=DEAD_SENSOR_WITHIN_S - DEAD_SENSOR_NOT_BEFORE_S)
    rig.wait_for(sig("AbsVehicleState.AbsWarningLamp") == 1, within_s=0.05)
