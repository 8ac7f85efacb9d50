"""Fault injection: fault-file validation, what each injected fault does to a receiver, 10^5 fuzzed frames into
the ECU (nothing escapes, nothing invalid reaches the controller), and the injector node on a real bus."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from crccheck.crc import Crc8Autosar
from fault_util import EXPECTED, drive, reject_counts
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu.app import EcuApplication
from ecu.comms import codec, dbc, e2e
from ecu.comms.codec import RejectReason as R
from ecu.config import ControllerConfig
from ecu.safety import SafetyConfig
from ecu.typed_config import ConfigError
from plant_hil import data
from plant_hil.faults import mutate
from plant_hil.faults.config import CORRUPT_KINDS, load_fault_plan, plan_from_mapping
from plant_hil.faults.injector import Injector

REPO = Path(__file__).resolve().parents[1]
FAULT_FILES = sorted((data.folder("faults")).glob("*.toml"))


# ------------------------------------------------------------------------------------- fault-file validation
def test_example_fault_files_load():
    assert len(FAULT_FILES) >= 5
    for f in FAULT_FILES:
        plan = load_fault_plan(f)
        assert plan.source == str(f)
        assert plan.injects or plan.events or plan.path_tables, f  # path faults alone count too


BAD_FILES = [
    ('clock = "gps"\n', "clock"),
    ('colour = "red"\n', "colour"),
    ('seed = "one"\n', "seed"),
    ('node_exit_timeout_s = -1.0\n', "node_exit_timeout_s"),
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\n', "corrupt[0].every_n"),  # no rate at all
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\nevery_n = 5\nprobability = 0.1\n',
     "corrupt[0].every_n"),
    ('[[corrupt]]\nframe = "EcuStatus"\nkind = "bad_crc"\nevery_n = 5\n', "corrupt[0].frame"),
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "melt"\nevery_n = 5\n', "corrupt[0].kind"),
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\nevery_n = 5\nbits = 3\n', "corrupt[0].bits"),
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "bit_flip"\nevery_n = 5\nbits = 0\n', "corrupt[0].bits"),
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "wrong_dlc"\nevery_n = 5\ndlc = 8\n', "corrupt[0].dlc"),
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\nprobability = 1.5\n', "corrupt[0].probability"),
    # a replay E2E profile 2 cannot detect: its counter lands 2 ahead, inside the max delta
    ('[[corrupt]]\nframe = "BrakeCmd"\nkind = "replay"\nevery_n = 5\nage_frames = 14\n', "corrupt[0].age_frames"),
    ('[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\nevery_n = 2\nstart_s = 3.0\nstop_s = 1.0\n',
     "corrupt[0].stop_s"),
    ('[[babble]]\nrate_hz = 100.0\n', "babble[0].frame"),  # neither frame nor id
    ('[[babble]]\nid = 4096\nrate_hz = 100.0\n', "babble[0].id"),
    ('[[babble]]\nid = 16\nrate_hz = 1e6\n', "babble[0].rate_hz"),
    ('[[babble]]\nid = 16\nrate_hz = nan\n', "babble[0].rate_hz"),
    ('[[babble]]\nid = 16\nrate_hz = 10.0\npayload = "lorem"\n', "babble[0].payload"),
    ('[[events]]\nat_s = 1.0\naction = "reboot"\n', "events[0].action"),
    ('[[events]]\nat_s = 1.0\naction = "restart_ecu"\n', "events[0].action"),  # nothing to restart
    ('[[events]]\nat_s = 1.0\naction = "kill_ecu"\n[[events]]\nat_s = 2.0\naction = "kill_ecu"\n',
     "events[1].action"),
    ('[[events]]\nat_s = 2.0\naction = "kill_ecu"\n[[events]]\nat_s = 1.0\naction = "restart_ecu"\n',
     "events[1].at_s"),
    ('[[events]]\nat_s = 1.0\naction = "stop_bus_server"\n[[events]]\nat_s = 2.0\naction = "kill_ecu"\n',
     "events[0].action"),
    ('[[events]]\nat_s = 1.0\naction = "kill_ecu"\nsignal = "TERM"\n', "events[0].signal"),
    ('[[events]]\nat_s = "soon"\naction = "kill_ecu"\n', "events[0].at_s"),
    ('events = 3\n', "events"),
    ('[sensor_path]\ndelay_ms = -2.0\n', "sensor_path.delay_ms"),
    ('[command_path]\nwobble = 1\n', "command_path.wobble"),
    ('source = "x"\n', "source"),
    ('clock = \n', "<syntax>"),
]


@pytest.mark.parametrize("text, field", BAD_FILES)
def test_bad_fault_files_name_the_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_fault_plan(f)
    assert err.value.field_path == field, str(err.value)
    assert str(f) in str(err.value)


@pytest.mark.parametrize("argv", [
    ["-m", "plant_hil.cli.main", "run", "paper", "--faults", "{bad}", "--out", "{out}"],
    ["-m", "plant_hil.faults.injector", "--bus", "virtual:nowhere", "--faults", "{bad}"],
    ["-m", "plant_hil.cli.main", "soak", "--minutes", "0.1", "--faults", "{bad}", "--out", "{out}"],
])
def test_bad_fault_file_exits_2_before_anything_starts(tmp_path, argv):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\nevery_n = 0\n')
    argv = [a.replace("{bad}", str(bad)).replace("{out}", str(tmp_path / "out")) for a in argv]
    proc = subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "every_n" in proc.stderr and str(bad) in proc.stderr
    assert not (tmp_path / "out" / "bus_server.log").exists()


def test_scenario_file_errors_exit_2_too(tmp_path):
    bad = tmp_path / "scenario.toml"
    bad.write_text((data.folder("scenario") / "paper.toml").read_text() + '\n[safety]\nsensor_timeout_cycles = "ten"\n')
    proc = subprocess.run([sys.executable, "-m", "ecu", "--config", str(bad), "--bus", "virtual:x"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "safety" in proc.stderr and "sensor_timeout_cycles" in proc.stderr


def test_combination_errors_exit_2(repo, tmp_path):
    from plant_hil.runs.runner import RunOptions, run

    f = tmp_path / "stop.toml"
    f.write_text('[[events]]\nat_s = 1.0\naction = "stop_bus_server"\n')
    with pytest.raises(ConfigError, match="only with --bus remote"):
        run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path / "o", bus="socketcan:vcan0",
                       faults=f, progress=False))
    with pytest.raises(ConfigError, match="multi-process bus"):
        run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path / "o", bus="virtual",
                       mode="lockstep", faults=f, progress=False))


# ------------------------------------------------------------------------------ what each fault does (exact)
def _genuine(frame: str, k: int) -> can.Message:
    if frame == "WheelSpeed":
        return codec.encode_wheel_speed(100.0 + 0.01 * k, 35.0, 1500.0, True, k & 0x0F)
    return codec.encode_brake_cmd(800.0 + k % 50, True, codec.EcuMode.ACTIVE, k & 0x0F)


def _drive(plan_table: dict, frame: str = "WheelSpeed", n: int = 2003):
    """Genuine stream + the injector's copies into one receiver (the sim clock on VehicleTruth)."""
    return drive(plan_table, frame, lambda k: _genuine(frame, k),
                 lambda k: codec.encode_plant_truth(k * 1e-3, 0.0, 0.9, 0.1, 100.0, False), n=n)




@pytest.mark.parametrize("frame", ["WheelSpeed", "BrakeCmd"])
@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_each_fault_kind_is_rejected_by_its_cause(kind, frame):
    extra, per_copy = EXPECTED[kind]
    rx, inj, accepted, genuine = _drive({"seed": 3, "corrupt": [{"frame": frame, "kind": kind, "every_n": 10,
                                                                  **extra}]}, frame)
    sent = inj.report()["sent"][0]["sent"]
    assert sent >= 190
    assert reject_counts(rx) == {cause: n * sent for cause, n in per_copy.items()}
    # Only genuine frames were ever accepted: no copy got through.
    assert set(accepted) <= genuine


def test_stuck_counter_copies_carry_only_genuine_content():
    rx, inj, accepted, genuine = _drive({"corrupt": [{"frame": "WheelSpeed", "kind": "stuck_counter",
                                                      "every_n": 3}]})
    c = reject_counts(rx)
    assert c.get("COUNTER_REPEATED", 0) + c.get("COUNTER_SKIPPED", 0) > 300
    # A stuck copy can pass the counter check (its value lands in the window by chance): its content is real.
    def content(d):
        return codec.decode_wheel_speed(can.Message(arbitration_id=WHEEL_ID, is_extended_id=False, data=d))[:3]

    assert {content(d) for d in accepted} <= {content(d) for d in genuine}


def test_windows_and_probability():
    rx, inj, _, _ = _drive({"seed": 5, "corrupt": [
        {"frame": "WheelSpeed", "kind": "bad_crc", "every_n": 1, "start_s": 0.5, "stop_s": 1.0},
        {"frame": "WheelSpeed", "kind": "wrong_dlc", "probability": 0.1}]})
    rep = inj.report()["sent"]
    assert rep[0]["sent"] == 500  # exactly the genuine frames inside [0.5, 1.0) s of simulated time
    assert 120 < rep[1]["sent"] < 280  # ~10 % of ~2000, seeded
    assert reject_counts(rx) == {"BAD_CRC": 500, "BAD_DLC": rep[1]["sent"]}
    assert sum(1 for k in range(2003) if 0.5 <= k * 1e-3 < 1.0) == 500


def test_same_seed_same_faults():
    table = {"seed": 9, "corrupt": [{"frame": "WheelSpeed", "kind": "bit_flip", "bits": 2, "probability": 0.2}]}
    a = _drive(table, n=500)
    b = _drive(table, n=500)
    assert a[1].report()["sent"] == b[1].report()["sent"] and reject_counts(a[0]) == reject_counts(b[0])


def test_babble_rate_and_bound():
    plan = plan_from_mapping({"clock": "wall", "babble": [{"id": 0x10, "rate_hz": 1000.0, "payload": "ones"}]},
                             source="<t>")
    inj = Injector(plan)
    assert inj.babble_due(0.0) == []  # wall clock unknown until the vehicle speaks
    inj.on_frame(codec.encode_wheel_speed(1, 1, 1, True, 0), 10.0)
    out = inj.babble_due(10.0) + inj.babble_due(10.0105)
    assert len(out) == 11 and all(m.arbitration_id == 0x10 and bytes(m.data) == b"\xff" * 8 for m in out)
    # after a long stall a single pass sends at most MAX_BURST frames (bounded work, no flood of catch-up)
    from plant_hil.faults.injector import MAX_BURST

    assert len(inj.babble_due(100.0)) == MAX_BURST


def test_mutations_use_the_dbc_and_cantools_crc():
    g = codec.encode_wheel_speed(120.0, 40.0, 2000.0, True, 7)
    cfg = e2e.config("WheelSpeed")
    oor = mutate.out_of_range("WheelSpeed", g)
    assert e2e.check(cfg, oor.data) and e2e.counter_of(oor.data) == 8
    assert codec.decode_wheel_speed(oor) is R.OUT_OF_RANGE
    flipped = mutate.bit_flip(g, random.Random(1), bits=1)
    assert sum(bin(a ^ b).count("1") for a, b in zip(flipped.data, g.data)) == 1
    assert set(CORRUPT_KINDS) == set(EXPECTED) | {"stuck_counter"}


# ------------------------------------------------------------------------ 10^5 fuzzed frames into the ECU
WHEEL = dbc.message("WheelSpeed")
WHEEL_ID = WHEEL.frame_id
DATA_IDS = e2e.config("WheelSpeed").data_ids
MAX_DELTA = e2e.config("WheelSpeed").max_delta_counter
SIG = {s.name: s for s in WHEEL.signals}
PHYS = ("WheelSpeed_radps", "VehicleSpeed_mps", "BrakeDemand_Nm")


def _phys(data: bytes, name: str) -> float:
    s = SIG[name]
    return ((int.from_bytes(data, "little") >> s.start) & ((1 << s.length) - 1)) * s.scale + s.offset


SAFETY = SafetyConfig()


class Oracle:
    """An independent reading of the ECU's receive rules (crccheck's CRC directly, bit arithmetic from the DBC;
    the order and state rules of ecu.rx_guard: range before counter, a rejected frame moves nothing, a new
    counter sequence is followed after resync_frames frames in sequence, plausibility against the last
    accepted frame)."""

    def __init__(self):
        self.last = None
        self.chain_last = None
        self.chain_len = 0
        self.prev = None

    def verdict(self, m) -> R | tuple:
        if not isinstance(m, can.Message):
            return R.DECODE_ERROR
        if m.arbitration_id != WHEEL_ID or m.is_extended_id:
            return R.UNKNOWN_ID
        if m.is_remote_frame or m.is_error_frame:
            return R.DECODE_ERROR
        data = bytes(m.data)
        if m.dlc != 8 or len(data) != 8:
            return R.BAD_DLC
        if Crc8Autosar.calc(data[1:8] + bytes([DATA_IDS[data[1] & 0x0F]])) != data[0]:
            return R.BAD_CRC
        values = tuple(_phys(data, n) for n in PHYS)
        if any(v > SIG[n].maximum + 1e-9 for v, n in zip(values, PHYS)):
            return R.OUT_OF_RANGE
        c = data[1] & 0x0F
        steps, resync = 1, False
        if self.last is not None:
            delta = (c - self.last) % 16
            if delta == 0:
                return R.COUNTER_REPEATED
            steps = delta
            if delta > MAX_DELTA:
                dc = (c - self.chain_last) % 16 if self.chain_last is not None else 0
                if self.chain_len + 1 >= SAFETY.resync_frames and 1 <= dc <= MAX_DELTA:
                    steps, resync = dc, True
                else:
                    self.chain_len = self.chain_len + 1 if 1 <= dc <= MAX_DELTA else 1
                    self.chain_last = c
                    return R.COUNTER_SKIPPED
        if self.prev is not None and not resync and (
                abs(values[0] - self.prev[0]) > SAFETY.max_wheel_step_radps * steps
                or abs(values[1] - self.prev[1]) > SAFETY.max_speed_step_mps * steps):
            return R.OUT_OF_RANGE  # implausible
        self.last, self.chain_last, self.chain_len, self.prev = c, None, 0, values
        return values + (bool((data[1] >> 4) & 1),)


class Fuzzer:
    """Builds one frame per op from a genuine stream: valid, mutated, or garbage."""

    def __init__(self):
        self.k = 0
        self.w, self.v = 150.0, 50.0
        self.sent: list[can.Message] = []

    def genuine(self, rng) -> can.Message:
        # a random walk a wheel can do (well inside the plausibility steps), now and then a jump it cannot
        if rng.random() < 0.03:
            self.w, self.v = rng.uniform(0, 300), rng.uniform(0, 100)
        else:
            self.w = min(300.0, max(0.0, self.w + rng.uniform(-5.0, 5.0)))
            self.v = min(100.0, max(0.0, self.v + rng.uniform(-0.3, 0.3)))
        m = codec.encode_wheel_speed(self.w, self.v, rng.uniform(0, 4000), rng.random() < 0.9, self.k)
        self.k += 1
        return m

    def frame(self, kind: int, seed: int):
        rng = random.Random(seed)
        g = self.genuine(rng) if kind in (0, 1, 2, 3, 4, 5) else None
        if kind == 0:
            m = g
        elif kind == 1:
            m = mutate.bit_flip(g, rng, rng.randint(1, 6))
        elif kind == 2:
            m = mutate.counter_set("WheelSpeed", g, rng.randrange(16))
        elif kind == 3:
            m = mutate.out_of_range("WheelSpeed", g)
        elif kind == 4:
            m = mutate.wrong_dlc(g, rng.choice([0, 1, 5, 7]))
        elif kind == 5:  # a valid CRC over random content (reaches the counter and range checks)
            m = can.Message(arbitration_id=WHEEL_ID, is_extended_id=False,
                            data=mutate.with_counter("WheelSpeed", rng.randbytes(8), rng.randrange(16)))
        elif kind == 6:
            m = can.Message(arbitration_id=rng.choice([WHEEL_ID, rng.randrange(0x800), rng.randrange(1 << 29)]),
                            is_extended_id=rng.random() < 0.3, is_remote_frame=rng.random() < 0.2,
                            is_error_frame=rng.random() < 0.1, data=rng.randbytes(rng.randint(0, 8)),
                            dlc=rng.randint(0, 15), check=False)
        elif kind == 7:
            m = mutate.duplicate(self.sent[-rng.randint(1, min(20, len(self.sent)))]) if self.sent else None
        elif kind == 8:
            m = can.Message(arbitration_id=WHEEL_ID, is_extended_id=False, data=rng.randbytes(8))
        else:
            m = rng.choice([None, "frame", 12, b"\x00" * 8, can.Message(arbitration_id=WHEEL_ID, is_extended_id=False, data=None)])
        if isinstance(m, can.Message):
            self.sent.append(m)
        return m


FRAMES_PER_EXAMPLE = 500
EXAMPLES = 200  # 200 x 500 = 10^5 frames
ops = st.lists(st.tuples(st.sampled_from([0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9]), st.integers(0, 2**32 - 1),
                         st.sampled_from([0, 0, 1, 1, 2])),
               min_size=FRAMES_PER_EXAMPLE, max_size=FRAMES_PER_EXAMPLE)
CFG = ControllerConfig()
FUZZ_COUNT = {"frames": 0, "examples": 0, "accepted": 0}


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example])
@given(ops)
def test_fuzzed_frames_never_escape_and_never_reach_the_controller(op_list):
    app = EcuApplication(CFG, "acm")
    seen_by_ctrl = []
    real_update = app.ctrl.update

    def spy(w, v, d):
        seen_by_ctrl.append((w, v, d))
        return real_update(w, v, d)

    app.ctrl.update = spy
    oracle, fz = Oracle(), Fuzzer()
    valid_samples = set()
    for kind, seed, cycles in op_list:
        m = fz.frame(kind, seed)
        expected = oracle.verdict(m)
        before_acc, before_counts = app.receiver.accepted, list(app.receiver.reject_counts)
        app.on_frame(m)  # must never raise
        if isinstance(expected, R):
            assert app.receiver.accepted == before_acc, (m, expected)
            assert app.receiver.reject_counts[expected] == before_counts[expected] + 1, (m, expected)
        else:
            assert app.receiver.accepted == before_acc + 1, (m, app.receiver.reject_counts, before_counts)
            if expected[3]:
                valid_samples.add(tuple(round(x, 6) for x in expected[:3]))
        for _ in range(cycles):
            for out in app.cycle():
                assert isinstance(out, can.Message)
    app.cycle()
    # Every controller input is the content of a frame the oracle found valid (SensorStatus Valid).
    for w, v, d in seen_by_ctrl:
        assert math.isfinite(w) and math.isfinite(v) and math.isfinite(d)
        assert (round(w, 6), round(v, 6), round(d, 6)) in valid_samples
    assert app.receiver.accepted + app.receiver.rejected == len(op_list)
    FUZZ_COUNT["frames"] += len(op_list)
    FUZZ_COUNT["examples"] += 1
    FUZZ_COUNT["accepted"] += app.receiver.accepted


def test_fuzz_volume_was_10_to_the_5():
    """Runs after the fuzz test in file order: the claim '10^5 frames' is checked, not assumed."""
    if FUZZ_COUNT["examples"] == 0:
        pytest.skip("fuzz test not run in this session (selected alone)")
    assert FUZZ_COUNT["frames"] >= 100_000
    # both sides of the checks were exercised (mutated copies use up genuine counters: the stream jumps often)
    assert 0.1 < FUZZ_COUNT["accepted"] / FUZZ_COUNT["frames"] < 0.8


# -------------------------------------------------------------------------------- the injector on a real bus
def test_injector_node_on_the_bus(tmp_path):
    """Standalone injector: babbles and corrupts what it hears; exits 0 on SIGTERM, 3 when the bus dies."""
    from ecu.comms.bus import open_bus
    from plant_hil.nodes.bus_server import BusServer

    faults = tmp_path / "f.toml"
    faults.write_text('clock = "wall"\nseed = 2\n[[babble]]\nid = 0x7F0\nrate_hz = 200.0\npayload = "zeros"\n'
                      '[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\nevery_n = 2\n')
    with BusServer() as server:
        spec = f"remote:{server.url}"
        sender = open_bus(spec)
        listener = open_bus(spec)
        ready = tmp_path / "ready"
        proc = subprocess.Popen([sys.executable, "-m", "plant_hil.faults.injector", "--bus", spec, "--faults",
                                 str(faults), "--out", str(tmp_path), "--ready-file", str(ready)],
                                cwd=REPO, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 30
            while not ready.exists():
                assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else ""
                time.sleep(0.02)
            for k in range(40):
                sender.send(codec.encode_wheel_speed(100.0, 34.4, 1000.0, True, k & 0x0F))
                time.sleep(0.005)
            rx = codec.Receiver(["WheelSpeed"])
            babble = 0
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                m = listener.recv(0.1)
                if m is None:
                    continue
                if m.arbitration_id == 0x7F0:
                    babble += 1
                    assert bytes(m.data) == bytes(8)
                else:
                    rx.decode(m)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
            sender.shutdown()
            listener.shutdown()
    rep = json.loads((tmp_path / "injector_report.json").read_text())
    assert rep["frames_seen"]["WheelSpeed"] == 40
    assert rep["sent"][1]["sent"] == 20 == rx.reject_counts[R.BAD_CRC]
    assert rx.accepted == 40
    assert babble > 10 and rep["sent"][0]["sent"] >= babble


def test_injector_exits_3_when_the_bus_dies(tmp_path):
    from plant_hil.nodes.bus_server import BusServer

    faults = tmp_path / "f.toml"
    faults.write_text('[[corrupt]]\nframe = "WheelSpeed"\nkind = "duplicate"\nevery_n = 1\n')
    server = BusServer().start()
    ready = tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-m", "plant_hil.faults.injector", "--bus", f"remote:{server.url}",
                             "--faults", str(faults), "--ready-file", str(ready)], cwd=REPO,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not ready.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        os.kill(server.pid, signal.SIGKILL)
        code = proc.wait(10)
        assert code == 3
        assert "bus lost" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        server.stop()


def test_run_with_injected_faults_rejects_every_copy_by_cause(repo, tmp_path):
    """Real time, remote bus: the injector's copies are rejected by cause on both sides; the car still stops."""
    from plant_hil.runs.runner import RunOptions, run

    faults = tmp_path / "faults.toml"
    faults.write_text('seed = 4\n'
                      '[[corrupt]]\nframe = "WheelSpeed"\nkind = "wrong_dlc"\nevery_n = 9\n'
                      '[[corrupt]]\nframe = "WheelSpeed"\nkind = "bad_crc"\nevery_n = 7\n'
                      # BrakeCmd flows before and after the vehicle: copies only while it brakes (sim clock)
                      '[[corrupt]]\nframe = "BrakeCmd"\nkind = "wrong_dlc"\ndlc = 3\nevery_n = 5\n'
                      'start_s = 0.2\nstop_s = 1.0\n'
                      '[[babble]]\nid = 0x7F0\nrate_hz = 100.0\n')
    s = run(RunOptions(scenario_path=data.folder("scenario") / "dry.toml", out=tmp_path / "run", bus="remote",
                       mode="realtime", figures=False, progress=False, faults=faults))
    f = s["faults"]
    sent = f["injector_sent"]
    # the injector ran (the exact counts follow the run: on a loaded machine the vehicle integrates a stall's periods
    # at once, so fewer BrakeCmds fall in the 0.8 s of simulated time); the checks that matter are the equalities
    assert sent["corrupt[0]"] > 50 and sent["corrupt[2]"] > 20 and sent["babble[0]"] > 10
    # A DLC reject can only come from the injector: every copy seen, none missing, none extra.
    assert f["ecu_rejected_by_cause"]["BAD_DLC"] == sent["corrupt[0]"]
    assert f["ecu_rejected_by_cause"]["BAD_CRC"] == sent["corrupt[1]"]
    assert f["vehicle_rejected_by_cause"]["BAD_DLC"] == sent["corrupt[2]"]
    assert s["stop_distance_m"] is not None and math.isfinite(s["iae"])
    # The bus log has the copies too: the recorder hears the whole bus.
    n_short = sum(1 for m in can.LogReader(str(tmp_path / "run" / "bus.log"))
                  if m.arbitration_id == WHEEL_ID and m.dlc != 8)
    assert n_short == sent["corrupt[0]"]


def test_path_tables_go_to_the_vehicle_link_faults(repo, tmp_path):
    """[sensor_path]/[command_path] are handed to the vehicle's --link-faults; the injector does the duplicates."""
    from plant_hil.runs.runner import RunOptions, run

    faults = tmp_path / "faults.toml"
    faults.write_text('[[corrupt]]\nframe = "WheelSpeed"\nkind = "duplicate"\nevery_n = 10\n'
                      '[sensor_path]\ndrop_probability = 0.05\nseed = 3\n'
                      '[command_path]\ndelay_ms = 0.5\n')
    s = run(RunOptions(scenario_path=data.folder("scenario") / "dry.toml", out=tmp_path / "run", bus="remote",
                       mode="realtime", figures=False, progress=False, record=False, faults=faults))
    assert (tmp_path / "run" / "link_faults.toml").exists()
    plant = json.loads((tmp_path / "run" / "vehicle" / "vehicle_report.json").read_text())
    assert plant["link_faults"]["sensor_path"]["dropped"] > 20
    ecu = json.loads((tmp_path / "run" / "ecu" / "ecu_report.json").read_text())["counters"]
    # dropped sensor frames show at the ECU as alive-counter gaps (within max delta: accepted, counted as lost)
    assert ecu["counter_tracker"]["WheelSpeed"]["lost"] > 0
    assert ecu["rejected_by_cause"]["COUNTER_REPEATED"] > 0  # the injector's duplicates
    assert s["stop_distance_m"] is not None
