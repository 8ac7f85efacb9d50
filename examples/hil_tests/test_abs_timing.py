"""Requirements: the ECU's frames keep their DBC cycle times and their E2E protection, also with a loaded bus.

In lockstep the times are simulated (each BrakeCmd answers one WheelSpeed period); run with
``--abs-mode realtime`` to check the wall-clock cycle times of the running ECU.
"""

from pathlib import Path

import pytest

from plant_hil.testing import sig

SCENARIO = Path(__file__).parent / "scenarios" / "ice_patch.toml"
PANIC = Path(__file__).parent / "scenarios" / "panic_dry.toml"


@pytest.mark.requirement("REQ-TIM-1")
def test_command_cycle_time_under_load(abs_rig):
    """REQ-TIM-1: BrakeCmd (1 ms) and EcuStatus (10 ms) keep their cycle within 10 % while another node floods
    the bus with 5000 frames/s."""
    rig = abs_rig(SCENARIO)
    # a babbling node on ID 0x321 (a frame of the four-channel ECU, not on this bus): the ECU's own EcuTiming
    # reports stay its own (the real-time rig reads its wake-up lateness from them)
    babbler = rig.send_periodic("AbsVehicleState", cycle_s=0.0002)
    cmd = rig.monitor_cycle_time("BrakeCmd", tolerance=0.1)
    status = rig.monitor_cycle_time("EcuStatus", tolerance=0.1)
    rig.run_for(0.5)
    assert len(babbler.sent) >= 2400  # the load was there: 5 frames per millisecond
    rig.check_monitors()
    # and the frames were there to time: one per cycle over the 0.5 s (the monitors fail on gaps, not on counts)
    assert cmd.frames_seen >= 500 and status.frames_seen >= 50, (cmd.frames_seen, status.frames_seen)


@pytest.mark.requirement("REQ-TIM-2")
def test_ecu_frames_e2e_protected(abs_rig):
    """REQ-TIM-2: over a whole panic stop (15 m/s to below 0.5 m/s) the ECU sends a BrakeCmd every 1 ms period,
    each with a valid CRC and a running alive counter (an ECU that falls silent has no bad frames either: the
    frames are counted)."""
    rig = abs_rig(PANIC)
    e2e = rig.monitor_e2e("BrakeCmd")
    stop = rig.wait_for(sig("WheelSpeed.VehicleSpeed_mps") < 0.5, within_s=3.0)
    rig.check_monitors()
    # periods 0 .. the one before the stop's, each answered once (the stop's own answer follows its sensor frame)
    periods = round(stop.time_s / rig.period_s)
    assert e2e.frames_seen >= periods, f"{e2e.frames_seen} BrakeCmd frames over the {periods} periods of the stop"


@pytest.mark.requirement("REQ-TIM-3")
def test_ecu_cycle_fits_its_period(abs_rig):
    """REQ-TIM-3: the ECU's cycle fits in its control period, as the ECU reports it (EcuTiming.ExecTimeMax_us,
    its longest cycle of each 10 ms; in lockstep the cycle's processor time, since simulated time hides a slow
    cycle): over the ice-patch manoeuvre at most 1 % of the 10 ms windows (and at least a lone one) saw a cycle
    longer than the period (a lone overrun is the host's, a collection pause or a preemption; a slow cycle is in
    every window)."""
    rig = abs_rig(SCENARIO)
    rig.run_for(1.0)
    windows = rig.history("EcuTiming.ExecTimeMax_us", start_s=0.0)
    period_us = rig.period_s * 1e6
    over = [w for w in windows if w.value > period_us]
    # the cycles first: a slow ECU also sends fewer EcuTiming frames (one per 10 of its cycles), and the reason
    # to name is its cycle
    assert len(over) <= max(1, len(windows) // 100), (
        f"EcuTiming.ExecTimeMax_us > {period_us:g} us (the control period) in {len(over)} of {len(windows)} "
        f"10 ms windows: " + ", ".join(f"{w.value:g} us at {w.time_s:.3f} s" for w in over[:5]))
    assert len(windows) >= 99, f"EcuTiming: {len(windows)} frames in 1 s, expected one every 10 ms"
