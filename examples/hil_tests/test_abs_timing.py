"""Requirements: the ECU's frames keep their DBC cycle times and their E2E protection, also with a loaded bus.

In lockstep the times are simulated (each BrakeCmd answers one WheelSpeed period); run with
``--abs-mode realtime`` to check the wall-clock cycle times of the running ECU.
"""

from pathlib import Path

SCENARIO = Path(__file__).parent / "scenarios" / "ice_patch.toml"


def test_command_cycle_time_under_load(abs_rig):
    """REQ-TIM-1: BrakeCmd (1 ms) and EcuStatus (10 ms) keep their cycle within 10 % while another node floods
    the bus with 5000 frames/s."""
    rig = abs_rig(SCENARIO)
    babbler = rig.send_periodic("EcuTiming", cycle_s=0.0002)  # a babbling node on ID 0x610
    rig.monitor_cycle_time("BrakeCmd", tolerance=0.1)
    rig.monitor_cycle_time("EcuStatus", tolerance=0.1)
    rig.run_for(0.5)
    assert len(babbler.sent) >= 2400  # the load was there: 5 frames per millisecond
    rig.check_monitors()


def test_ecu_frames_e2e_protected(abs_rig):
    """REQ-TIM-2: every BrakeCmd of a whole ice-patch manoeuvre has a valid CRC and a running alive counter."""
    rig = abs_rig(SCENARIO)
    rig.monitor_e2e("BrakeCmd")
    rig.run_for(1.0)
    # checked by the plugin when the test body has passed (failures list the frames' times)
