"""What the per-cycle shortcuts must not change: the DTC monitors' shortcut, the in-process link's skipped
status frames, the trace rows written in one call, and the CPU pinning of two-process lockstep runs."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from diag_util import SteppedEcu

from ecu.app import EcuApplication
from ecu.comms import codec, dbc
from ecu.config import ControllerConfig
from ecu.diag import dtc as dtcmod
from ecu.diag.node import DiagNode
from ecu.measurement import EcuTrace, ecu_columns, read_stream
from plant_hil.runs.inprocess import LockstepBus
from plant_hil.runs.lockstep_affinity import lockstep_cpus, pin_lockstep


def _dtc_state(node: DiagNode) -> list[tuple]:
    return [(r.number, r.status, r.fdc, r.occurrence, r.aging) for r in node.dtc.records.values()]


def test_monitor_shortcut_changes_no_dtc_state():
    """Two ECUs on the same frames: one with the shortcut, one that always reports; same DTC memory throughout,
    through a sensor dropout (fails, then passes again) and a clear."""
    fast = SteppedEcu(None, os.urandom(32))
    slow = SteppedEcu(None, os.urandom(32))
    slow.node.dtc.passed_is_noop = lambda records: False  # never take the shortcut
    for e in (fast, slow):
        e.speed_mps, e.slip, e.demand_nm = 20.0, 0.05, 800.0
    seen_steady = False
    for phase, n in (("ok", 300), ("dropout", 60), ("ok", 400), ("clear", 1), ("ok", 300)):
        for e in (fast, slow):
            e.sensor = phase != "dropout"
            if phase == "clear":
                assert e.node.dtc.clear(0xFFFFFF)
        for _ in range(n):
            fast.step()
            slow.step()
            assert _dtc_state(fast.node) == _dtc_state(slow.node)
            seen_steady |= fast.node.dtc.passed_is_noop(fast.node._monitored)
    assert seen_steady  # the shortcut was taken
    timeout = fast.node.dtc.by_monitor["sensor_timeout"]
    assert timeout.occurrence == 0  # cleared after the dropout, and it never failed again


def test_passed_is_noop_only_for_passed_records():
    node = SteppedEcu(None, os.urandom(32)).node
    recs = node._monitored
    assert not node.dtc.passed_is_noop(recs)  # after power-up: tests not completed
    for _ in range(256):  # the FDC counts down to -128 by fdc_pass_step
        for r in recs:
            node.dtc.report(node.d.dtcs[r.number].monitor, dtcmod.PASSED)
    assert node.dtc.passed_is_noop(recs)
    node.dtc.report(node.d.dtcs[recs[0].number].monitor, dtcmod.FAILED)
    assert not node.dtc.passed_is_noop(recs)



def _pass_all(node, recs) -> None:
    for _ in range(256):  # the FDC counts down to -128 by fdc_pass_step
        for r in recs:
            node.dtc.report(node.d.dtcs[r.number].monitor, dtcmod.PASSED)


def test_passed_is_noop_forgets_what_it_found_when_a_record_changes():
    """Its answer for the same records is kept until a record changes: a clear, a new operation cycle, a failure
    and another set of records are each seen at once."""
    node = SteppedEcu(None, os.urandom(32)).node
    dtc, recs = node.dtc, node._monitored
    _pass_all(node, recs)
    assert dtc.passed_is_noop(recs) and dtc.passed_is_noop(recs)
    assert dtc.clear(0xFFFFFF)
    assert not dtc.passed_is_noop(recs)
    _pass_all(node, recs)
    assert dtc.passed_is_noop(recs)
    dtc.new_operation_cycle()
    assert not dtc.passed_is_noop(recs)
    _pass_all(node, recs)
    assert dtc.passed_is_noop(recs)
    others = tuple(r for r in dtc.records.values() if r not in recs)
    assert others and not dtc.passed_is_noop(others)  # never reported: not passed, whatever recs were
    dtc.report(node.d.dtcs[recs[-1].number].monitor, dtcmod.FAILED)  # one FDC step up, status unchanged yet
    assert not dtc.passed_is_noop(recs)

def test_in_process_link_skips_only_frames_nobody_receives():
    app = EcuApplication(ControllerConfig(), "acm")
    ws = codec.encode_wheel_speed(60.0, 20.0, 800.0, True, 0)
    app.on_frame(ws)
    assert {m.arbitration_id for m in app.cycle()} >= {dbc.frame_id("BrakeCmd"), dbc.frame_id("EcuStatus")}
    LockstepBus(app, dbc.can_filters("WheelSpeed", "LockstepTick"), dbc.can_filters("BrakeCmd")).shutdown()
    assert app.status_frames is False
    for k in range(1, 25):
        app.on_frame(codec.encode_wheel_speed(60.0, 20.0, 800.0, True, k))
        out = app.cycle()
        assert [m.arbitration_id for m in out] == [dbc.frame_id("BrakeCmd")]
        assert codec.decode_brake_cmd(out[0]).sensor_counter_echo == k & 15
    app2 = EcuApplication(ControllerConfig(), "acm")
    LockstepBus(app2, dbc.can_filters("WheelSpeed", "LockstepTick"),
                dbc.can_filters("BrakeCmd", "EcuStatus")).shutdown()
    assert app2.status_frames is True  # someone on the link takes them


def test_trace_row_in_one_call_matches_the_controller(tmp_path):
    app = EcuApplication(ControllerConfig(), "acm")
    n_models = len(app.ctrl.model_mu)
    tr = EcuTrace(n_models, 50, stream_path=tmp_path / "s")
    mem = EcuTrace(n_models, 50)
    rows = []
    for k in range(40):
        app.ctrl.update(60.0 - 0.3 * k, 20.0, 800.0)
        tr.record(k * 0.001, app.ctrl)
        mem.record(k * 0.001, app.ctrl)
        c = app.ctrl
        rows.append([k * 0.001, c.slip, c.mu_hat, c.theta_ls, *c.v_est, c.active_model, c.torque_cmd_nm, c.u_a, c.u_s,
                     float(c.mode), c.slip_target, c.shape, 1.0 if c.ls_trusted else 0.0, c.ls_spread, c.ls_bias,
                     c.torque_est_nm])
    cols = mem.columns()
    names = ecu_columns(n_models)
    import numpy as np

    expect = np.array(rows, dtype=np.float64)
    for i, name in enumerate(names):
        assert np.array_equal(cols[name], expect[:, i], equal_nan=True), name
    tr.close()
    streamed, _ = read_stream(tmp_path / "s")
    for name in names:
        assert np.array_equal(streamed[name], cols[name], equal_nan=True), name


@pytest.mark.skipif(lockstep_cpus() is None, reason="needs two CPUs")
def test_pin_lockstep_puts_the_pair_on_one_cpu_and_the_others_elsewhere():
    procs = [subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"]) for _ in range(3)]
    try:
        done = pin_lockstep([procs[0].pid, procs[1].pid], [procs[2].pid])
        assert done is not None and not done["failed"]
        shared, rest = lockstep_cpus()
        assert os.sched_getaffinity(procs[0].pid) == shared == os.sched_getaffinity(procs[1].pid)
        assert os.sched_getaffinity(procs[2].pid) == rest
        assert not shared & rest
    finally:
        for p in procs:
            p.kill()
            p.wait()
    # a process already gone is reported, not raised
    assert pin_lockstep([procs[0].pid], [])["failed"] == [procs[0].pid]
