"""The rig with the four-wheel vehicle and the four-channel ECU (lockstep): what a test sees of it, what the rig
refuses with it, per-channel names of multiplexed signals, a dead four-channel ECU, sensor faults, and the
stimulus node in the vehicle's place (open loop: a test writes the sensor frames)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from ecu.typed_config import ConfigError
from plant_hil.testing import EcuMode, RigError, SignalError, sig
from plant_hil.testing.rig import Rig, RigConfig
from plant_hil.testing.watch import ParticipantFailure

BUILDS = Path(__file__).parent / "hil_broken" / "builds.py"


def test_four_wheel_rig_runs_the_four_channel_ecu(tmp_path):
    with Rig(RigConfig("paper_4w", bus="virtual"), workdir=tmp_path) as rig:
        assert rig.four_wheel and rig.command_frame == "BrakePressureCmd"
        rig.run_until(rig.scenario.driver.brake_start_s)
        assert rig.last("BrakeCmd.EcuMode") is None and rig.last("WheelSpeed.VehicleSpeed_mps") is None
        hit = rig.wait_for(sig("AbsVehicleState.AbsActive") != 0, within_s=0.3)
        assert hit.time_s > rig.scenario.driver.brake_start_s
        rig.run_for(0.5)
        assert rig.value("BrakePressureCmd.EcuMode") == EcuMode.ACTIVE
        v = rig.value("VehicleTruth4W.VehicleSpeed_mps")
        assert rig.value("AbsVehicleState.RefSpeed_mps") == pytest.approx(v, rel=0.05)


def test_a_channel_of_a_multiplexed_frame_is_judged_on_its_own_frames(tmp_path):
    with Rig(RigConfig("paper_4w", bus="virtual"), workdir=tmp_path) as rig:
        rig.run_until(1.5)
        every = rig.history("AbsWheelStatus.Slip", 1.0, 1.5)
        rl = rig.history("AbsWheelStatus.Slip[RL]", 1.0, 1.5)
        assert rl and len(every) >= 4 * len(rl) - 4
        assert rig.history("AbsWheelStatus.Slip[2]", 1.0, 1.5) == rl
        rl_times = {s.time_s for s in rl}
        assert rig.last("AbsWheelStatus.Slip[RL]").time_s in rl_times | {s.time_s for s in every if s.time_s > 1.5}
        # a wait on the RL channel is hit on a frame that carries RL, not on another wheel's frame
        hit = rig.wait_for(sig("AbsWheelStatus.Slip[RL]") > -1.0, within_s=0.1)
        assert rig.last("AbsWheelStatus.Slip[RL]").time_s == pytest.approx(hit.time_s)
        assert rig.history("AbsWheelStatus.WheelIndex", hit.time_s, hit.time_s)[0].value == 2


@pytest.mark.parametrize("name, match", [
    ("AbsWheelStatus.Slip[XX]", r"channels: \[FL\], \[FR\], \[RL\], \[RR\]"),
    ("AbsWheelStatus.WheelIndex[FL]", r"not a multiplexed signal"),
    ("AbsVehicleState.RefSpeed_mps[FL]", r"not a multiplexed signal"),
    ("AbsWheelStatus.Slipp[FL]", r"has no signal 'Slipp'"),
])
def test_bad_channel_names_say_what_exists(name, match):
    with pytest.raises(SignalError, match=match):
        sig(name)


@pytest.mark.parametrize("kw, match", [
    ({"plant": "none", "link_faults": {"sensor_path": {"drop_probability": 0.1}}},
     r"link_faults: the vehicle's fault-insertion unit"),
    ({"ecu_overrides": {"abs": {"no_such_field": 1}}}, r"no_such_field"),
    ({"ecu_build": f"{BUILDS}:SilentEcu"}, r"not an ecu\.app4w\.FourWheelEcuApplication subclass"),
])
def test_what_the_four_wheel_rig_refuses_it_says_before_starting(tmp_path, kw, match):
    kw.setdefault("bus", "virtual")
    with pytest.raises((RigError, ConfigError), match=match):
        Rig(RigConfig("paper_4w", **kw), workdir=tmp_path).start()


def test_quarter_car_rig_refuses_four_wheel_only_options(tmp_path):
    with pytest.raises(RigError, match=r"sensor_faults: the wheel-sensor faults of the four-wheel vehicle"):
        Rig(RigConfig("paper", bus="virtual", sensor_faults="x.toml"), workdir=tmp_path).start()
    with pytest.raises(RigError, match=r"only \[controller\] and \[safety\] tables for this quarter-car"):
        Rig(RigConfig("paper", bus="virtual", ecu_overrides={"abs": {}}), workdir=tmp_path).start()


def test_a_silent_four_channel_ecu_fails_within_a_second(tmp_path):
    cfg = RigConfig("paper_4w", bus="virtual", ecu_build=f"{BUILDS}:SilentEcu4W")
    with Rig(cfg, workdir=tmp_path) as rig:
        t0 = time.monotonic()
        with pytest.raises(ParticipantFailure, match=r"ECU fell silent: it ran its cycle of period 2[01] "
                                                     r"\(0\.02\d s\) but sent no BrakePressureCmd"):
            rig.assert_always(sig("BrakePressureCmd.EcuMode") != EcuMode.FAIL_SAFE, for_s=0.5)
        assert time.monotonic() - t0 < 0.5 + 1.0
    assert any(e.who == "vehicle" and "fallback" in e.what and "BrakePressureCmd" in e.what for e in rig.events), \
        rig.events


def test_a_wheel_sensor_fault_reaches_the_ecu_through_the_rig(tmp_path):
    faults = tmp_path / "faults.toml"
    faults.write_text('[[sensor]]\nsensor = "rl"\nkind = "invalid"\nstart_s = 1.5\n')
    with Rig(RigConfig("paper_4w", bus="virtual", sensor_faults=faults), workdir=tmp_path / "rig") as rig:
        rig.run_until(1.5)
        assert rig.value("WheelSpeedRear.WheelValidRL") == 1
        rig.wait_for(sig("WheelSpeedRear.WheelValidRL") == 0, within_s=0.002)
        rig.wait_for(sig("AbsWheelStatus.SensorFault[RL]") == 1, within_s=0.1)
        rig.assert_always(sig("AbsWheelStatus.SensorFault[FL]") == 0, for_s=0.1)


def test_a_check_on_one_channel_needs_that_channels_frames(tmp_path):
    """AbsWheelStatus cycles through the wheels (each every 40 ms): a check on Slip[FL] is not covered by the
    other wheels' frames. With the front-left wheel left out of the round after its first frames, assert_always
    on it over a window that saw those fails as no data of that channel, while the same check on FR passes."""
    cfg = RigConfig("paper_4w", bus="virtual", ecu_build=f"{BUILDS}:NoFrontLeftStatusEcu4W")
    with Rig(cfg, workdir=tmp_path) as rig:
        with pytest.raises(AssertionError, match=r"no data from AbsWheelStatus\[FL\] between .* more than 2 "
                                                 r"cycles of 40 ms"):
            rig.assert_always(sig("AbsWheelStatus.Slip[FL]") < 0.5, for_s=0.3)
        assert any(s.time_s < 0.03 for s in rig.history("AbsWheelStatus.Slip[FL]", 0.0, 0.3))  # FL came, then not
        rig.assert_always(sig("AbsWheelStatus.Slip[FR]") < 0.5, for_s=0.3)


def test_the_command_echoes_the_rear_frame_that_released_its_cycle(tmp_path):
    """The four-channel ECU's cycle is released by the period's WheelSpeedRear, and its BrakePressureCmd echoes that
    frame's alive counter: with the WheelSpeedFront frames stopped for 5 periods every command still names a new
    sensor frame (its front wheels invalid meanwhile); with WheelSpeedRear stopped the echo repeats (no new
    frame released the cycle)."""
    with Rig(RigConfig("paper_4w", bus="virtual"), workdir=tmp_path) as rig:
        rig.run_until(1.2)
        for frame, fresh in (("WheelSpeedFront", True), ("WheelSpeedRear", False)):
            start = rig.now_s
            rig.frame(frame).stop()
            rig.run_for(0.005)
            rig.frame(frame).resume()
            rig.run_for(0.01)
            echoes = [s.value for s in rig.history("BrakePressureCmd.SensorCounterEcho", start + 0.0015,
                                                   start + 0.005)]
            assert len(echoes) >= 3, echoes
            steps = {(b - a) % 16 for a, b in zip(echoes, echoes[1:])}
            assert steps == ({1} if fresh else {0}), (frame, echoes)


# ---------------------------------------------------------------------------------------------- stimulus node
def _stimulus_rig(tmp_path, **kw):
    return Rig(RigConfig("paper_4w", bus="virtual", plant="stimulus", **kw), workdir=tmp_path)


def test_the_stimulus_node_sends_the_rolling_car_and_the_ecu_passes_the_drivers_pressure(tmp_path):
    """Open loop: the four sensor frames as the car rolls unbraked at the scenario's 40 m/s; the ECU's reference
    speed is that speed, no sensor faulted, no lamp, no pressure; a master-cylinder pressure set on the stimulus
    reaches every channel (no wheel decelerates: nothing to regulate)."""
    with _stimulus_rig(tmp_path) as rig:
        assert rig.node is None  # no vehicle on the bus: the frames are the stimulus node's
        rig.run_until(1.0)
        v = rig.scenario.run.initial_speed_mps
        w = v / rig.scenario.chassis.wheel_radius_m
        assert rig.value("WheelSpeedFront.WheelSpeedFL_radps") == pytest.approx(w, abs=0.005)
        assert rig.value("AbsVehicleState.RefSpeed_mps") == pytest.approx(v, abs=0.01)
        rig.assert_always((sig("AbsVehicleState.SensorFault") == 0) & (sig("AbsVehicleState.AbsWarningLamp") == 0)
                          & (sig("BrakePressureCmd.PressureCmdFL_bar") == 0), for_s=0.2)
        rig.set("WheelSpeedFront.MasterCylPressure_bar", 80.0)
        for w in ("FL", "FR", "RL", "RR"):
            rig.wait_for(sig(f"BrakePressureCmd.PressureCmd{w}_bar").between(79.9, 80.1), within_s=0.05)
        assert rig.value("AbsVehicleState.AbsActive") == 0 and rig.value("AbsVehicleState.SensorFault") == 0


def test_a_dead_sensor_on_the_stimulus_node_is_latched_after_its_debounce_and_no_sooner(tmp_path):
    """FL reads 0 rad/s flagged valid while the others roll at 40 m/s unbraked: its fault bit and the ABS lamp
    after the ECU's sensor_zero_s (0.5 s), not before it; the other three sensors stay good."""
    with _stimulus_rig(tmp_path) as rig:
        rig.run_until(1.0)
        rig.set("WheelSpeedFront.WheelSpeedFL_radps", 0.0)
        rig.assert_never(sig("AbsVehicleState.SensorFault") != 0, for_s=0.45)
        hit = rig.wait_for(sig("AbsVehicleState.SensorFault") == 1, within_s=0.1)  # FL's bit alone
        assert 1.5 <= hit.time_s <= 1.52, hit.time_s
        rig.wait_for(sig("AbsVehicleState.AbsWarningLamp") == 1, within_s=0.05)
        rig.assert_always(sig("AbsVehicleState.SensorFault") == 1, for_s=0.3)  # latched, and only FL


def test_a_stimulus_value_is_laid_over_the_rolling_cars_signal_by_signal(tmp_path):
    """``stimulus={"WheelSpeedFront": {"WheelValidFL": 0}}`` changes that one signal: FL is flagged invalid from
    the start and latched after the sensor timeout, FR (same frame) keeps its valid bit and speed."""
    with _stimulus_rig(tmp_path, stimulus={"WheelSpeedFront": {"WheelValidFL": 0}}) as rig:
        rig.run_until(0.5)
        assert rig.value("WheelSpeedFront.WheelValidFL") == 0 and rig.value("WheelSpeedFront.WheelValidFR") == 1
        assert rig.value("WheelSpeedFront.WheelSpeedFR_radps") > 100.0
        assert rig.value("AbsVehicleState.SensorFault") == 1  # FL only


def test_the_stimulus_node_refuses_the_quarter_cars_pedal(tmp_path):
    with _stimulus_rig(tmp_path) as rig:
        with pytest.raises(RigError, match=r"four-channel ECU reads WheelSpeedFront\.MasterCylPressure_bar"):
            rig.set("WheelSpeed.BrakeDemand_Nm", 100.0)
