"""The guarded receive check (ecu.rx_guard): no rejected frame moves its state, so no copy costs a genuine
frame; a sender that really jumps is followed after resync_frames frames; the ECU trace stream survives a kill."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from ecu.comms import codec
from ecu.comms.codec import RejectReason as R
from ecu.rx_guard import GuardedReceiver, SequenceTracker
from ecu.safety import SafetyConfig, wheel_speed_plausibility
from plant_hil.faults.config import plan_from_mapping
from plant_hil.faults.injector import Injector


def _stream(n, frame="WheelSpeed"):
    for k in range(n):
        if frame == "WheelSpeed":
            yield codec.encode_wheel_speed(100.0 - 0.01 * k, 35.0 - 0.001 * k, 1500.0, True, k & 0x0F)
        else:
            yield codec.encode_brake_cmd(800.0 + k % 50, True, codec.EcuMode.ACTIVE, k & 0x0F)


KINDS = {  # kind: (extra fields, reject counts per copy with the guarded check)
    "bad_crc": ({}, {"BAD_CRC": 1}),
    "bit_flip": ({"bits": 3}, {"BAD_CRC": 1}),
    "wrong_dlc": ({"dlc": 5}, {"BAD_DLC": 1}),
    "out_of_range": ({}, {"OUT_OF_RANGE": 1}),
    "skip_counter": ({}, {"COUNTER_SKIPPED": 1}),
    "duplicate": ({}, {"COUNTER_REPEATED": 1}),
    "replay": ({"age_frames": 4}, {"COUNTER_SKIPPED": 1}),
}


@pytest.mark.parametrize("frame", ["WheelSpeed", "BrakeCmd"])
@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_copy_is_rejected_by_its_cause_and_no_genuine_frame_is_lost(kind, frame):
    extra, per_copy = KINDS[kind]
    plan = plan_from_mapping({"seed": 3, "corrupt": [{"frame": frame, "kind": kind, "every_n": 3, **extra}]},
                             source="<test>")
    inj = Injector(plan)
    plaus = {"WheelSpeed": wheel_speed_plausibility(SafetyConfig())} if frame == "WheelSpeed" else None
    rx = GuardedReceiver([frame], plausibility=plaus)
    n = 1500
    genuine_ok = 0
    for k, g in enumerate(_stream(n, frame)):
        if k % 10 == 0:
            inj.on_frame(codec.encode_plant_truth(k * 1e-3, 0.0, 0.9, 0.1, 100.0, False), k * 1e-3)
        genuine_ok += not isinstance(rx.decode(g), R)
        for copy in inj.on_frame(g, k * 1e-3):
            assert isinstance(rx.decode(copy), R), (kind, k)
    sent = inj.report()["sent"][0]["sent"]
    assert sent >= 450
    assert genuine_ok == n  # the old check lost one genuine frame per out_of_range, skip_counter or replay copy
    assert rx.rejected_by_cause() == {c: m * sent for c, m in per_copy.items()}
    assert rx.trackers[frame].lost == 0


def test_a_late_duplicate_costs_nothing_either():
    rx = GuardedReceiver(["WheelSpeed"])
    frames = list(_stream(6))
    for m in frames[:4]:
        assert not isinstance(rx.decode(m), R)
    assert rx.decode(frames[1]) is R.COUNTER_SKIPPED  # 2 frames old: out of sequence, state kept
    assert not isinstance(rx.decode(frames[4]), R)
    assert rx.trackers["WheelSpeed"].lost == 0


@pytest.mark.parametrize("resync_frames", [2, 3, 5])
def test_a_sender_that_jumps_is_followed_after_resync_frames(resync_frames):
    t = SequenceTracker(2, 16, resync_frames)
    assert t.check(0) is None and t.check(1) is None
    verdicts = [t.check(c) for c in (9, 10, 11, 12, 13, 14)]  # a restart / stall: the counter jumped
    n_rej = resync_frames - 1
    assert verdicts[:n_rej] == [R.COUNTER_SKIPPED] * n_rej and all(v is None for v in verdicts[n_rej:])
    assert t.resyncs == 1


def test_forged_frames_between_genuine_ones_never_resync():
    t = SequenceTracker(2, 16, 3)
    c = 0
    for _ in range(200):
        assert t.check(c % 16) is None
        # two forged frames in sequence with each other after every genuine one (replays of age 5 and 4)
        assert t.check((c - 5) % 16) is R.COUNTER_SKIPPED
        assert t.check((c - 4) % 16) is R.COUNTER_SKIPPED
        c += 1
    assert t.resyncs == 0 and t.lost == 0


def test_implausible_jump_is_rejected_and_moves_nothing():
    cfg = SafetyConfig()
    rx = GuardedReceiver(["WheelSpeed"], plausibility={"WheelSpeed": wheel_speed_plausibility(cfg)})
    assert not isinstance(rx.decode(codec.encode_wheel_speed(100.0, 35.0, 0.0, True, 0)), R)
    # a babbling node's payload that happens to pass the CRC: counter fine, values nowhere near the last ones
    assert rx.decode(codec.encode_wheel_speed(250.0, 80.0, 0.0, True, 1)) is R.OUT_OF_RANGE
    assert rx.implausible == 1
    assert not isinstance(rx.decode(codec.encode_wheel_speed(99.0, 35.0, 3000.0, True, 1)), R)  # genuine, next
    # two periods since the last accepted one: twice the allowed step
    step = cfg.max_wheel_step_radps
    assert not isinstance(rx.decode(codec.encode_wheel_speed(99.0 - 1.9 * step, 35.0, 0.0, True, 3)), R)


def test_trace_stream_is_readable_after_kill_9(tmp_path):
    """A child records 1234 cycles into the stream and is killed with SIGKILL: every cycle can be read."""
    path = tmp_path / "ecu_trace.stream"
    code = textwrap.dedent(f"""
        import os, signal, sys
        from ecu.config import ControllerConfig
        from ecu.core.controller import AbsController
        from ecu.measurement import EcuTrace
        cfg = ControllerConfig()
        ctrl = AbsController(cfg, multiple_models=True)
        tr = EcuTrace(len(cfg.models), 100000, stream_path={str(path)!r})
        for k in range(1234):
            ctrl.update(100.0 - 0.05 * k, 35.0 - 0.01 * k, 1500.0)
            tr.record(k * 1e-3, ctrl)
        sys.stdout.write("%d %r\\n" % (len(tr.switch_events), float(tr.columns()["slip_ecu"][-1])))
        sys.stdout.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    n_events, last_slip = proc.stdout.split()
    from ecu.measurement import read_stream

    cols, events = read_stream(path)
    assert len(cols["time_s"]) == 1234 and cols["time_s"][-1] == pytest.approx(1.233)
    assert cols["slip_ecu"][-1] == float(last_slip)
    assert len(events) == int(n_events)
    assert os.path.getsize(path) > 1234 * 8 * len(cols)  # sized for the capacity (sparse), not yet cut


def test_trace_stream_equals_the_in_memory_trace(tmp_path):
    from ecu.config import ControllerConfig
    from ecu.core.controller import AbsController
    from ecu.measurement import EcuTrace, read_stream

    cfg = ControllerConfig()
    a, b = AbsController(cfg, True), AbsController(cfg, True)
    mem = EcuTrace(len(cfg.models), 3000)
    disk = EcuTrace(len(cfg.models), 3000, stream_path=tmp_path / "s")
    for k in range(2500):
        w = 110.0 - 0.08 * k + (3.0 if k % 300 < 5 else 0.0)
        for ctrl, tr in ((a, mem), (b, disk)):
            ctrl.update(w, 38.0 - 0.01 * k, 1800.0)
            tr.record(k * 1e-3, ctrl)
    cm = mem.columns()
    disk.close()
    cd, events = read_stream(tmp_path / "s")
    assert set(cm) == set(cd)
    for name in cm:
        np.testing.assert_array_equal(cm[name], cd[name], err_msg=name)
    assert [(e["from"], e["to"]) for e in events] == [(e["from"], e["to"]) for e in mem.switch_events]
