"""CAN FD on a real SocketCAN vcan0 (MTU 72): the DBC's FD frame through python-can's socketcan interface with
``fd=True``, and the four-channel ECU process of a ``[can] fd = true`` scenario sending it, recorded by the
rig's recorder.

They need a kernel with SocketCAN; on machines without one they are skipped: run them in the qemu guest of
tools/vcan_vm.py (its vcan links are made with MTU 72), as CI does:

    python tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan -q tests/test_vcan_fd.py

Functional only (the TCG guest is 20-50x slower than the host): no timing is asserted; every wait is bounded.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

can = pytest.importorskip("can")

from ecu.comms import codec, dbc  # noqa: E402
from ecu.comms.can_fd import CANFD_MTU  # noqa: E402
from plant_hil.can_logs import log_reader  # noqa: E402

CHANNEL = "vcan0"
NET = Path(f"/sys/class/net/{CHANNEL}")
HAS_VCAN = NET.exists()
SKIP_REASON = "no vcan0 on this kernel; run: python tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan"
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not HAS_VCAN, reason=SKIP_REASON)]

FD = "AbsWheelStatusFd"
N_FRAMES = 50
RECV_TIMEOUT_S = 30.0  # for the whole batch
CHILD_START_TIMEOUT_S = 240.0  # a python-can process in the guest takes seconds just to import
RUN_TIMEOUT_S = 900.0
N_PERIODS = 25  # lockstep periods the test plays: two or three 10 ms status slots


def _mtu() -> int:
    return int((NET / "mtu").read_text().strip())


@pytest.fixture
def fd_link():
    if _mtu() < CANFD_MTU:
        pytest.skip(f"{CHANNEL} has MTU {_mtu()} (Classical CAN): sudo ip link set {CHANNEL} down && "
                    f"sudo ip link set {CHANNEL} mtu {CANFD_MTU} && sudo ip link set {CHANNEL} up")


def _values(i: int) -> tuple:
    w = (0.01 * (i % 50), 0.12, 0.9, i % 5, True, i % 2 == 0, i % 32, 1.0)
    return w * 4


def test_the_guests_vcan0_carries_can_fd():
    assert _mtu() == CANFD_MTU  # tools/vcan_vm.py makes its links FD-capable


def test_fd_frames_with_brs_go_through_socketcan_in_order(fd_link):
    fid = dbc.frame_id(FD)
    filters = [{"can_id": fid, "can_mask": 0x7FF, "extended": False}]
    tx = can.Bus(interface="socketcan", channel=CHANNEL, fd=True, can_filters=filters)
    rx = can.Bus(interface="socketcan", channel=CHANNEL, fd=True, can_filters=filters)
    try:
        sent = [codec.frame_codec(FD).encode(_values(i)) for i in range(N_FRAMES)]
        for m in sent:
            tx.send(m, timeout=5.0)
        got: list = []
        deadline = time.monotonic() + RECV_TIMEOUT_S
        while len(got) < N_FRAMES and time.monotonic() < deadline:
            m = rx.recv(timeout=1.0)
            if m is not None:
                got.append(m)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert [(m.is_fd, m.bitrate_switch, m.dlc, bytes(m.data)) for m in got] == \
        [(True, True, 32, bytes(m.data)) for m in sent]
    for m, s in zip(got, sent):
        assert codec.frame_codec(FD).decode(m) == codec.frame_codec(FD).decode(s)
        assert dbc.load_db().decode_message(m.arbitration_id, bytes(m.data)) == \
            dbc.load_db().decode_message(s.arbitration_id, bytes(s.data))


def _stop(proc: subprocess.Popen, sig: int, timeout_s: float) -> int | None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)
    return proc.returncode


def _wait_file(path: Path, proc: subprocess.Popen, err: Path) -> None:
    deadline = time.monotonic() + CHILD_START_TIMEOUT_S
    while not path.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert path.exists(), f"not ready (exit {proc.poll()}): {err.read_text()[-2000:]}"


def test_the_ecu_process_with_can_fd_sends_the_fd_frame_and_the_recorder_logs_it(fd_link, tmp_path):
    """The test plays the four-wheel vehicle on vcan0 (sensor frames and a LockstepTick per period); the lockstep
    ECU process of a ``[can] fd = true`` scenario answers each period, its 10 ms status slot with
    AbsWheelStatusFd instead of AbsWheelStatus; the recorder (SocketCAN opened for FD) writes it to bus.asc."""
    from plant_hil.vehicle.scenario4w import resolve_scenario4w_path

    sc = tmp_path / "paper_4w_fd.toml"
    sc.write_text(resolve_scenario4w_path("paper_4w").read_text() + "\n[can]\nfd = true\n")
    ids = {n: dbc.frame_id(n) for n in ("BrakePressureCmd", FD, "AbsWheelStatus")}
    bus = can.Bus(interface="socketcan", channel=CHANNEL, fd=True, receive_own_messages=False,
                  can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids.values()])
    procs = []
    try:
        rec_ready, rec_err, log_dir = tmp_path / "rec.ready", tmp_path / "rec.err", tmp_path / "log"
        with open(rec_err, "wb") as fe:
            rec = subprocess.Popen([sys.executable, "-m", "plant_hil.nodes.bus_recorder", "--bus",
                                    f"socketcan:{CHANNEL}", "--out", str(log_dir), "--formats", "asc",
                                    "--ready-file", str(rec_ready)], stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=fe)
        procs.append(rec)
        ecu_ready, ecu_err = tmp_path / "ecu.ready", tmp_path / "ecu.err"
        with open(ecu_err, "wb") as fe:
            ecu = subprocess.Popen([sys.executable, "-m", "ecu", "--vehicle", "four_wheel", "--bus",
                                    f"socketcan:{CHANNEL}", "--mode", "lockstep", "--no-diag", "--config", str(sc),
                                    "--ready-file", str(ecu_ready), "--duration-s", "600", "--idle-timeout-s",
                                    str(RUN_TIMEOUT_S)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                   stderr=fe)
        procs.append(ecu)
        _wait_file(rec_ready, rec, rec_err)
        _wait_file(ecu_ready, ecu, ecu_err)
        front, rear = codec.frame_codec("WheelSpeedFront"), codec.frame_codec("WheelSpeedRear")
        got: list = []
        for k in range(N_PERIODS):
            bus.send(front.encode((58.0, 58.0, 0.0, True, True, True, k & 15)), timeout=5.0)
            bus.send(rear.encode((58.0, 58.0, True, True, k, k & 15)), timeout=5.0)
            bus.send(codec.encode_lockstep_tick(k), timeout=5.0)
            end = time.monotonic() + RECV_TIMEOUT_S
            while time.monotonic() < end:  # up to this period's command (the ECU's first frame of a cycle)
                m = bus.recv(timeout=1.0)
                if m is not None:
                    got.append(m)
                    if m.arbitration_id == ids["BrakePressureCmd"] and len(
                            [g for g in got if g.arbitration_id == ids["BrakePressureCmd"]]) == k + 1:
                        break
            else:
                raise AssertionError(f"no BrakePressureCmd for period {k} (ECU exit {ecu.poll()}): "
                                     f"{ecu_err.read_text()[-2000:]}")
        end = time.monotonic() + 5.0
        while time.monotonic() < end:  # the last cycle's status frames follow its command
            m = bus.recv(timeout=0.5)
            if m is not None:
                got.append(m)
        _stop(ecu, signal.SIGTERM, 120.0)
        assert _stop(rec, signal.SIGTERM, 120.0) in (0, -signal.SIGTERM), rec_err.read_text()[-2000:]
    finally:
        for p in procs:
            _stop(p, signal.SIGKILL, 10.0)
        bus.shutdown()
    fd_frames = [m for m in got if m.arbitration_id == ids[FD]]
    assert len(fd_frames) >= N_PERIODS // 10 - 1 and not [m for m in got if m.arbitration_id == ids["AbsWheelStatus"]]
    assert all(m.is_fd and m.bitrate_switch and m.dlc == 32 for m in fd_frames)
    assert all(type(codec.frame_codec(FD).decode(m)) is codec.AbsWheelStatusFd for m in fd_frames)
    with log_reader(log_dir / "bus.asc") as reader:
        logged = [m for m in reader if m.arbitration_id == ids[FD]]
    assert [bytes(m.data) for m in logged] == [bytes(m.data) for m in fd_frames]
    assert all(m.is_fd and m.bitrate_switch for m in logged)
