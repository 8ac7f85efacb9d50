"""The four-wheel rig on the bus: the four-channel ECU application (ecu.app4w), the four-wheel vehicle node
(plant_hil.nodes.vehicle4w_node) and the offline link through the DBC (plant_hil.runs.dbc_link4w)."""

from __future__ import annotations

import dataclasses
import random

import can
import numpy as np
import pytest

from ecu.app4w import FourWheelEcuApplication, periodic_schedule_4w
from ecu.comms import codec, dbc, e2e
from ecu.config4w import load_four_channel_config
from ecu.safety import SafetyConfig
from plant_hil.nodes.vehicle4w_node import VehicleNode4W
from plant_hil.nodes.vehicle_runtime import run_lockstep
from plant_hil.runs.dbc_link4w import DbcLink4W
from plant_hil.runs.inprocess import LockstepBus
from plant_hil.runs.offline4w import ecu_columns4w, simulate_4w
from plant_hil.vehicle.scenario4w import load_scenario4w

R = codec.RejectReason
ECU_RX = ("WheelSpeedFront", "WheelSpeedRear", "Inertial", "LockstepTick")
MAX_TIME_S = 2.5  # 1 s unbraked rolling, then the pedal, ABS and the 0.9 -> 0.2 jump at 1 s of braking


def short_paper_4w(max_time_s: float = MAX_TIME_S):
    sc = load_scenario4w("paper_4w")
    return dataclasses.replace(sc, run=dataclasses.replace(sc.run, max_time_s=max_time_s))


def make_app(sc, **kw) -> FourWheelEcuApplication:
    four = load_four_channel_config(dict(sc.abs), source="paper_4w [abs]")
    return FourWheelEcuApplication(sc.controller, "acm", SafetyConfig(), four, **kw)


class RecordingLockstepBus(LockstepBus):
    """The in-process lockstep link, recording every frame the ECU sends; ``truth`` decides what the ECU gets of
    the rig's truth frame: "pass" (as sent), "corrupt" (payload replaced), "drop" (never delivered)."""

    def __init__(self, app, truth: str = "drop", seed: int = 1):
        rx = ECU_RX + (("VehicleTruth4W",) if truth != "drop" else ())
        super().__init__(app, dbc.can_filters(*rx), dbc.can_filters("BrakePressureCmd"), channel="test")
        self.truth = truth
        self.truth_id = dbc.frame_id("VehicleTruth4W")
        self.rng = random.Random(seed)
        self.sent_by_ecu: list[tuple[int, bytes]] = []
        self.truth_delivered = 0
        # record every frame the ECU sends (the vehicle's own receiver takes only BrakePressureCmd)
        self._to_vehicle_ids = frozenset(m.frame_id for m in dbc.messages().values() if "ECU" in m.senders)
        app.status_frames = True

    def send(self, msg, timeout=None):
        if msg.arbitration_id == self.truth_id and self.truth == "corrupt":
            if self.rng.random() < 0.5:
                data = bytes(self.rng.getrandbits(8) for _ in range(8))  # garbage, often out of range
            else:  # a well-formed truth frame that lies: standstill, full yaw
                data = bytes(codec.frame_codec("VehicleTruth4W").encode((1.0, 0.0, 1.9, 0.4, 1.4, True)).data)
            msg = can.Message(arbitration_id=self.truth_id, is_extended_id=False, data=data)
        if msg.arbitration_id == self.truth_id and msg.arbitration_id in self._to_ecu:
            self.truth_delivered += 1
        n = len(self._inbox)
        super().send(msg, timeout)
        self.sent_by_ecu.extend((m.arbitration_id, bytes(m.data)) for m in list(self._inbox)[n:])


def lockstep_run(sc, truth: str = "drop", faults=None):
    app = make_app(sc, trace_capacity=short_paper_4w_periods(sc))
    bus = RecordingLockstepBus(app, truth)
    node = VehicleNode4W(sc, bus, sensor_faults=faults)
    try:
        assert run_lockstep(node, lambda: False) == "finished"
    finally:
        bus.shutdown()
    return app, node, bus


def short_paper_4w_periods(sc) -> int:
    from plant_hil.vehicle.four_wheel import FourWheelVehicle

    return FourWheelVehicle(sc).max_periods


@pytest.fixture(scope="module")
def paper_runs():
    sc = short_paper_4w()
    offline = simulate_4w(sc, "acm", link=DbcLink4W(sc.run.control_period_s))
    app, node, bus = lockstep_run(sc)
    return sc, offline, app, node, bus


def test_lockstep_equals_offline_through_the_dbc_bit_for_bit(paper_runs):
    sc, offline, app, node, _ = paper_runs
    bus_trace = node.veh.trace()
    assert node.stats.fallback_periods == 0
    assert len(bus_trace["time_s"]) == len(offline.trace["time_s"]) == node.veh.max_periods
    for name, col in bus_trace.items():
        np.testing.assert_array_equal(col, offline.trace[name], err_msg=name)
    # The ECU's side too: every column of the offline ECU trace, cycle by cycle.
    ecu = app.trace.columns()
    for name in ecu_columns4w():
        np.testing.assert_array_equal(ecu[name], offline.trace[name], err_msg=name)
    # The run exercises what it claims to: ABS regulated and the reference speed was estimated (not given).
    assert offline.summary["reference_speed_error_periods"] > 100
    assert max(offline.trace[f"abs_active_{w}"].max() for w in ("fl", "fr", "rl", "rr")) == 1.0


def test_ecu_output_is_bit_identical_with_the_truth_frame_corrupted_or_absent(paper_runs):
    sc, _, _, _, dropped = paper_runs
    _, _, passed = lockstep_run(sc, truth="pass")
    _, _, corrupted = lockstep_run(sc, truth="corrupt")
    periods = short_paper_4w_periods(sc)
    n_truth = len(range(0, periods, round(dbc.cycle_time_s("VehicleTruth4W") / sc.run.control_period_s)))
    assert passed.truth_delivered == corrupted.truth_delivered == n_truth and dropped.truth_delivered == 0
    assert len(dropped.sent_by_ecu) > periods
    assert passed.sent_by_ecu == dropped.sent_by_ecu
    assert corrupted.sent_by_ecu == dropped.sent_by_ecu


def test_ecu_broadcasts_at_their_cycle_times(paper_runs):
    sc, _, app, _, bus = paper_runs
    cycles = app.cycle_count
    ids = [fid for fid, _ in bus.sent_by_ecu]
    for name in ("BrakePressureCmd", "AbsWheelSpeeds", "AbsVehicleState", "AbsWheelStatus", "EcuTiming", "EcuRxDiag"):
        every = round(dbc.cycle_time_s(name) / sc.run.control_period_s)
        assert ids.count(dbc.frame_id(name)) == len(range(periodic_schedule_4w(1e-3).get(name, (1, 0))[1],
                                                          cycles, every)), name
    states = [codec.frame_codec("AbsVehicleState").decode(can.Message(arbitration_id=f, data=d, is_extended_id=False))
              for f, d in bus.sent_by_ecu if f == dbc.frame_id("AbsVehicleState")]
    assert all(type(s) is codec.AbsVehicleState for s in states)
    # the broadcast reference speed is the ECU's estimate: near 40 m/s while rolling, falling once braking
    assert states[50].ref_speed_mps == pytest.approx(40.0, rel=0.02)
    assert states[-1].ref_speed_mps < states[50].ref_speed_mps - 5.0
    wheels = [codec.frame_codec("AbsWheelStatus").decode(can.Message(arbitration_id=f, data=d, is_extended_id=False))
              for f, d in bus.sent_by_ecu if f == dbc.frame_id("AbsWheelStatus")]
    assert [s.wheel_index for s in wheels[:8]] == [0, 1, 2, 3, 0, 1, 2, 3]


# ------------------------------------------------------------------------------------------ receive guards
class Feeder:
    """Frames for one app, period by period, with valid E2E."""

    def __init__(self):
        self.sc = short_paper_4w()
        self.app = make_app(self.sc)
        self.ctr = 0
        self.k = 0
        self.front = codec.frame_codec("WheelSpeedFront").encode
        self.rear = codec.frame_codec("WheelSpeedRear").encode
        self.inertial = codec.frame_codec("Inertial").encode

    def period(self, w=(110.0, 110.0, 110.0, 110.0), valid=(True, True, True, True), pedal=0.0,
               send=("front", "rear", "inertial"), accel=(0.0, 0.0, 0.0)):
        a = self.app
        if "front" in send:
            a.on_frame(self.front((w[0], w[1], pedal, valid[0], valid[1], True, self.ctr)))
        if "rear" in send:
            a.on_frame(self.rear((w[2], w[3], valid[2], valid[3], self.k, self.ctr)))
        if "inertial" in send and self.k % 10 == 0:
            a.on_frame(self.inertial((*accel, True, (self.k // 10) & 15)))
        self.ctr = (self.ctr + 1) & 15
        self.k += 1
        return a.cycle()


def state_of(out):
    sid = dbc.frame_id("AbsVehicleState")
    return [codec.decode(m) for m in out if m.arbitration_id == sid]


def test_an_invalid_wheel_sensor_ends_in_its_fault_and_the_degraded_mode_on_the_bus():
    f = Feeder()
    for _ in range(300):
        f.period()
    assert f.app.wheel_valid == [True] * 4 and not any(f.app.abs4.sensor_fault)
    states = []
    for _ in range(100):
        states += state_of(f.period(valid=(True, True, False, True)))
    assert f.app.wheel_valid == [True, True, False, True]
    assert f.app.abs4.sensor_fault == [False, False, True, False]
    last = states[-1]
    assert last.sensor_fault == codec.WheelFlag.RL and last.abs_warning_lamp
    assert last.degraded_mode == codec.DegradedMode.REDUCED_ABS
    assert f.app.sensor_invalid == 100
    assert ("wheel_sensor_rl", True) in f.app.dtc_states()


def test_lost_rear_frames_make_only_the_rear_wheels_invalid():
    f = Feeder()
    for _ in range(50):
        f.period()
    f.period(send=("front", "inertial"))
    assert f.app.wheel_valid == [True, True, False, False]
    assert f.app.wheel_speed_radps[2] == pytest.approx(110.0)  # held


def test_bad_crc_and_implausible_jump_are_counted_rejects_and_the_wheel_invalid():
    f = Feeder()
    for _ in range(20):
        f.period()
    good = f.front((110.0, 110.0, 0.0, True, True, True, f.ctr))
    bad = can.Message(arbitration_id=good.arbitration_id, data=bytes([good.data[0] ^ 1]) + bytes(good.data[1:]),
                      is_extended_id=False)
    f.app.on_frame(bad)
    f.app.on_frame(f.rear((110.0, 110.0, True, True, f.k, f.ctr)))
    f.ctr, f.k = (f.ctr + 1) & 15, f.k + 1
    f.app.cycle()
    assert f.app.receiver.reject_counts[R.BAD_CRC] == 1
    assert f.app.wheel_valid == [False, False, True, True]
    f.period(w=(110.0, 200.0, 110.0, 110.0))  # FR jumps 90 rad/s in one period: no wheel can
    assert f.app.receiver.implausible == 1 and f.app.wheel_valid[:2] == [False, False]
    # Two front frames in a row lost to the checks: the next genuine one is beyond max delta of the last accepted,
    # rejected as skipped, and the check follows the sequence again after resync_frames frames (ecu.rx_guard).
    back = None
    for i in range(1, 10):
        f.period()
        if f.app.wheel_valid == [True] * 4:
            back = i
            break
    assert back == SafetyConfig().resync_frames
    assert f.app.receiver.reject_counts[R.COUNTER_SKIPPED] >= 1


def test_wheel_frames_whose_values_are_refused_count_towards_the_sensor_timeout_not_the_frames():
    """WheelSpeedFront frames that come with a speed beyond the DBC's range: each a counted reject, and the front
    sensors lost after their timeout (latched, their DTCs), not the frame (the frame came; its sensor's values
    did not make a sample)."""
    f = Feeder()
    for _ in range(50):
        f.period()
    cfg = dbc.message("WheelSpeedFront")
    before = f.app.receiver.reject_counts[R.OUT_OF_RANGE]
    n = load_four_channel_config({}).sensor_timeout_cycles + 5
    for _ in range(n):
        raw = bytearray(cfg.encode({"CRC": 0, "AliveCounter": f.ctr, "WheelValidFL": 1, "WheelValidFR": 1,
                                    "PressureValid": 1, "WheelSpeedFL_radps": 110.0, "WheelSpeedFR_radps": 110.0,
                                    "MasterCylPressure_bar": 0.0}))
        raw[2:4] = (65_000).to_bytes(2, "little")  # 325 rad/s > the DBC's 300
        f.app.on_frame(can.Message(arbitration_id=cfg.frame_id, data=e2e.protect(e2e.config("WheelSpeedFront"), raw),
                                   is_extended_id=False))
        f.period(send=("rear", "inertial"))
    assert f.app.receiver.reject_counts[R.OUT_OF_RANGE] - before == n
    assert f.app.abs4.sensor_fault[:2] == [True, True] and not any(f.app.abs4.comm_lost)
    states = dict(f.app.dtc_states())
    assert states["wheel_sensor_fl"] and states["wheel_sensor_fr"] and not states["wheel_frame_front"]


def test_an_out_of_range_inertial_frame_is_a_counted_reject_and_the_inertial_fault_follows():
    f = Feeder()
    for _ in range(100):
        f.period()
    assert f.app.inertial_valid and not f.app.abs4.inertial_fault
    cfg = dbc.message("Inertial")
    before = f.app.receiver.reject_counts[R.OUT_OF_RANGE]
    for _ in range(200):
        if f.k % 10 == 0:
            raw = bytearray(cfg.encode({"CRC": 0, "AliveCounter": (f.k // 10) & 15, "InertialStatus": 1,
                                        "AccelX_mps2": 0.0, "AccelY_mps2": 0.0, "YawRate_radps": 0.0}))
            raw[2:4] = (25_000).to_bytes(2, "little")  # 25 m/s^2 > the DBC's 20
            f.app.on_frame(can.Message(arbitration_id=cfg.frame_id, data=e2e.protect(e2e.config("Inertial"), raw),
                                       is_extended_id=False))
        f.period(send=("front", "rear"))
    assert f.app.receiver.reject_counts[R.OUT_OF_RANGE] - before == 20
    assert not f.app.inertial_valid and f.app.abs4.inertial_fault
    assert ("inertial_sensor", True) in f.app.dtc_states()
    st = [s for _ in range(10) for s in state_of(f.period(send=("front", "rear")))]
    assert st and st[-1].inertial_fault and not st[-1].inertial_valid


def test_no_wheel_frames_at_all_is_fail_safe_pass_through():
    f = Feeder()
    for _ in range(50):
        f.period()
    cmd_id = dbc.frame_id("BrakePressureCmd")
    outs = [f.period(send=()) for _ in range(SafetyConfig().sensor_timeout_cycles + 2)]
    last = [codec.decode(m) for m in outs[-1] if m.arbitration_id == cmd_id][0]
    assert last.ecu_mode == codec.EcuMode.FAIL_SAFE and not last.pressure_cmd_valid
    first = [codec.decode(m) for m in outs[0] if m.arbitration_id == cmd_id][0]
    assert first.pressure_cmd_valid


def test_a_vehicle_stall_is_fail_safe_while_it_lasts_and_latches_no_sensor_fault():
    """No wheel-speed frame for 30 cycles (a stalled vehicle), then its frames again, their alive counter jumped
    (the receive check refuses them until it follows the new sequence): fail-safe and both frame DTCs while the
    frames are away, no sensor's fault latched, and the command valid in normal mode once the supervision's
    recovery has passed."""
    f = Feeder()
    for _ in range(50):
        f.period()
    cmd_id = dbc.frame_id("BrakePressureCmd")
    for _ in range(30):
        out = f.period(send=("inertial",))
    cmd = [codec.decode(m) for m in out if m.arbitration_id == cmd_id][0]
    assert cmd.ecu_mode == codec.EcuMode.FAIL_SAFE and not cmd.pressure_cmd_valid
    assert f.app.abs4.comm_lost == [True] * 4 and not any(f.app.abs4.sensor_fault)
    assert dict(f.app.dtc_states())["wheel_frame_front"] and dict(f.app.dtc_states())["wheel_frame_rear"]
    for _ in range(SafetyConfig().resync_frames + SafetyConfig().recovery_cycles + 1):
        out = f.period()
    cmd = [codec.decode(m) for m in out if m.arbitration_id == cmd_id][0]
    assert cmd.pressure_cmd_valid and cmd.ecu_mode != codec.EcuMode.FAIL_SAFE
    assert f.app.abs4.degraded == 0 and not any(f.app.abs4.comm_lost) and not any(f.app.abs4.sensor_fault)
    assert not any(failed for _, failed in f.app.dtc_states())


def test_power_up_without_sensor_frames_latches_no_fault():
    f = Feeder()
    cmd_id = dbc.frame_id("BrakePressureCmd")
    for _ in range(200):  # the ECU cycles before the vehicle speaks (real time: both start at once)
        out = f.period(send=())
    first = [codec.decode(m) for m in out if m.arbitration_id == cmd_id][0]
    assert not first.pressure_cmd_valid and first.ecu_mode == codec.EcuMode.PASSIVE
    for _ in range(50):
        out = f.period()
    assert not any(f.app.abs4.sensor_fault) and not f.app.abs4.inertial_fault
    cmd = [codec.decode(m) for m in out if m.arbitration_id == cmd_id][0]
    assert cmd.pressure_cmd_valid and cmd.ecu_mode != codec.EcuMode.FAIL_SAFE
