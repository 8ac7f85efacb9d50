"""The rig on a CAN FD bus (``[can] fd = true``, ``ecu.comms.can_fd``): the four-channel ECU sends
AbsWheelStatusFd in place of AbsWheelStatus and nothing else changes; a bus that cannot carry FD frames is
refused with one line before anything runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ecu.comms import codec, dbc
from ecu.comms.can_fd import CANFD_MTU, FdBusError, fd_open_kwargs, listener_open_kwargs
from plant_hil.can_logs import log_reader
from plant_hil.vehicle.scenario4w import load_scenario4w, resolve_scenario4w_path, scenario4w_to_dict

REPO = Path(__file__).resolve().parents[1]
MAX_TIME_S = 1.5


def _fd_scenario(tmp_path: Path, fd: bool = True) -> Path:
    text = resolve_scenario4w_path("paper_4w").read_text()
    path = tmp_path / "paper_4w_fd.toml"
    path.write_text(text.replace("[run]\n", f"[run]\nmax_time_s = {MAX_TIME_S}\n", 1)
                    + f"\n[can]\nfd = {'true' if fd else 'false'}\n")
    return path


def test_can_fd_is_off_by_default_and_read_from_the_scenario(tmp_path):
    assert not load_scenario4w("paper_4w").can.fd
    sc = load_scenario4w(_fd_scenario(tmp_path))
    assert sc.can.fd and scenario4w_to_dict(sc)["can"] == {"fd": True}
    assert "can" not in scenario4w_to_dict(load_scenario4w("paper_4w"))  # Classical: no [can] table written
    # the one factory of the four-channel ECU (the ECU process, the in-process run, the rig) reads it too
    from ecu.build4w import four_wheel_ecu

    assert four_wheel_ecu(_fd_scenario(tmp_path), "acm").can_fd
    assert not four_wheel_ecu(resolve_scenario4w_path("paper_4w"), "acm").can_fd


def test_fd_open_kwargs_per_bus(tmp_path):
    assert fd_open_kwargs("unixdgram", "?bitrate=1M", False) == {}  # Classical CAN: nothing asked
    assert fd_open_kwargs("unixdgram", "abs", True) == {}  # untimed: carries every frame
    assert fd_open_kwargs("unixdgram", "?bitrate=500k&data_bitrate=2M", True) == {}
    with pytest.raises(FdBusError, match="timed Classical CAN bus; add a data phase"):
        fd_open_kwargs("unixdgram", "?bitrate=1M", True)
    net = tmp_path / "net"
    for name, mtu in (("vcan0", 16), ("vcan1", CANFD_MTU)):
        (net / name).mkdir(parents=True)
        (net / name / "mtu").write_text(f"{mtu}\n")
    with pytest.raises(FdBusError, match="MTU is 16 .*ip link set vcan0 mtu 72"):
        fd_open_kwargs("socketcan", "vcan0", True, sys_class_net=net)
    assert fd_open_kwargs("socketcan", "vcan1", True, sys_class_net=net) == {"fd": True}
    assert fd_open_kwargs("pcan", "PCAN_USBBUS1", True) == {"fd": True}
    assert fd_open_kwargs("virtual", "abs", True) == {}
    assert listener_open_kwargs("socketcan") == {"fd": True} and listener_open_kwargs("unixdgram") == {}


def _ecu_frames(fd: bool):
    """A short in-process lockstep run of paper_4w with the ECU's status frames on: (every ECU frame as
    (ID, bytes), the vehicle's trace)."""
    import dataclasses

    from ecu.app4w import FourWheelEcuApplication
    from ecu.config4w import load_four_channel_config
    from ecu.safety import SafetyConfig
    from plant_hil.nodes.vehicle4w_node import VehicleNode4W
    from plant_hil.nodes.vehicle_runtime import run_lockstep
    from plant_hil.runs.inprocess import LockstepBus

    class Recording(LockstepBus):
        def _to_vehicle(self, out):
            sent.append((out.arbitration_id, bytes(out.data)))
            super()._to_vehicle(out)

    sent: list[tuple[int, bytes]] = []
    sc = load_scenario4w("paper_4w")
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, max_time_s=MAX_TIME_S))
    four = load_four_channel_config(dict(sc.abs), source="paper_4w [abs]")
    app = FourWheelEcuApplication(sc.controller, "acm", SafetyConfig(), four, can_fd=fd)
    bus = Recording(app, dbc.can_filters("WheelSpeedFront", "WheelSpeedRear", "Inertial", "LockstepTick"),
                    dbc.can_filters("BrakePressureCmd"), channel="test")
    app.status_frames = True
    node = VehicleNode4W(sc, bus)
    try:
        assert run_lockstep(node, lambda: False) == "finished"
    finally:
        bus.shutdown()
    return sent, node.veh.trace()


@pytest.fixture(scope="module")
def both_runs():
    return _ecu_frames(False), _ecu_frames(True)


def test_on_fd_the_ecu_sends_the_four_wheels_in_one_fd_frame(both_runs):
    (classic, classic_trace), (fd, fd_trace) = both_runs
    status, status_fd = dbc.frame_id("AbsWheelStatus"), dbc.frame_id("AbsWheelStatusFd")
    assert {i for i, _ in classic} >= {status} and status_fd not in {i for i, _ in classic}
    assert status not in {i for i, _ in fd}
    fd_frames = [d for i, d in fd if i == status_fd]
    classic_frames = [d for i, d in classic if i == status]
    assert len(fd_frames) == len(classic_frames) > 50  # the same 10 ms slot
    # every other frame the ECU sends is the same, byte for byte, and the physics equals the Classical run
    assert [f for f in classic if f[0] != status] == [f for f in fd if f[0] != status_fd]
    for name, col in classic_trace.items():
        np.testing.assert_array_equal(fd_trace[name], col, err_msg=name)
    # the wheel the Classical run sent in a slot has the same values in that slot's FD frame
    mux = codec.frame_codec("AbsWheelStatus")
    for n, (c, f) in enumerate(zip(classic_frames, fd_frames)):
        one = mux.decode(_msg(status, c))
        four = codec.frame_codec("AbsWheelStatusFd").decode(_msg(status_fd, f, fd=True))
        assert one.wheel_index == n % 4
        assert tuple(one[1:]) == tuple(four[8 * one.wheel_index:8 * one.wheel_index + 8]), n


def _msg(arb: int, data: bytes, fd: bool = False):
    import can

    return can.Message(arbitration_id=arb, is_extended_id=False, is_fd=fd, bitrate_switch=fd, data=data)


def _abs_hil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plant_hil.cli.main", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=600)


def test_fd_on_a_classical_timed_bus_is_refused_before_the_run(tmp_path):
    r = _abs_hil("run", str(_fd_scenario(tmp_path)), "--lockstep", "--no-figures", "--bus", "unixdgram:?bitrate=1M",
                 "--out", str(tmp_path / "run"))
    assert r.returncode == 2, r.stderr
    assert "[can] fd = true on unixdgram:?bitrate=1M: a timed Classical CAN bus" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "run" / "ecu").exists()  # no process was started
    # the ECU process alone refuses it the same way (exit 2, one line)
    e = subprocess.run([sys.executable, "-m", "ecu", "--vehicle", "four_wheel", "--mode", "lockstep", "--no-diag",
                        "--config", str(_fd_scenario(tmp_path)), "--bus", f"unixdgram:{tmp_path}/b?bitrate=1M"],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert e.returncode == 2 and "a timed Classical CAN bus" in e.stderr and "Traceback" not in e.stderr, e.stderr


def test_a_lockstep_run_on_a_timed_fd_bus_logs_fd_frames_and_replays(tmp_path):
    sc = _fd_scenario(tmp_path)
    r = _abs_hil("run", str(sc), "--lockstep", "--no-figures", "--bus",
                 "unixdgram:?bitrate=500k&data_bitrate=2M", "--out", str(tmp_path / "run"))
    assert r.returncode == 0, r.stderr
    fid = dbc.frame_id("AbsWheelStatusFd")
    with log_reader(tmp_path / "run" / "bus.asc") as reader:
        frames = [m for m in reader if m.arbitration_id == fid]
    assert len(frames) > 100 and all(m.is_fd and m.bitrate_switch and m.dlc == 32 for m in frames)
    assert all(type(codec.frame_codec("AbsWheelStatusFd").decode(m)) is codec.AbsWheelStatusFd for m in frames)
    assert "AbsWheelStatus " not in r.stdout
    # the log with its FD frames replays into the ECU as any four-wheel log: the command stream bit for bit
    rep = _abs_hil("replay", str(tmp_path / "run" / "bus.log"), "--config", str(sc), "--lockstep")
    assert rep.returncode == 0 and "BrakePressureCmd stream bit-identical" in rep.stdout, rep.stdout + rep.stderr
