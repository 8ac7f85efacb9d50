"""Requirements: sensor supervision. After 10 ms without a valid wheel-speed sample the ECU fails safe (the
vehicle brakes conventionally with the driver's demand); it recovers only after 20 ms of clean samples; short
disturbances are rejected without a fail-safe.

Scenario: panic stop (2000 N m) on dry asphalt from 15 m/s; faults start at 0.2 s.
"""

from pathlib import Path

import pytest

from plant_hil.testing import EcuMode, FaultFlag, sig

SCENARIO = Path(__file__).parent / "scenarios" / "panic_dry.toml"
FAULT_S = 0.2
mode = sig("BrakeCmd.EcuMode")


@pytest.fixture
def failed_safe(abs_rig):
    """The rig after a sensor loss at 0.2 s (SensorStatus = invalid), once the ECU has failed safe."""
    rig = abs_rig(SCENARIO)
    rig.run_until(FAULT_S)
    rig.set("WheelSpeed.SensorStatus", 0)
    rig.wait_for(mode == EcuMode.FAIL_SAFE, within_s=0.015)
    return rig


@pytest.mark.requirement("REQ-FS-1")
def test_failsafe_within_15_ms_of_sensor_loss(abs_rig):
    """REQ-FS-1: an invalid wheel-speed sensor puts the ECU in FailSafe within 15 ms, flagged in EcuStatus."""
    rig = abs_rig(SCENARIO)
    rig.run_until(FAULT_S)
    rig.set("WheelSpeed.SensorStatus", 0)
    rig.wait_for(mode == EcuMode.FAIL_SAFE, within_s=0.015)
    rig.wait_for(sig("EcuStatus.FaultFlags").bit(FaultFlag.SENSOR_TIMEOUT), within_s=0.011)


@pytest.mark.requirement("REQ-FS-2")
def test_failsafe_brakes_conventionally(failed_safe):
    """REQ-FS-2: in FailSafe the ECU does not modulate; the vehicle brakes with the driver's full demand."""
    rig = failed_safe
    rig.assert_always((sig("BrakeCmd.AbsActive") == 0) & (sig("BrakeCmd.BrakeTorqueCmd_Nm") == 2000), for_s=0.1)
    rig.wait_for(sig("VehicleTruth.FallbackActive") == 1, within_s=0.011)


@pytest.mark.requirement("REQ-FS-3")
def test_recovery_after_the_fault_clears(failed_safe):
    """REQ-FS-3: once the sensor is valid again the ECU regulates again within 30 ms."""
    rig = failed_safe
    rig.run_for(0.05)
    rig.set("WheelSpeed.SensorStatus", 1)
    rig.wait_for(mode == EcuMode.ACTIVE, within_s=0.030)


@pytest.mark.requirement("REQ-FS-4")
def test_no_recovery_before_the_hysteresis(failed_safe):
    """REQ-FS-4: the ECU stays in FailSafe for at least 15 ms of valid samples (no flicker)."""
    rig = failed_safe
    rig.run_for(0.05)
    rig.set("WheelSpeed.SensorStatus", 1)
    rig.assert_always(mode == EcuMode.FAIL_SAFE, for_s=0.015)


@pytest.mark.requirement("REQ-FS-5")
def test_short_crc_burst_is_rejected_without_failsafe(abs_rig):
    """REQ-FS-5: 5 WheelSpeed frames with a wrong CRC are rejected and counted, but do not fail safe."""
    rig = abs_rig(SCENARIO)
    rig.run_until(FAULT_S)
    before = rig.value("EcuRxDiag.RxBadCrc")
    rig.frame("WheelSpeed").wrong_crc(5)
    rig.assert_never(mode == EcuMode.FAIL_SAFE, for_s=0.1)
    rig.wait_for(sig("EcuRxDiag.RxBadCrc") == before + 5, within_s=0.1)


@pytest.mark.requirement("REQ-FS-6")
def test_frozen_alive_counter_fails_safe(abs_rig):
    """REQ-FS-6: a WheelSpeed alive counter that stops counting is a lost sensor: FailSafe within 15 ms."""
    rig = abs_rig(SCENARIO)
    rig.run_until(FAULT_S)
    rig.frame("WheelSpeed").freeze_counter()
    rig.wait_for(mode == EcuMode.FAIL_SAFE, within_s=0.015)
