"""Requirements: the ABS leaves a braking driver alone on a good road and takes over on an ice patch.

Scenario: 600 N m at the wheel from 15 m/s (no lock on dry asphalt), ice patch (peak friction 0.2) from 0.3 s
to 1.5 s, dry again after it.
"""

from pathlib import Path

import pytest

from plant_hil.testing import sig

SCENARIO = Path(__file__).parent / "scenarios" / "ice_patch.toml"
DEMAND_NM = 600.0
PATCH_S, PATCH_END_S = 0.3, 1.5
torque = sig("BrakeCmd.BrakeTorqueCmd_Nm")


@pytest.mark.requirement("REQ-ACT-1")
def test_full_driver_pressure_on_dry_before_the_patch(abs_rig):
    """REQ-ACT-1: on dry asphalt, after its first 10 ms, the ECU passes the driver's full demand through."""
    rig = abs_rig(SCENARIO)
    rig.run_until(0.010)
    rig.assert_always(torque >= DEMAND_NM - 0.5, for_s=PATCH_S - 0.02)


@pytest.mark.requirement("REQ-ACT-2")
def test_modulates_within_50_ms_on_the_ice_patch(abs_rig):
    """REQ-ACT-2: within 50 ms of reaching the ice patch the ECU cuts the torque below the driver's demand."""
    rig = abs_rig(SCENARIO)
    rig.run_until(PATCH_S)
    # the cut is the patch's: up to the patch the ECU still passed the full demand through
    assert rig.value("BrakeCmd.BrakeTorqueCmd_Nm") >= DEMAND_NM - 0.5, "modulating before the patch"
    rig.wait_for(torque < DEMAND_NM - 10.0, within_s=0.050)


@pytest.mark.requirement("REQ-ACT-3")
def test_slip_held_near_target_on_the_patch(abs_rig):
    """REQ-ACT-3: once settled on the patch (from 0.6 s) the ECU holds the wheel slip within 0.2 +- 0.05."""
    rig = abs_rig(SCENARIO)
    rig.run_until(0.6)
    rig.assert_always(sig("EcuStatus.Slip").between(0.15, 0.25), for_s=PATCH_END_S - 0.6 - 0.01)


@pytest.mark.requirement("REQ-ACT-4")
def test_true_slip_stays_below_lock_on_the_patch(abs_rig):
    """REQ-ACT-4: the wheel never locks on the patch: true slip (rig's truth) stays below 0.5."""
    rig = abs_rig(SCENARIO)
    rig.run_until(PATCH_S)
    rig.assert_never(sig("VehicleTruth.SlipTrue") >= 0.5, for_s=PATCH_END_S - PATCH_S)


@pytest.mark.requirement("REQ-ACT-5")
def test_full_pressure_back_after_the_patch(abs_rig):
    """REQ-ACT-5: back on dry asphalt the driver's full demand returns within 100 ms."""
    rig = abs_rig(SCENARIO)
    rig.run_until(PATCH_END_S)
    rig.wait_for(torque >= DEMAND_NM - 0.5, within_s=0.100)
