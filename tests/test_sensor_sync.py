"""The ECU cycle synchronised to the sensor (ecu.rt.sensor_sync): phase lock, frame release, own deadline.

Fake clock first (deterministic, no real time passes), then the ECU's real-time loop against a sensor thread on
a real unixdgram bus (behaviour only: every frame answered by its own command, none twice; no speed asserted).
"""

from __future__ import annotations

import sys
import threading
import time
import uuid

import numpy as np
import pytest

from ecu.rt.sensor_sync import PHASE_NONE, SensorSyncedLoop, SyncConfig
from ecu.typed_config import ConfigError, from_mapping

P = 1_000_000  # 1 kHz, ns


class FakeSensorBus:
    """A fake clock and a sensor that sends frame j at ``first + j * P`` (minus ``lost``); ``wait_fn`` blocks on it."""

    def __init__(self, first_ns: int, lost=(), jitter_ns=None, exec_ns: int = 50_000):
        self.now = 10_000_000_000
        self.first = self.now + first_ns
        self.lost = set(lost)
        self.jitter = jitter_ns or (lambda j: 0)
        self.exec_ns = exec_ns
        self.next = 0  # next frame index not yet received
        self.taken: list[tuple[int, int]] = []  # (cycle k, frame j) per released cycle
        self.releases: list[tuple[int, int]] = []  # (k, release_ns)

    def clock(self) -> int:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += round(s * 1e9)

    def _frame_time(self, j: int) -> int:
        return self.first + j * P + self.jitter(j)

    def wait(self, deadline_ns: int) -> int:
        while self.next in self.lost:
            self.next += 1
        t = self._frame_time(self.next)
        if t <= max(deadline_ns, self.now):
            self.now = max(self.now, t)
            self.pending = self.next
            self.next += 1
            return t
        self.pending = None
        self.now = max(self.now, deadline_ns)
        return -1

    def cycle(self, k: int, release_ns: int) -> bool:
        self.releases.append((k, release_ns))
        if self.pending is not None:
            self.taken.append((k, self.pending))
        self.now += self.exec_ns
        return True


def run_fake(bus: FakeSensorBus, n: int, cfg: SyncConfig | None = None):
    loop = SensorSyncedLoop(P / 1e9, n, cfg, clock_ns=bus.clock, sleep_fn=bus.sleep)
    return loop.run(bus.wait, bus.cycle, t0_ns=bus.now + P)


@pytest.mark.parametrize("phase", [0.45, -0.45, 0.2, 0.6, 0.9, -1.1])  # -1.1: waited in the socket from before
def test_phase_lock_converges_with_bounded_correction_and_every_frame_gets_its_own_cycle(phase):
    bus = FakeSensorBus(first_ns=P + round(phase * P))  # the sensor's schedule at an arbitrary phase to ours
    rec = run_fake(bus, 400)
    ph = rec.phase_ns
    measured = ph[ph != PHASE_NONE]
    assert np.all(np.abs(measured[-100:]) <= 1_000), "locked: the frame arrives where the schedule expects it"
    # acquired on the first frame: from the second released cycle on, each frame comes where the schedule expects it
    assert np.all(np.abs(measured[1:]) <= 1_000), measured[:5]
    # bounded correction: the schedule moves at most max_correction_periods per cycle
    assert rec.sync["max_correction_applied_ns"] <= round(SyncConfig().max_correction_periods * P)
    frames = [j for _, j in bus.taken]
    assert frames == sorted(set(frames)), "no frame taken twice, none out of order"
    ks = [k for k, _ in bus.taken]
    assert len(ks) == len(set(ks)), "never two frames in one cycle (the older one would go unanswered)"
    assert frames == list(range(frames[0], frames[0] + len(frames))), "no frame skipped"
    assert rec.skipped_cycles == 0 and rec.overruns == 0


def test_frames_queued_before_the_loop_ran_are_taken_one_per_cycle_and_the_schedule_acquires_a_future_phase():
    """Five frames waited in the socket since before the loop started: the acquisition does not put the next
    window in the past (no skipped deadline, no burst), and each queued frame gets its own cycle, in order (the
    backlog then drains at the bounded correction's pace: the ECU never runs faster than its period)."""
    bus = FakeSensorBus(first_ns=-5 * P + 300_000)
    rec = run_fake(bus, 200)
    frames = [j for _, j in bus.taken]
    assert frames[:8] == list(range(8)) and frames == list(range(len(frames)))
    ks = [k for k, _ in bus.taken]
    assert len(ks) == len(set(ks))
    assert rec.skipped_cycles == 0 and rec.overruns == 0
    assert -5 * P < rec.sync["acquisition_ns"] <= 0  # its phase error (-5.7 P) taken whole periods later: a future deadline


def test_a_lost_frame_gives_an_on_time_cycle_at_the_ecus_own_deadline_and_the_lock_holds():
    cfg = SyncConfig()
    bus = FakeSensorBus(first_ns=P, lost={150, 151, 152})
    rec = run_fake(bus, 300, cfg)
    ph = rec.phase_ns
    timed_out = np.flatnonzero(ph == PHASE_NONE)
    assert len(timed_out) == 3, "one timed-out cycle per lost frame, no more"
    assert rec.sync["timed_out"] == 3 and rec.sync["released_by_frame"] == 297
    assert rec.sync["timed_out_in_stream"] == 3
    # the same stream 20 periods after the loop starts: those cycles at the own deadline are the start-up, not
    # frames the stream missed
    late = run_fake(FakeSensorBus(first_ns=20 * P, lost={150, 151, 152}), 300, cfg)
    assert late.sync["timed_out"] >= 3 + 19 and late.sync["timed_out_in_stream"] == 3
    releases = dict(bus.releases)
    for i in timed_out:
        k = int(rec.deadline_index[i])
        nominal = rec.t0_ns + k * P + 0  # locked from the start: offset 0
        assert releases[k] == nominal + round(cfg.deadline_periods * P), "released at its own deadline"
        assert rec.lateness_ns[i] == 0, "and on time"
    assert rec.cycles == 300 and rec.skipped_cycles == 0
    # the cycles after the gap are released by their own frames again
    after = [j for k, j in bus.taken if k > int(rec.deadline_index[timed_out[-1]])]
    assert after[:3] == [153, 154, 155]


def test_wake_jitter_within_the_window_never_puts_two_frames_in_one_cycle():
    rng = np.random.default_rng(7)
    jit = rng.integers(-200_000, 250_000, size=2000)  # +-0.2..0.25 P of arrival jitter (wake-ups on this VM)
    bus = FakeSensorBus(first_ns=P, jitter_ns=lambda j: int(jit[j]))
    run_fake(bus, 1500)
    ks = [k for k, _ in bus.taken]
    assert len(ks) == len(set(ks))
    frames = [j for _, j in bus.taken]
    assert frames == list(range(len(frames)))


def test_free_loop_is_the_comparison_two_free_loops_do_pair_frames_badly():
    """The cause this module removes, shown on the same fake sensor: a free-running grid whose wake-up lands
    next to the frame takes two frames in some cycles and none in others."""
    from ecu.rt.fixed_rate_loop import FixedRateLoop

    rng = np.random.default_rng(7)
    jit = rng.integers(-100_000, 100_000, size=2000)
    bus = FakeSensorBus(first_ns=P - 20_000, jitter_ns=lambda j: int(jit[j]))
    per_cycle = []

    def cycle(k, deadline):
        n = 0
        while bus._frame_time(bus.next) <= bus.now:
            bus.next += 1
            n += 1
        per_cycle.append(n)
        bus.now += 50_000
        return True

    FixedRateLoop(P / 1e9, 500, clock_ns=bus.clock, sleep_fn=bus.sleep).run(cycle, t0_ns=bus.now + P)
    assert max(per_cycle) >= 2 and min(per_cycle[5:]) == 0


def test_sync_config_is_typed_and_rejects_overlapping_windows():
    assert SyncConfig().mode == "sensor"
    with pytest.raises(ConfigError, match="deadline_periods"):
        from_mapping(SyncConfig, {"window_open_periods": 0.6, "deadline_periods": 0.5}, source="x.toml [schedule]")
    with pytest.raises(ConfigError, match="mode"):
        from_mapping(SyncConfig, {"mode": "tdma"}, source="x.toml [schedule]")
    with pytest.raises(ConfigError, match="gain"):
        from_mapping(SyncConfig, {"gain": 0.0}, source="x.toml [schedule]")


def test_ecu_cli_takes_the_schedule_from_the_config_file_and_the_flag(tmp_path):
    from ecu.__main__ import load_sync_config

    f = tmp_path / "ecu.toml"
    f.write_text("[schedule]\nmode = \"free\"\ngain = 0.25\n")
    assert load_sync_config(f).mode == "free" and load_sync_config(f).gain == 0.25
    assert load_sync_config(f, "sensor").mode == "sensor"
    assert load_sync_config(None).mode == "sensor"


def test_ecu_realtime_loop_answers_every_sensor_frame_on_a_real_bus():
    """The ECU's real-time loop (ecu.runtime.run_realtime, default schedule) against a sensor thread at 200 Hz on
    a unixdgram bus: each frame is answered by a BrakeCmd echoing it, no frame twice; then the sensor stops
    and the ECU keeps cycling on its own deadline into the fail-safe path."""
    from ecu.app import EcuApplication
    from ecu.comms import codec, dbc
    from ecu.comms.bus import open_bus
    from ecu.config import load_controller_config
    from ecu.runtime import run_realtime

    period = 0.005
    ch = f"b10-sync-{uuid.uuid4().hex[:8]}"
    cfg = load_controller_config({"period_s": period, "window_s": 0.05})
    app = EcuApplication(cfg, "acm")
    ecu_bus = open_bus(f"unixdgram:{ch}", can_filters=dbc.can_filters("WheelSpeed"))
    sensor = open_bus(f"unixdgram:{ch}", can_filters=dbc.can_filters("BrakeCmd"))
    n_frames = 120
    echoes: list[int] = []
    stop_ecu = threading.Event()

    def sensor_thread():
        t0 = time.monotonic() + 0.1
        for j in range(n_frames):
            target = t0 + j * period + 0.0013  # an arbitrary phase against the ECU's first schedule
            time.sleep(max(0.0, target - time.monotonic()))
            sensor.send(codec.encode_wheel_speed(100.0, 35.0, 0.0, True, j & 0x0F))
            while (m := sensor.recv(0.0)) is not None:
                res = codec.decode_brake_cmd(m)
                if isinstance(res, codec.BrakeCmd) and res.sensor_echo_valid:
                    echoes.append(res.sensor_counter_echo)
        end = time.monotonic() + 0.2  # the last answers, then let the ECU run 20 cycles without a sensor
        while time.monotonic() < end:
            m = sensor.recv(0.01)
            if m is not None:
                res = codec.decode_brake_cmd(m)
                if isinstance(res, codec.BrakeCmd) and res.sensor_echo_valid:
                    echoes.append(res.sensor_counter_echo)
        stop_ecu.set()

    th = threading.Thread(target=sensor_thread, daemon=True)
    try:
        th.start()
        outcome = run_realtime(app, ecu_bus, duration_s=10.0, stop=stop_ecu.is_set)
        th.join(5)
    finally:
        ecu_bus.shutdown()
        sensor.shutdown()
    rec = outcome.record
    assert outcome.reason == "stopped" and rec.sync["mode"] == "sensor"
    # Every frame's answer: the echoes change once per frame (a repeat is a cycle without a new frame).
    changes = [e for i, e in enumerate(echoes) if i == 0 or e != echoes[i - 1]]
    assert len(changes) >= n_frames - 3, f"answered {len(changes)} of {n_frames} frames"
    assert rec.sync["released_by_frame"] >= n_frames - 3
    assert rec.sync["timed_out"] >= 10, "no sensor: the ECU still cycles, released by its own deadline"
    assert app.supervisor.entered >= 1, "and fails safe by its rule"


def scripted_loop(ks, after=None):
    """A stand-in for FixedRateLoop that runs the cycle at the slots ``ks`` (a stall skips the ones left out),
    calling ``after(k)`` after each."""

    class ScriptedLoop:
        def __init__(self, period_s, n, mode="sleep"):
            pass

        def run(self, cycle, t0_ns=None):
            for k in ks:
                if not cycle(k, 0):
                    break
                if after is not None:
                    after(k)

    return ScriptedLoop


def test_vehicle_holds_its_command_through_its_own_stall_counts_it_and_still_falls_back_when_the_ecu_is_silent(
        monkeypatch, repo):
    """A stall of the vehicle's process (deadlines skipped) is integrated on the command in force without ageing
    it (the vehicle was not there to receive one) and counted; a command missing while the vehicle runs still
    falls back after command_timeout_s."""
    import plant_hil.nodes.vehicle_node as vn
    import plant_hil.nodes.vehicle_runtime as vr
    from ecu.comms import codec
    from ecu.core.controller import EcuMode
    from plant_hil.vehicle.scenario import load_scenario

    class FakeBus:
        def send(self, msg):
            pass

        def recv(self, timeout=None):
            return None

    pre = 50  # the default 50 ms pre-roll at 1 ms
    ks = list(range(pre + 1)) + [pre + 8] + list(range(pre + 9, pre + 20))  # a stall skipping 7 deadlines
    seen = {}

    monkeypatch.setattr(vr, "FixedRateLoop", scripted_loop(ks, lambda k: seen.__setitem__(k, node.stats.fallback_periods)))
    node = vn.VehicleNode(load_scenario("paper"), FakeBus(), command_timeout_s=0.005)
    node.cmd = codec.decode_brake_cmd(codec.encode_brake_cmd(500.0, True, int(EcuMode.ACTIVE), 0, 0, True))
    node.cmd_time_s = 0.0
    vr.run_realtime(node, lambda: False)
    st = node.stats
    assert (st.stalls, st.longest_stall_periods, st.caught_up_periods, st.held_command_periods) == (1, 7, 7, 7)
    assert seen[pre + 8] == 0, "the stall's periods ran on the held command, no fallback"
    assert seen[pre + 19] > 0, "no command while the vehicle ran: conventional braking after the timeout"


def test_the_vehicles_alive_counter_counts_the_slots_a_stall_skipped_also_before_braking(monkeypatch):
    """The WheelSpeed alive counter counts slots: a stall that skips deadlines in the pre-roll (cruising) or
    after braking started advances it by the slots skipped, so a receiver tells each frame's slot from it (the
    real-time rig's slot estimate, plant_hil.testing.rt_timing.SensorSlots, relies on it)."""
    import plant_hil.nodes.vehicle_node as vn
    import plant_hil.nodes.vehicle_runtime as vr
    from ecu.comms import codec
    from plant_hil.vehicle.scenario import load_scenario

    sent = []

    class FakeBus:
        def send(self, msg):
            if msg.arbitration_id == codec.frame_codec("WheelSpeed").frame_id:
                sent.append(codec.decode_wheel_speed(msg).alive_counter)

        def recv(self, timeout=None):
            return None

    pre = 50
    ks = [0, 1, 2, 9, 10] + list(range(pre, pre + 2)) + [pre + 7, pre + 8]  # stalls of 6, 37 and 4 slots

    monkeypatch.setattr(vr, "FixedRateLoop", scripted_loop(ks))
    vr.run_realtime(vn.VehicleNode(load_scenario("paper"), FakeBus()), lambda: False)
    assert sent == [k & 0x0F for k in ks]


@pytest.mark.parametrize("four_wheel", [False, True])
def test_the_pre_rolls_rehearsal_brakes_a_spare_vehicle_and_leaves_the_run_as_it_was(monkeypatch, four_wheel):
    """The last pre-roll periods brake a spare vehicle of the same scenario (the braking path warm for the first
    real braking period): the spare moves, the run's vehicle does not, nothing more goes on the bus, and the
    braking periods after it are the same as a run without the rehearsal."""
    import plant_hil.nodes.vehicle_runtime as vr
    from plant_hil.nodes.vehicle4w_node import VehicleNode4W
    from plant_hil.nodes.vehicle_node import VehicleNode
    from plant_hil.vehicle.scenario import load_scenario
    from plant_hil.vehicle.scenario4w import load_scenario4w

    def run(periods: int):
        sent = []

        class FakeBus:
            def send(self, msg):
                sent.append((msg.arbitration_id, bytes(msg.data)))

            def recv(self, timeout=None):
                return None

        monkeypatch.setattr(vr, "REHEARSAL_PERIODS", periods)
        pre = 50
        monkeypatch.setattr(vr, "FixedRateLoop", scripted_loop(list(range(pre + 30))))
        node = (VehicleNode4W(load_scenario4w("paper_4w"), FakeBus()) if four_wheel
                else VehicleNode(load_scenario("paper"), FakeBus()))
        vr.run_realtime(node, lambda: False)
        return node, sent

    node, sent = run(20)
    plain, plain_sent = run(0)
    assert node._spare is not None and node._spare.k == 20, "the spare braked once in each of the last 20 periods"
    assert plain._spare.k == 0
    assert sent == plain_sent and node.veh.k == plain.veh.k == 30
    assert node.veh.time_s == plain.veh.time_s


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timer slack is Linux's prctl")
def test_the_synchronised_loop_waits_with_the_least_timer_slack_and_restores_the_threads():
    """Its sleeps and its bus waits (poll timeouts) wake at the kernel's latency, not 50 us after it."""
    from ecu.rt.timer_slack import LOOP_TIMER_SLACK_NS, set_timer_slack

    def slack() -> int:
        with open("/proc/self/timerslack_ns") as f:  # the main thread's, which runs the test
            return int(f.read())

    before = set_timer_slack(41_000)
    bus = FakeSensorBus(first_ns=P // 2)
    seen = []
    cycle = bus.cycle

    def watched(k, release_ns):
        seen.append(slack())
        return cycle(k, release_ns)
    bus.cycle = watched
    rec = run_fake(bus, 5)
    assert seen == [LOOP_TIMER_SLACK_NS] * 5 and rec.timer_slack_ns == LOOP_TIMER_SLACK_NS
    assert slack() == 41_000
    set_timer_slack(before if before is not None else 50_000)
