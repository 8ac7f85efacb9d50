"""CAN FD on a real SocketCAN vcan0 (MTU 72): the DBC's FD frame through python-can's socketcan interface with
``fd=True``, and a four-wheel lockstep run with ``[can] fd = true`` whose recorded bus log holds it.

They need a kernel with SocketCAN; on machines without one they are skipped: run them in the qemu guest of
tools/vcan_vm.py (its vcan links are made with MTU 72), as CI does:

    python tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan -q tests/test_vcan_fd.py

Functional only (the TCG guest is 20-50x slower than the host): no timing is asserted; every wait is bounded.
"""

from __future__ import annotations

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
MAX_TIME_S = 1.2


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


def test_a_four_wheel_run_with_can_fd_on_vcan0_records_the_fd_frame(fd_link, tmp_path):
    from plant_hil.runs.runner import RunOptions, run
    from plant_hil.vehicle.scenario4w import resolve_scenario4w_path

    text = resolve_scenario4w_path("paper_4w").read_text()
    sc = tmp_path / "paper_4w_fd.toml"
    sc.write_text(text.replace("[run]\n", f"[run]\nmax_time_s = {MAX_TIME_S}\n", 1) + "\n[can]\nfd = true\n")
    out = tmp_path / "run"
    run(RunOptions(scenario_path=sc, out=out, bus=f"socketcan:{CHANNEL}", mode="lockstep", figures=False,
                   progress=False, record=True, timeout_s=RUN_TIMEOUT_S, ready_timeout_s=CHILD_START_TIMEOUT_S,
                   extra_ecu_args=["--idle-timeout-s", str(RUN_TIMEOUT_S)]))
    fid, classic = dbc.frame_id(FD), dbc.frame_id("AbsWheelStatus")
    with log_reader(out / "bus.asc") as reader:
        frames = [m for m in reader if m.arbitration_id in (fid, classic)]
    assert frames and all(m.arbitration_id == fid for m in frames)  # the FD frame in place of the Classical one
    assert all(m.is_fd and m.bitrate_switch and m.dlc == 32 for m in frames)
    assert all(type(codec.frame_codec(FD).decode(m)) is codec.AbsWheelStatusFd for m in frames)
