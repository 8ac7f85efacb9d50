"""The rig in real time with the four-wheel vehicle and the four-channel ECU: its cycle released by the period's
WheelSpeedRear and its BrakePressureCmd timed against it, a dead or hung four-channel ECU failed within its window
plus a second, a stall of the vehicle inconclusive (never a failure), wheel-sensor faults on the way to the bus,
the stimulus node in the vehicle's place.

Like tests/test_hil_realtime.py, the timed tests provoke what they time (a SIGSTOP of the vehicle, a broken ECU
build); none asserts how well this machine keeps time. Each starts after the scenario's 1 s of unbraked rolling.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from plant_hil.testing import EcuMode, Rig, RigConfig, RigError, sig
from plant_hil.testing.rt_timing import Inconclusive
from plant_hil.testing.watch import ParticipantFailure

BUILDS = Path(__file__).parent / "hil_broken" / "builds.py"


def test_the_four_channel_ecu_regulates_in_real_time(tmp_path):
    """The pedal at 1 s: ABS active within 0.3 s, the ECU in ACTIVE for 0.5 s of regulation, its reference speed
    (estimated from the wheels) near the vehicle's, and its commands timed on the four-wheel frames."""
    with Rig(RigConfig("paper_4w", mode="realtime"), workdir=tmp_path) as rig:
        assert rig.four_wheel and rig.sync_frame == "WheelSpeedRear"
        start = rig.scenario.driver.brake_start_s
        rig.run_until(start)
        rolling = rig.history("AbsVehicleState.AbsActive", 0.5, start)
        assert len(rolling) >= 40 and all(s.value == 0 for s in rolling)  # no ABS while the car rolls unbraked
        rig.wait_for(sig("AbsVehicleState.AbsActive") != 0, within_s=0.3)
        monitor = rig.monitor_cycle_time("BrakePressureCmd")
        rig.assert_always(sig("BrakePressureCmd.EcuMode") == EcuMode.ACTIVE, for_s=0.5)
        v = rig.value("VehicleTruth4W.VehicleSpeed_mps")
        assert rig.value("AbsVehicleState.RefSpeed_mps") == pytest.approx(v, rel=0.05)
        # every command of the window reached the cycle-time monitor, timed net of its sensor frame's lateness
        assert monitor.frames_seen >= 0.9 * 0.5 / rig.period_s, monitor.frames_seen


@pytest.mark.parametrize("build, cause", [
    ("HungEcu4W", r"ECU stopped answering \(hung or silent\): no BrakePressureCmd for \d+ ms .* while the "
                  r"vehicle's WheelSpeedRear frames kept coming"),
    ("SilentEcu4W", r"ECU stopped answering \(hung or silent\): no BrakePressureCmd for \d+ ms"),
])
def test_a_hung_or_silent_four_channel_ecu_fails_within_its_window_and_a_second(tmp_path, build, cause):
    cfg = RigConfig("paper_4w", mode="realtime", ecu_build=f"{BUILDS}:{build}")
    with Rig(cfg, workdir=tmp_path) as rig:
        t0 = time.monotonic()
        with pytest.raises(ParticipantFailure, match=cause):
            rig.assert_always(sig("BrakePressureCmd.EcuMode") != EcuMode.FAIL_SAFE, for_s=0.5)
        assert time.monotonic() - t0 < 0.5 + 1.0


def test_a_stalled_four_wheel_vehicle_is_inconclusive_never_failed_and_abs_returns(tmp_path):
    """The vehicle stopped for 60 ms while ABS regulates: the ECU's sensor timeout puts it in fail-safe, which the
    check blames on nobody: the rig measured its own stall. With the frames back the ECU regulates again, in
    normal mode: a missing frame is a comm fault that ends, no sensor's fault latched."""
    with Rig(RigConfig("paper_4w", mode="realtime"), workdir=tmp_path) as rig:
        rig.run_until(rig.scenario.driver.brake_start_s)
        rig.wait_for(sig("BrakePressureCmd.EcuMode") == EcuMode.ACTIVE, within_s=0.5)
        pid = rig.plant_child.proc.pid
        stopped = {}

        def stall():
            time.sleep(0.02)
            stopped["wall"] = time.time()
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.06)
            os.kill(pid, signal.SIGCONT)
        th = threading.Thread(target=stall, daemon=True)
        th.start()
        th.join()
        until_s = stopped["wall"] + 0.06 - rig._t0_wall + 0.1
        with pytest.raises(Inconclusive, match=r"^inconclusive: the vehicle ran late by \d+\.\d ms at .* in the "
                                               r"window .* of BrakePressureCmd\.EcuMode != FAIL_SAFE"):
            rig.assert_always(sig("BrakePressureCmd.EcuMode") != EcuMode.FAIL_SAFE,
                              for_s=max(0.4, until_s - rig.now_s))
        assert any(s.value == EcuMode.FAIL_SAFE for s in rig.history("BrakePressureCmd.EcuMode", start_s=0.0))
        rig.run_until(until_s + 0.05)  # the frames back, the E2E resync and the supervision's recovery done
        rig.assert_always(sig("BrakePressureCmd.EcuMode") == EcuMode.ACTIVE, for_s=0.2)
        rig.wait_for(sig("AbsVehicleState.DegradedMode") == 0, within_s=0.05)
        assert rig.value("AbsVehicleState.SensorFault") == 0


def test_a_wheel_sensor_fault_reaches_the_ecu_in_real_time(tmp_path):
    faults = tmp_path / "faults.toml"
    faults.write_text('[[sensor]]\nsensor = "rl"\nkind = "invalid"\nstart_s = 1.2\n')
    with Rig(RigConfig("paper_4w", mode="realtime", sensor_faults=faults), workdir=tmp_path / "rig") as rig:
        rig.run_until(1.1)
        assert rig.value("WheelSpeedRear.WheelValidRL") == 1
        rig.wait_for(sig("WheelSpeedRear.WheelValidRL") == 0, within_s=0.2)
        rig.wait_for(sig("AbsWheelStatus.SensorFault[RL]") == 1, within_s=0.1)


def test_the_stimulus_node_drives_the_four_channel_ecu_in_real_time(tmp_path):
    """The stimulus node's process sends the four sensor frames on their cycle times (no vehicle): the ECU's
    cycle is released by its WheelSpeedRear, and a front-left sensor that reads 0 is latched after the ECU's
    0.5 s, as in lockstep."""
    with Rig(RigConfig("paper_4w", mode="realtime", plant="stimulus"), workdir=tmp_path) as rig:
        rig.run_until(0.5)
        assert rig.value("AbsVehicleState.RefSpeed_mps") == pytest.approx(rig.scenario.run.initial_speed_mps, abs=0.01)
        monitor = rig.monitor_cycle_time("BrakePressureCmd")
        rig.set("WheelSpeedFront.WheelSpeedFL_radps", 0.0)
        rig.assert_never(sig("AbsVehicleState.SensorFault") != 0, for_s=0.45)
        rig.wait_for(sig("AbsVehicleState.SensorFault") == 1, within_s=0.1)
        rig.wait_for(sig("AbsVehicleState.AbsWarningLamp") == 1, within_s=0.05)
        assert monitor.frames_seen >= 0.9 * 0.45 / rig.period_s, monitor.frames_seen


def test_the_quarter_cars_pedal_is_refused_on_the_four_wheel_rig(tmp_path):
    with Rig(RigConfig("paper_4w", bus="virtual"), workdir=tmp_path) as rig:
        with pytest.raises(RigError, match=r"WheelSpeed\.BrakeDemand_Nm is the quarter car's pedal"):
            rig.set("WheelSpeed.BrakeDemand_Nm", 100.0)
        with pytest.raises(RigError, match=r"WheelSpeed: the quarter car sends it, not this rig's four-wheel "
                                           r"vehicle \(it sends WheelSpeedFront, WheelSpeedRear, Inertial, "
                                           r"VehicleTruth4W\)"):
            rig.frame("WheelSpeed")
