"""Requirement: without a brake demand the ABS does nothing (no pumping, no torque)."""

from pathlib import Path

import pytest

from plant_hil.testing import EcuMode, sig

SCENARIO = Path(__file__).parent / "scenarios" / "cruise.toml"


@pytest.mark.requirement("REQ-PAS-1")
def test_no_activation_without_braking(abs_rig):
    """REQ-PAS-1: with the pedal released the ECU never reports ABS active and stays passive."""
    rig = abs_rig(SCENARIO)
    rig.assert_never((sig("BrakeCmd.AbsActive") == 1) | (sig("BrakeCmd.EcuMode") != EcuMode.PASSIVE), for_s=0.5)


@pytest.mark.requirement("REQ-PAS-2")
def test_no_brake_torque_without_braking(abs_rig):
    """REQ-PAS-2: with the pedal released no brake torque reaches the wheel (rig's truth)."""
    rig = abs_rig(SCENARIO)
    rig.assert_always(sig("VehicleTruth.TorqueApplied_Nm") == 0, for_s=0.5)
