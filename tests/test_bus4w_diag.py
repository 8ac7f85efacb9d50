"""UDS on the four-channel ECU (ecu.app4w + ecu.diag): a DTC per wheel-speed sensor and for the inertial sensor,
live DIDs per wheel; a quarter-car ECU answers requestOutOfRange for the per-wheel DIDs."""

from __future__ import annotations

import os

import pytest
from test_bus4w import Feeder

from ecu.app import EcuApplication
from ecu.config import ControllerConfig
from ecu.diag.description import load_description
from ecu.diag.node import WHEEL_DIDS, DiagNode
from ecu.diag.nvm import NvmStore

DESC = load_description()
TEST_FAILED, CONFIRMED = 0x01, 0x08


def attach(app) -> DiagNode:
    node = DiagNode(nvm=NvmStore(None), secret=os.urandom(32), clock=lambda: 1000.0)
    app.attach_diagnostics(node)
    return node


def status(node: DiagNode, name: str) -> int:
    return node.dtc.records[DESC.dtc_by_name(name).number].status


def rdbi(node: DiagNode, did: int) -> bytes:
    return node.server.handle(bytes([0x22, did >> 8, did & 0xFF]), False, 1000.0)


def test_a_lost_wheel_sensor_sets_its_own_dtc_only():
    f = Feeder()
    node = attach(f.app)
    for _ in range(100):
        f.period()
    names = ("wheel_speed_fl_lost", "wheel_speed_fr_lost", "wheel_speed_rl_lost", "wheel_speed_rr_lost",
             "inertial_sensor_invalid")
    assert all(not status(node, n) & TEST_FAILED for n in names)
    for _ in range(50):
        f.period(valid=(True, True, True, False))
    assert status(node, "wheel_speed_rr_lost") & (TEST_FAILED | CONFIRMED) == TEST_FAILED | CONFIRMED
    assert all(not status(node, n) & TEST_FAILED for n in names if n != "wheel_speed_rr_lost")
    assert DESC.dtc_by_name("wheel_speed_rr_lost").warning_indicator


def test_a_lost_inertial_sensor_sets_its_dtc():
    """Inertial frames that come with InertialStatus 0: the sensor's DTC, latched; not the frame's."""
    f = Feeder()
    node = attach(f.app)
    for _ in range(100):
        f.period()
    for _ in range(200):
        if f.k % 10 == 0:
            f.app.on_frame(f.inertial((0.0, 0.0, 0.0, False, (f.k // 10) & 15)))
        f.period(send=("front", "rear"))
    assert status(node, "inertial_sensor_invalid") & TEST_FAILED and f.app.abs4.inertial_fault
    assert not status(node, "inertial_frame_lost") & TEST_FAILED
    assert not status(node, "wheel_speed_fl_lost") & TEST_FAILED


def test_a_missing_inertial_frame_sets_its_comm_dtc_until_the_frames_return():
    """No Inertial frame for 200 periods: U1417-87 and the reference on the wheels only, no sensor's DTC; the
    frames back, the DTC passes and the inertial sensor is used again."""
    f = Feeder()
    node = attach(f.app)
    for _ in range(100):
        f.period()
    for _ in range(200):
        f.period(send=("front", "rear"))
    assert status(node, "inertial_frame_lost") & TEST_FAILED and f.app.abs4.inertial_comm_lost
    assert not status(node, "inertial_sensor_invalid") & TEST_FAILED and not f.app.abs4.inertial_fault
    for _ in range(60):  # the receive check follows the Inertial's new alive counter after its resync frames
        f.period()
    assert not status(node, "inertial_frame_lost") & TEST_FAILED and not f.app.abs4.inertial_comm_lost


def test_live_dids_per_wheel():
    f = Feeder()
    node = attach(f.app)
    for _ in range(100):
        f.period(w=(100.0, 101.0, 102.0, 103.0))
    did = DESC.did_by_name("wheel_speeds")
    resp = rdbi(node, did.id)
    assert resp[:3] == bytes([0x62, did.id >> 8, did.id & 0xFF]) and len(resp) == 3 + 8
    speeds = [int.from_bytes(resp[3 + 2 * i:5 + 2 * i], "big") * 0.01 for i in range(4)]
    r, scale = f.app.four.car.wheel_radius_m, f.app.abs4.radius_scale  # the radii the ECU learnt rolling
    assert speeds == pytest.approx([w * r * s for w, s in zip((100.0, 101.0, 102.0, 103.0), scale)], abs=0.011)
    assert speeds[0] < speeds[3]
    for name in WHEEL_DIDS:
        d = DESC.did_by_name(name)
        assert rdbi(node, d.id)[0] == 0x62, name
    ref = rdbi(node, DESC.did_by_name("reference_speed").id)
    assert int.from_bytes(ref[3:5], "big") * 0.01 == pytest.approx(f.app.abs4.reference_speed_mps, abs=0.011)


def test_quarter_car_ecu_answers_request_out_of_range_for_the_wheel_dids():
    app = EcuApplication(ControllerConfig(), "acm")
    node = attach(app)
    app.cycle()
    for name in WHEEL_DIDS:
        assert rdbi(node, DESC.did_by_name(name).id) == bytes([0x7F, 0x22, 0x31]), name
    assert rdbi(node, DESC.did_by_name("vehicle_speed").id)[0] == 0x62


def test_dtc_states_follow_every_latched_fault_and_build_nothing_while_none_changes():
    from ecu.build4w import build_four_wheel_ecu, load_four_wheel_ecu_config

    app = build_four_wheel_ecu(load_four_wheel_ecu_config(None), "acm")
    a = app.abs4
    names = ("wheel_sensor_fl", "wheel_sensor_fr", "wheel_sensor_rl", "wheel_sensor_rr", "inertial_sensor",
             "wheel_frame_front", "wheel_frame_rear", "inertial_frame")
    first = app.dtc_states()
    assert first == tuple((n, False) for n in names)
    assert app.dtc_states() is first  # unchanged: the same answer, not a new one

    def set_flag(i: int, on: bool) -> None:
        if i < 4:
            a.sensor_fault[i] = on
        elif i == 4:
            a.inertial_fault = on
        elif i < 7:
            a.comm_lost[1 if i == 5 else 2] = on  # either wheel of the axle's frame
        else:
            a.inertial_comm_lost = on

    for i, name in enumerate(names):  # each flag on its own, then off again
        set_flag(i, True)
        assert app.dtc_states() == tuple((n, n == name) for n in names)
        set_flag(i, False)
        assert app.dtc_states() == first


def test_a_missing_front_frame_sets_its_comm_dtc_while_it_stays_away_and_no_sensor_dtc():
    """No WheelSpeedFront for 50 periods: U1415-87 fails (confirmed, the lamp), no wheel-speed sensor's DTC; the
    frames back (the receive check follows the sender's new counter after its resync frames), the DTC passes
    (testFailed off, confirmed kept) and the ABS is back in normal mode."""
    f = Feeder()
    node = attach(f.app)
    for _ in range(100):
        f.period()
    sensors = ("wheel_speed_fl_lost", "wheel_speed_fr_lost", "wheel_speed_rl_lost", "wheel_speed_rr_lost")
    for _ in range(50):
        f.period(send=("rear", "inertial"))
    assert status(node, "wheel_speed_front_frame_lost") & (TEST_FAILED | CONFIRMED) == TEST_FAILED | CONFIRMED
    assert not status(node, "wheel_speed_rear_frame_lost") & TEST_FAILED
    assert all(not status(node, n) & TEST_FAILED for n in sensors)
    assert f.app.abs4.degraded != 0 and f.app.abs4.abs_warning_lamp
    for _ in range(20):
        f.period()
    assert status(node, "wheel_speed_front_frame_lost") & (TEST_FAILED | CONFIRMED) == CONFIRMED
    assert f.app.abs4.degraded == 0 and not any(f.app.abs4.comm_lost) and not any(f.app.abs4.sensor_fault)
    assert DESC.dtc_by_name("wheel_speed_front_frame_lost").warning_indicator
