"""Timing faults on the sensor and command paths (plant_hil.nodes.link_faults) and the vehicle node that applies them."""

from __future__ import annotations

import statistics
import subprocess
import sys
import threading
import uuid

import numpy as np
import pytest

from ecu.comms import codec, dbc
from ecu.comms.bus import open_bus
from ecu.typed_config import ConfigError
from plant_hil import data
from plant_hil.nodes.link_faults import (
    FaultyLink,
    LinkFaults,
    LinkFaultsConfig,
    PathFault,
    PathFaultConfig,
    delay_periods,
    link_faults_from_mapping,
    load_link_faults,
)
from plant_hil.nodes.vehicle_node import VehicleNode
from plant_hil.nodes.vehicle_runtime import run_lockstep
from plant_hil.vehicle.scenario import scenario_from_mapping

MS = 1_000_000  # ns
P = MS  # 1 ms period, ns


# ------------------------------------------------------------------------------------------ configuration
def test_defaults_are_a_perfect_link_and_toml_loads(tmp_path):
    assert LinkFaultsConfig().is_identity and PathFaultConfig().is_identity
    f = tmp_path / "faults.toml"
    f.write_text('[sensor_path]\ndelay_ms = 1.5\njitter = "normal"\njitter_ms = 0.2\nseed = 4\n'
                 '[command_path]\ndrop_probability = 0.1\n')
    cfg = load_link_faults(f)
    assert cfg.sensor_path == PathFaultConfig(delay_ms=1.5, jitter="normal", jitter_ms=0.2, seed=4)
    assert cfg.command_path.drop_probability == 0.1 and not cfg.command_path.is_identity
    assert cfg.source == str(f)


@pytest.mark.parametrize("table, field, needle", [
    ({"sensor_path": {"delay_ms": -1}}, "sensor_path.delay_ms", ">= 0"),
    ({"command_path": {"jitter": "pareto"}}, "command_path.jitter", "uniform"),
    ({"command_path": {"jitter_ms": 1.0}}, "command_path.jitter_ms", "name a distribution"),
    ({"command_path": {"drop_probability": 1.5}}, "command_path.drop_probability", "<= 1"),
    ({"command_path": {"delay": 1.0}}, "command_path.delay", "unknown key"),
    ({"sensor": {}}, "sensor", "[sensor_path]"),
])
def test_errors_name_file_field_and_expectation(table, field, needle):
    with pytest.raises(ConfigError) as info:
        link_faults_from_mapping(table, source="faults.toml")
    msg = str(info.value)
    assert "faults.toml" in msg and f"'{field}'" in msg and needle in msg, msg


def test_bad_file_makes_the_vehicle_process_exit_2(tmp_path, repo):
    bad = tmp_path / "bad.toml"
    bad.write_text("[command_path]\ndelay_ms = 'two'\n")
    proc = subprocess.run([sys.executable, "-m", "plant_hil", str(data.folder("scenario") / "dry.toml"), "--bus",
                           "virtual:x", "--link-faults", str(bad)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "bad.toml" in proc.stderr and "command_path.delay_ms" in proc.stderr


# ------------------------------------------------------------------------------------------ the model
@pytest.mark.parametrize("ns, periods", [(0, 0), (499_999, 0), (500_000, 1), (1_400_000, 1), (2_500_000, 3),
                                         (10 * MS, 10)])
def test_delay_rounds_to_nearest_period_halves_up(ns, periods):
    assert delay_periods(ns, P) == periods


@pytest.mark.parametrize("delay_ms", [0.0, 1.0, 2.4, 2.5, 5.0, 10.0])
def test_lockstep_fixed_delay_is_exactly_round_d_over_period(delay_ms):
    path = PathFault(PathFaultConfig(delay_ms=delay_ms), quantum_ns=P)
    expected = delay_periods(round(delay_ms * MS), P)
    out_at = {}
    for k in range(40):
        path.push(k, k * P)
        for item, release, d in path.pop_ready(k * P):
            out_at[item] = k
            assert d == expected * P and release == (item + expected) * P
    assert all(out_at[i] - i == expected for i in out_at)
    assert len(out_at) == 40 - expected and path.delivered == len(out_at)


def test_real_time_delay_is_kept_to_the_ns():
    path = PathFault(PathFaultConfig(delay_ms=1.2345678))
    assert path.push("x", 10) == 1_234_568
    assert list(path.pop_ready(10 + 1_234_567)) == []
    assert list(path.pop_ready(10 + 1_234_568)) == [("x", 10 + 1_234_568, 1_234_568)]


def _draws(cfg, n=4000, quantum_ns=None):
    path = PathFault(cfg, quantum_ns=quantum_ns)
    return [path.draw_delay_ns() for _ in range(n)]


def test_same_seed_same_fates_other_seed_other_fates():
    cfg = PathFaultConfig(delay_ms=2.0, jitter="normal", jitter_ms=0.5, drop_probability=0.1, seed=11)
    a, b = _draws(cfg), _draws(cfg)
    assert a == b
    c = _draws(PathFaultConfig(delay_ms=2.0, jitter="normal", jitter_ms=0.5, drop_probability=0.1, seed=12))
    assert a != c
    # The jitter distribution does not change which frames are dropped (two draws per frame, always).
    d = _draws(PathFaultConfig(delay_ms=2.0, jitter="exponential", jitter_ms=0.5, drop_probability=0.1, seed=11))
    assert [x is None for x in a] == [x is None for x in d]


@pytest.mark.parametrize("start_ns", [0, 5 * MS, 123_456_789])
def test_an_outage_drops_exactly_its_window_and_leaves_the_other_frames_fates(start_ns):
    """From the path's first frame on: every frame pushed in [start, start + length) is dropped, whatever the clock's
    origin; the frames before and after it keep the fates (drops, delays) of the same seed without the outage."""
    jitter = dict(delay_ms=1.0, jitter="uniform", jitter_ms=0.4, drop_probability=0.2, seed=9)
    plain = PathFault(PathFaultConfig(**jitter), quantum_ns=P)
    cut = PathFault(PathFaultConfig(**jitter, outage_start_s=0.1, outage_s=0.03), quantum_ns=P)
    assert not cut.config.is_identity and PathFaultConfig(outage_start_s=1.0).is_identity
    for k in range(300):
        now = start_ns + k * P
        d_plain, d_cut = plain.push(k, now), cut.push(k, now)
        if 100 <= k < 130:
            assert d_cut is None, k
        else:
            assert d_cut == d_plain, k
    assert cut.dropped - plain.dropped == sum(1 for k in range(100, 130) if _fate(plain, k) is not None)


def test_the_outage_counts_from_the_vehicles_time_0_when_the_clock_is_started():
    """A real-time run pushes frames in its pre-roll, before the vehicle's time 0: start_clock sets the origin, so
    the window lies where the file says in vehicle time, not a pre-roll earlier."""
    path = PathFault(PathFaultConfig(outage_start_s=0.01, outage_s=0.005))
    t0 = 7 * MS
    lost = []
    for k in range(-5, 30):  # five pre-roll frames, then the vehicle's periods
        if k == 0:
            path.start_clock(t0)
        if path.push(k, t0 + k * MS) is None:
            lost.append(k)
    assert lost == [10, 11, 12, 13, 14]


def _fate(path: PathFault, k: int) -> int | None:
    """The k-th pushed frame's drawn delay (None: dropped), replayed from the path's seed."""
    replay = PathFault(path.config, quantum_ns=path.quantum_ns)
    for _ in range(k):
        replay.draw_delay_ns()
    return replay.draw_delay_ns()


def test_outage_fields_are_checked():
    with pytest.raises(ConfigError, match="outage_s"):
        link_faults_from_mapping({"sensor_path": {"outage_s": -1.0}}, source="t.toml")
    with pytest.raises(ConfigError, match="outage_start_s"):
        link_faults_from_mapping({"sensor_path": {"outage_start_s": -0.5, "outage_s": 0.1}}, source="t.toml")


@pytest.mark.parametrize("p", [0.0, 0.05, 0.3, 1.0])
def test_drop_rate(p):
    fates = _draws(PathFaultConfig(drop_probability=p, seed=3), n=8000)
    dropped = sum(f is None for f in fates)
    sigma = (8000 * p * (1 - p)) ** 0.5
    assert abs(dropped - 8000 * p) <= 5 * sigma + 1e-9, (p, dropped)


def test_jitter_distributions_have_their_moments():
    base_ms, j_ms = 3.0, 0.4
    uni = [d / MS for d in _draws(PathFaultConfig(delay_ms=base_ms, jitter="uniform", jitter_ms=j_ms, seed=1))]
    assert min(uni) >= base_ms - j_ms - 1e-6 and max(uni) <= base_ms + j_ms + 1e-6
    assert statistics.mean(uni) == pytest.approx(base_ms, abs=0.03)
    assert statistics.pstdev(uni) == pytest.approx(j_ms / 3 ** 0.5, rel=0.05)
    nor = [d / MS for d in _draws(PathFaultConfig(delay_ms=base_ms, jitter="normal", jitter_ms=j_ms, seed=2))]
    assert statistics.mean(nor) == pytest.approx(base_ms, abs=0.03)
    assert statistics.pstdev(nor) == pytest.approx(j_ms, rel=0.05)
    exp = [d / MS for d in _draws(PathFaultConfig(delay_ms=base_ms, jitter="exponential", jitter_ms=j_ms, seed=3))]
    assert min(exp) >= base_ms - 1e-6
    assert statistics.mean(exp) - base_ms == pytest.approx(j_ms, rel=0.06)
    # Never negative: a large jitter around a small delay is clamped at 0.
    wide = _draws(PathFaultConfig(delay_ms=0.1, jitter="normal", jitter_ms=5.0, seed=4))
    assert min(wide) == 0


def test_fifo_keeps_order_reorder_lets_frames_overtake():
    cfg = dict(delay_ms=2.0, jitter="uniform", jitter_ms=1.9, seed=5)
    for reorder in (False, True):
        path = PathFault(PathFaultConfig(reorder=reorder, **cfg), quantum_ns=None)
        got = []
        for k in range(300):
            path.push(k, k * P)
            got += [item for item, _, _ in path.pop_ready(k * P)]
        got += [item for item, _, _ in path.pop_ready(10**12)]
        assert sorted(got) == list(range(300))
        assert (got == list(range(300))) is (not reorder)


def test_identity_paths_are_not_built():
    lf = LinkFaults(link_faults_from_mapping({"command_path": {"delay_ms": 1.0}}), quantum_ns=P)
    assert lf.sensor is None and isinstance(lf.command, PathFault)


def test_offline_link_delays_commands_by_whole_calls():
    cfg = link_faults_from_mapping({"command_path": {"delay_ms": 3.0}})
    link = FaultyLink(cfg, 1e-3, fallback_torque_nm=1234.5, inner=None)
    out = [link.to_plant(float(k)) for k in range(10)]
    assert out[:3] == [1234.5] * 3 and out[3:] == [float(k) for k in range(7)]
    sensor = FaultyLink(link_faults_from_mapping({"sensor_path": {"delay_ms": 2.0}}), 1e-3, inner=None)
    seen = [sensor.to_ecu(float(k), 1.0, 2.0)[0] for k in range(6)]
    assert seen == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]  # held first sample until the pipe delivers, then k - 2


# ------------------------------------------------------------------------------------------ the vehicle node
def _short_scenario(max_time_s=0.12):
    return scenario_from_mapping({"name": "short", "run": {"max_time_s": max_time_s}}, source="test")


class FakeEcu:
    """Answers every WheelSpeed frame at once with a BrakeCmd naming it: torque = 100 * counter + 50 N m."""

    def __init__(self, bus):
        self.bus = bus
        self.stop = threading.Event()
        self.answered = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        # The lockstep protocol of ecu.runtime.run_lockstep: one answer per LockstepTick, from the newest sample.
        tx, last, tick_id = 0, None, dbc.frame_id("LockstepTick")
        while not self.stop.is_set():
            msg = self.bus.recv(0.01)
            if msg is None:
                continue
            if msg.arbitration_id != tick_id:
                ws = codec.decode_wheel_speed(msg)
                if not isinstance(ws, codec.RejectReason):
                    last = ws
                continue
            if last is None:  # nothing received yet (a delayed sensor path): an answer naming no frame
                self.bus.send(codec.encode_brake_cmd(0.0, False, codec.EcuMode.PASSIVE, tx))
            else:
                self.bus.send(codec.encode_brake_cmd(100.0 * last.alive_counter + 50.0, True, codec.EcuMode.ACTIVE,
                                                     tx, last.alive_counter, True))
                self.answered += 1
            tx += 1


def _lockstep_with_faults(mapping, max_time_s=0.12):
    chan = f"lf-{uuid.uuid4().hex[:8]}"
    ecu_bus = open_bus(f"virtual:{chan}", can_filters=dbc.can_filters("WheelSpeed", "LockstepTick"))
    plant_bus = open_bus(f"virtual:{chan}", can_filters=dbc.can_filters("BrakeCmd"))
    ecu = FakeEcu(ecu_bus)
    node = VehicleNode(_short_scenario(max_time_s), plant_bus,
                       link_faults=link_faults_from_mapping(mapping) if mapping is not None else None)
    try:
        outcome = run_lockstep(node, lambda: False)
    finally:
        ecu.stop.set()
        ecu.thread.join(5)
        ecu_bus.shutdown()
        plant_bus.shutdown()
    return node, outcome, ecu


@pytest.mark.parametrize("sensor_ms, command_ms", [(0, 0), (3, 0), (0, 2), (2, 5)])
def test_lockstep_injected_delays_delay_frames_exactly(sensor_ms, command_ms):
    mapping = {"sensor_path": {"delay_ms": float(sensor_ms)}, "command_path": {"delay_ms": float(command_ms)}}
    node, outcome, _ = _lockstep_with_faults(mapping)
    assert outcome == "finished"
    n = sensor_ms + command_ms  # periods at 1 ms
    lat = node.latency_arrays()
    answered = lat["k_applied"] >= 0
    assert answered.sum() == node.stats.produced_wheel - n  # the last n frames' answers are still in flight
    assert np.all(lat["k_applied"][answered] - lat["k_produced"][answered] == n)
    # What the vehicle applied at period k is the command computed from the frame of period k - n ...
    torque = node.veh.trace()["torque_cmd_rx_nm"]
    k = np.arange(len(torque))
    expect = 100.0 * ((k - n) % 16) + 50.0
    assert np.array_equal(torque[n:], expect[n:])
    # ... before the first command arrived (the command path's delay) it braked conventionally (fallback); then,
    # while the ECU had no sensor frame yet (the sensor path's delay), its passive answers gave the driver's demand.
    fb = node.veh.trace()["fallback_active"]
    assert np.all(fb[:command_ms] == 1.0) and np.all(fb[command_ms:] == 0.0)
    assert node.stats.fallback_periods == command_ms


def test_lockstep_sensor_drops_do_not_stall_and_are_counted():
    node, outcome, ecu = _lockstep_with_faults({"sensor_path": {"drop_probability": 0.2, "seed": 9}}, 0.3)
    assert outcome == "finished" and not node.lock_free_running
    stats = node.links.stats()["sensor_path"]
    assert stats["dropped"] > 20 and stats["pushed"] == node.stats.produced_wheel
    assert node.stats.sent_wheel == node.stats.produced_wheel - stats["dropped"] == node.stats.answers
    # The ECU still cycles once per period (LockstepTick): a dropped frame is an answer naming the previous one.
    assert ecu.answered == node.stats.produced_wheel and node.stats.echo_repeats == stats["dropped"]
    lat = node.latency_arrays()
    assert np.count_nonzero(lat["wire_ns"] < 0) == stats["dropped"]  # dropped frames never reached the bus


def test_command_drops_lead_to_fallback_after_the_timeout():
    node, outcome, _ = _lockstep_with_faults({"command_path": {"drop_probability": 1.0}}, 0.05)
    assert outcome == "finished"
    assert node.stats.commands_used == 0 and node.stats.fallback_periods == node.veh.k


def test_no_faults_means_no_link_objects_and_zero_period_answers():
    node, outcome, _ = _lockstep_with_faults(None)
    assert node.links is None and outcome == "finished"
    lat = node.latency_arrays()
    assert np.all(lat["k_applied"] == lat["k_produced"])


def test_echo_names_the_newest_matching_frame_on_the_wire_before_the_command():
    """After a stall the vehicle may have sent 16 more frames before it drains a command: the 4-bit echo must
    not be matched to a frame sent after the command was on the bus (that gave negative latencies)."""
    node = VehicleNode(_short_scenario(), bus=None)
    for i in range(40):  # frames 0..39 on the wire at 1000 * i ns; counter = i % 16
        node._wire_ns[i] = 1000 * i
        node._ctr_of_seq[i] = i % 16
    node._last_wired = 39
    assert node._resolve_echo(5, 37_000) == 37
    assert node._resolve_echo(5, 36_999) == 21
    assert node._resolve_echo(5, 4_999) == -1
    node._wire_ns[21] = -1  # dropped on the sensor path: never on the wire
    assert node._resolve_echo(5, 30_000) == 5


def test_echo_follows_the_counter_across_a_stall():
    """The counter counts sensor periods: after a catch-up it jumps, and the echo must still find its frame."""
    node = VehicleNode(_short_scenario(), bus=None)
    counters = [0, 1, 2, 3, 9, 10, 11]  # a stall integrated periods 4..8 without frames
    for i, c in enumerate(counters):
        node._wire_ns[i] = 1000 * i
        node._ctr_of_seq[i] = c
    node._last_wired = len(counters) - 1
    assert node._resolve_echo(9, 10_000) == 4
    assert node._resolve_echo(11, 10_000) == 6
    assert node._resolve_echo(5, 10_000) == -1  # no frame carried counter 5


@pytest.mark.parametrize("echo, arrival_ns, want", [(7, 39_000, 39), (7, 38_999, 23), (5, 37_000, 37),
                                                    (5, 4_999, -1), (2, 100_000, 34)])
def test_a_command_is_matched_to_the_frame_resolve_echo_names(echo, arrival_ns, want):
    """A command taken without link faults: the newest frame on the wire is checked first, and any other is
    found as ``_resolve_echo`` finds it (the same frame, or none)."""
    node = VehicleNode(_short_scenario(), bus=None)
    for i in range(40):  # frames 0..39 on the wire at 1000 * i ns; counter = i % 16
        node._wire_ns[i] = 1000 * i
        node._ctr_of_seq[i] = i % 16
    node._last_wired = 39
    assert node._resolve_echo(echo, arrival_ns) == want
    assert node._take(codec.encode_brake_cmd(100.0, True, 1, 0, echo, True), arrival_ns, None)
    applied = [i for i in range(40) if node._k_applied[i] != -1]
    assert applied == ([] if want < 0 else [want])
    assert (node.stats.answers, node.stats.echo_unmatched) == ((0, 1) if want < 0 else (1, 0))
