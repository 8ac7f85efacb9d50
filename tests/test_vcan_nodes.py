"""The ECU and the vehicle as processes on a real SocketCAN vcan0, seen by python-can's own tools.

* lockstep on ``socketcan:vcan0`` gives the summary of the offline run with the DBC link (to 1e-9);
* ``python -m can.logger -i socketcan -c vcan0`` records that run's traffic, and every frame decodes with our DBC;
* a WheelSpeed frame with a bad CRC, written with a raw AF_CAN socket (as ``cansend`` does), is rejected by the
  ECU, counted as BAD_CRC and never used.

They need a kernel with vcan0. On machines without kernel CAN they are skipped; run them in the qemu guest:

    python tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan -q tests/test_vcan_nodes.py

Python in that guest runs about 10x slower than on the host and each process takes 5-20 s to import what it
needs (measured: `python -m ecu` 10-14 s to open the bus), so the scenario is a short paper-like stop (10 m/s,
~1.5 s simulated, 1522 lockstep periods, ~25 s of lockstep in the guest), every bound is generous and nothing
asserts on timing. Every loop and wait is bounded.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

can = pytest.importorskip("can")

from proc_util import wait_idle  # noqa: E402

from ecu.comms import codec, dbc  # noqa: E402
from plant_hil.runs.dbc_link import DbcLink  # noqa: E402
from plant_hil.runs.offline import simulate  # noqa: E402
from plant_hil.runs.runner import RunOptions, run  # noqa: E402
from plant_hil.vehicle.scenario import load_scenario  # noqa: E402

CHANNEL = "vcan0"
HAS_VCAN = Path(f"/sys/class/net/{CHANNEL}").exists()
VM_COMMAND = "python tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan -q tests/test_vcan_nodes.py"
SKIP_REASON = f"no {CHANNEL} on this kernel (/sys/class/net/{CHANNEL} missing); run: {VM_COMMAND}"

pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not HAS_VCAN, reason=SKIP_REASON)]

CONTROLLER = "acm"  # the multiple-model controller: it switches models, so `switches` is a real comparison
CHILD_START_TIMEOUT_S = 240.0  # a python-can process in the guest takes seconds just to import
RUN_TIMEOUT_S = 600.0  # the whole lockstep run (about 1500 periods) in the guest
LOCKSTEP_TIMEOUT_S = 60.0  # the vehicle's wait for each BrakeCmd: a guest stall must not look like a dead ECU
FRAME_TIMEOUT_S = 30.0  # one frame's round trip through the ECU process
TOL = 1e-9

# A paper-like stop that fits the guest: dry (0.9), wet-icy (0.2) from 0.3 s, dry again from 0.7 s, from 10 m/s.
# Offline (DbcLink, ACM) it stops at ~1.52 s after 1522 periods with four model switches.
SHORT_PAPER_TOML = """\
name = "vcan_short_paper"
description = "paper-like mu step (0.9 / 0.2 from 0.3 s / 0.9 from 0.7 s) from 10 m/s, short enough for a TCG guest"

[run]
initial_speed_mps = 10.0
window_s = 2.0
max_time_s = 2.5

[road]
by = "time"

[[road.segments]]
start = 0.0
mu_peak = 0.9
surface = "dry"

[[road.segments]]
start = 0.3
mu_peak = 0.2
surface = "dry"

[[road.segments]]
start = 0.7
mu_peak = 0.9
surface = "dry"
"""


def _same(a, b, tol: float = TOL) -> bool:
    if a is None or b is None:
        return a is b
    return abs(a - b) <= tol * max(1.0, abs(a), abs(b))


def _tail(path: Path, n: int = 2000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return "(no output)"


def _stop_child(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 60.0) -> int:
    """Signal, wait (bounded), then kill; the exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode


@pytest.fixture(scope="module")
def short_scenario_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("vcan_scenario") / "vcan_short_paper.toml"
    path.write_text(SHORT_PAPER_TOML)
    return path


@pytest.fixture(scope="module")
def offline_dbc(short_scenario_path):
    return simulate(load_scenario(short_scenario_path), CONTROLLER, link=DbcLink())


@dataclass
class LoggedRun:
    out: Path
    summary: dict | None
    error: str  # why the run failed ("" if it completed)
    log: Path  # can.logger's candump-format file
    logger_rc: int | None
    logger_stdout: str
    logger_stderr: str


@pytest.fixture(scope="module")
def lockstep_on_vcan(tmp_path_factory, short_scenario_path) -> LoggedRun:
    """One lockstep run (ECU + vehicle + bus recorder as processes on socketcan:vcan0) with can.logger listening.

    The run and the logger are checked by separate tests, so a failing one does not hide the other.
    """
    base = tmp_path_factory.mktemp("vcan_lockstep")
    out, log = base / "run", base / "can_logger_vcan0.log"
    lo_out, lo_err = base / "can_logger.out", base / "can_logger.err"
    with open(lo_out, "wb") as fo, open(lo_err, "wb") as fe:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "socketcan", "-c", CHANNEL, "-f", str(log)],
            stdout=fo, stderr=fe, stdin=subprocess.DEVNULL, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
    summary, error = None, ""
    try:
        # can.logger binds its socket, then creates the file: once the file exists, it hears everything.
        deadline = time.monotonic() + CHILD_START_TIMEOUT_S
        while not log.exists() and time.monotonic() < deadline and logger.poll() is None:
            time.sleep(0.2)
        if not log.exists():
            error = f"can.logger never started (exit {logger.poll()}): {_tail(lo_err)}"
        else:
            try:
                summary = run(RunOptions(
                    ready_timeout_s=CHILD_START_TIMEOUT_S,
                    scenario_path=short_scenario_path, out=out, controller=CONTROLLER,
                    bus=f"socketcan:{CHANNEL}", mode="lockstep", figures=False, progress=False, record=True,
                    timeout_s=RUN_TIMEOUT_S,
                    # the ECU waits for the vehicle process to start, which takes long in the guest
                    extra_ecu_args=["--idle-timeout-s", str(RUN_TIMEOUT_S)],
                    extra_vehicle_args=["--lockstep-timeout-s", str(LOCKSTEP_TIMEOUT_S)],
                ))
            except Exception as exc:  # RunError and friends: reported by the tests below
                error = f"{type(exc).__name__}: {exc}"
            # SIGINT makes can.logger stop and flush; frames still queued in its socket would be lost.
            wait_idle(logger, timeout_s=120.0)
    finally:
        rc = _stop_child(logger)
    return LoggedRun(out, summary, error, log, rc, _tail(lo_out), _tail(lo_err))


# -------------------------------------------------------------------------------- lockstep equals offline


def test_lockstep_on_vcan0_equals_offline_with_the_dbc_link(lockstep_on_vcan, offline_dbc):
    r = lockstep_on_vcan
    assert r.summary is not None, r.error
    bus, off = r.summary, offline_dbc.summary
    assert bus["bus"] == f"socketcan:{CHANNEL}" and bus["run_mode"] == "lockstep"
    # The scenario really is a short stop with model switches (else the comparison below proves little).
    assert off["stop_time_s"] is not None and off["steps"] < 2500 and len(off["switches"]) >= 2
    for key in ("iae", "stop_time_s", "stop_distance_m", "final_speed_mps", "steps"):
        assert _same(bus[key], off[key]), (key, bus[key], off[key])
    assert len(bus["switches"]) == len(off["switches"])
    for (tb, jb), (to, jo) in zip(bus["switches"], off["switches"]):
        assert jb == jo and abs(tb - to) < TOL, (bus["switches"], off["switches"])
    assert bus["fallback_periods"] == 0  # the vehicle used a valid ECU command in every period
    on_disk = json.loads((r.out / "summary.json").read_text())
    assert _same(on_disk["iae"], off["iae"]) and on_disk["bus"] == f"socketcan:{CHANNEL}"
    ecu = json.loads((r.out / "ecu" / "ecu_report.json").read_text())
    assert ecu["bus"] == f"socketcan:{CHANNEL}"
    assert ecu["counters"]["rejected_frames"] == 0 and ecu["counters"]["samples_used"] == off["steps"]


# -------------------------------------------------------------------------------- python-can's own logger


def test_can_logger_records_the_run_and_every_frame_decodes_with_the_dbc(lockstep_on_vcan):
    r = lockstep_on_vcan
    assert r.summary is not None, r.error
    assert r.logger_rc == 0, f"can.logger exit {r.logger_rc}: {r.logger_stderr}"
    assert "Connected to SocketcanBus" in r.logger_stdout
    frames: dict[str, list] = {}
    n = 0
    for msg in can.LogReader(str(r.log)):
        n += 1
        assert msg.channel == CHANNEL
        res = codec.decode(msg)
        assert not isinstance(res, codec.RejectReason), (msg, res)
        frames.setdefault(type(res).__name__, []).append(res)
    steps = r.summary["steps"]
    assert n > 0 and {"WheelSpeed", "BrakeCmd"} <= frames.keys(), sorted(frames)
    # Lockstep: one WheelSpeed and one BrakeCmd per period, none lost; 10 ms frames once per ten periods.
    assert len(frames["WheelSpeed"]) == steps
    assert len(frames["BrakeCmd"]) == steps
    for name in ("EcuStatus", "EcuModelDebug", "EcuTiming", "VehicleTruth"):
        expected = steps * dbc.cycle_time_s("WheelSpeed") / dbc.cycle_time_s(name)
        assert abs(len(frames.get(name, [])) - expected) <= 2, (name, len(frames.get(name, [])), expected)
    for name in ("WheelSpeed", "BrakeCmd"):
        ctr = [f.alive_counter for f in frames[name]]
        assert all((b - a) % 16 == 1 for a, b in zip(ctr, ctr[1:])), name
    # The ECU regulated (ABS active) and reported its modes.
    assert any(f.abs_active for f in frames["BrakeCmd"])
    assert {int(f.ecu_mode) for f in frames["EcuStatus"]} <= {int(m) for m in codec.EcuMode}
    # The run's own recorder (another socketcan reader) heard the same WheelSpeed frames, byte for byte.
    rec = [bytes(m.data) for m in can.LogReader(str(r.out / "bus.log")) if m.arbitration_id == dbc.frame_id("WheelSpeed")]
    log = [bytes(m.data) for m in can.LogReader(str(r.log)) if m.arbitration_id == dbc.frame_id("WheelSpeed")]
    assert rec == log


# -------------------------------------------------------------------------------- a bad CRC from a raw socket

CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame, as cansend writes it


def _raw_send(sock: socket.socket, msg: can.Message) -> None:
    data = bytes(msg.data)
    sock.send(CAN_FRAME.pack(msg.arbitration_id, len(data), data.ljust(8, b"\0")))


@dataclass
class EcuProbe:
    report: dict
    status_before: codec.EcuStatus | None  # last EcuStatus before the bad frame
    status_after: codec.EcuStatus | None  # first EcuStatus after it
    replies: int  # BrakeCmd frames received
    bad_frame: bytes
    n_valid: int
    out: Path  # the ECU's --out folder
    report_period_s: float


def _bad_crc_probe(scenario_path: Path, out: Path) -> EcuProbe:
    """The test plays the vehicle: valid WheelSpeed frames through python-can, one bad-CRC frame through a raw
    AF_CAN socket, each answered by the lockstep ECU process with a BrakeCmd."""
    ws_id, cmd_id, status_id = (dbc.frame_id(n) for n in ("WheelSpeed", "BrakeCmd", "EcuStatus"))
    bus = can.Bus(interface="socketcan", channel=CHANNEL, receive_own_messages=False,
                  can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (cmd_id, status_id)])
    raw = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    raw.bind((CHANNEL,))
    ready = out.parent / "ecu.ready"
    err = out.parent / "ecu.stderr.log"
    with open(err, "wb") as fe:
        ecu = subprocess.Popen(
            [sys.executable, "-m", "ecu", "--bus", f"socketcan:{CHANNEL}", "--mode", "lockstep", "--controller",
             CONTROLLER, "--config", str(scenario_path), "--out", str(out), "--ready-file", str(ready),
             "--duration-s", "60", "--idle-timeout-s", str(RUN_TIMEOUT_S)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=fe,
        )
    replies = 0
    status_before = status_after = None
    try:
        deadline = time.monotonic() + CHILD_START_TIMEOUT_S
        while not ready.exists() and time.monotonic() < deadline and ecu.poll() is None:
            time.sleep(0.1)
        assert ready.exists(), f"ECU not ready (exit {ecu.poll()}): {_tail(err)}"

        ticks = 0

        def exchange(send) -> None:
            """Send one frame and the period's LockstepTick, then wait for the BrakeCmd the lockstep ECU answers
            every tick with (one ECU cycle per tick, whatever the frame was)."""
            nonlocal replies, status_before, status_after, ticks
            send()
            bus.send(codec.encode_lockstep_tick(ticks), timeout=5.0)
            ticks += 1
            end = time.monotonic() + FRAME_TIMEOUT_S
            while time.monotonic() < end:
                m = bus.recv(timeout=1.0)
                if m is None:
                    continue
                if m.arbitration_id == status_id:
                    st = codec.decode_ecu_status(m)
                    assert not isinstance(st, codec.RejectReason), st
                    if not bad_sent:
                        status_before = st
                    elif status_after is None:
                        status_after = st
                elif m.arbitration_id == cmd_id:
                    replies += 1
                    return
            raise AssertionError(f"no BrakeCmd within {FRAME_TIMEOUT_S} s (ECU exit {ecu.poll()}): {_tail(err)}")

        # Braking at 20 m/s with the wheel slipping a little; 12 valid samples, the bad one, 12 more.
        def wheel(counter: int, wheel_speed_radps: float) -> can.Message:
            return codec.encode_wheel_speed(wheel_speed_radps, 20.0, 1500.0, True, counter)

        w_ok = 0.9 * 20.0 / 0.344
        n_before = n_after = 12
        counter, bad_sent = 0, False
        for _ in range(n_before):
            exchange(lambda c=counter: bus.send(wheel(c, w_ok), timeout=5.0))
            counter = (counter + 1) & 0x0F
        # The bad frame carries the next counter and a locked wheel (which the controller would react to); its
        # CRC byte (byte 0) is flipped. If the ECU took it, the next valid frame (same counter) would be a repeat.
        good = bytearray(wheel(counter, 0.0).data)
        good[0] ^= 0x5A
        bad = can.Message(arbitration_id=ws_id, is_extended_id=False, data=bytes(good))
        assert codec.decode_wheel_speed(bad) == codec.RejectReason.BAD_CRC  # the premise: only the CRC is wrong
        bad_sent = True
        exchange(lambda: _raw_send(raw, bad))
        for _ in range(n_after):
            exchange(lambda c=counter: bus.send(wheel(c, w_ok), timeout=5.0))
            counter = (counter + 1) & 0x0F
        rc = _stop_child(ecu, signal.SIGTERM)
        assert rc in (0, -signal.SIGTERM), f"ECU exit {rc}: {_tail(err)}"
    finally:
        _stop_child(ecu, signal.SIGKILL, 10.0)
        raw.close()
        bus.shutdown()
    report = json.loads((out / "ecu_report.json").read_text())
    period_s = load_scenario(scenario_path).controller.period_s
    return EcuProbe(report, status_before, status_after, replies, bytes(good), n_before + n_after, out, period_s)


def test_a_bad_crc_frame_from_a_raw_socket_is_rejected_counted_and_never_used(tmp_path, short_scenario_path):
    p = _bad_crc_probe(short_scenario_path, tmp_path / "ecu")
    c = p.report["counters"]
    assert p.report["bus"] == f"socketcan:{CHANNEL}"
    assert c["rejected_by_cause"] == {"BAD_CRC": 1}, c
    assert c["rejected_frames"] == 1
    # Every valid frame was accepted (so the one after the bad frame was in sequence: the bad one never
    # advanced the alive counter) and used; the bad frame was not.
    assert c["accepted_frames"] == p.n_valid and c["samples_used"] == p.n_valid, c
    assert c["cycles"] == p.n_valid + 1 and p.replies == p.n_valid + 1  # the bad frame still clocked one cycle
    assert c["failsafe_entered"] == 0
    # EcuStatus on the bus says so: no rejects before, one after, with the BAD_FRAMES fault flag.
    assert p.status_before is not None and p.status_before.rejected_frames == 0
    assert not p.status_before.fault_flags & codec.FaultFlag.BAD_FRAMES
    assert p.status_after is not None and p.status_after.rejected_frames == 1
    assert p.status_after.fault_flags & codec.FaultFlag.BAD_FRAMES
    # The locked wheel of the bad frame (slip 1) never reached the controller: one trace row per valid sample,
    # on consecutive sensor periods, all at the valid frames' slip.
    rows = list(csv.DictReader((p.out / "ecu_trace.csv").open()))
    assert len(rows) == p.n_valid
    slip = [float(r["slip_ecu"]) for r in rows]
    assert all(abs(s - 0.1) < 0.01 for s in slip), slip
    t = [float(r["time_s"]) for r in rows]
    period_s = p.report_period_s
    assert all(abs((b - a) - period_s) < 1e-9 for a, b in zip(t, t[1:])), t
