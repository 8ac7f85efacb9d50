"""The vehicle process's start gate (``--start-file``): the runner starts the ECU and the vehicle at once and
releases the vehicle once both are ready; until then the vehicle sends nothing."""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ecu.comms import dbc
from ecu.comms.bus import open_bus, shutdown_quietly
from plant_hil import data

REPO = Path(__file__).resolve().parents[1]


def _vehicle(spec: str, tmp: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "plant_hil", str(data.folder("scenario") / "dry.toml"), "--bus", spec,
                             "--mode", "realtime", "--ready-file", str(tmp / "ready"), *extra], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait_ready(proc: subprocess.Popen[str], ready: Path) -> None:
    deadline = time.monotonic() + 60
    while not ready.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.01)


def _wheel_frames(bus, seconds: float) -> int:
    wheel = dbc.frame_id("WheelSpeed")
    n, end = 0, time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(min(left, 0.05))
        if msg is not None and msg.arbitration_id == wheel:
            n += 1
    return n


def test_the_vehicle_sends_nothing_before_its_start_file(tmp_path):
    with tempfile.TemporaryDirectory(prefix="gate") as short:  # socket paths must fit in 107 bytes
        spec = f"unixdgram:{short}/bus"
        listener = open_bus(spec)
        start = tmp_path / "start"
        proc = _vehicle(spec, tmp_path, "--start-file", str(start))
        try:
            _wait_ready(proc, tmp_path / "ready")
            assert _wheel_frames(listener, 0.5) == 0  # ready, on the bus, and waiting
            assert proc.poll() is None
            start.write_text("go")
            assert _wheel_frames(listener, 1.0) > 100  # 1 kHz once released
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=60)
            shutdown_quietly(listener)


def test_a_start_file_that_never_comes_ends_the_vehicle_with_a_message(tmp_path):
    with tempfile.TemporaryDirectory(prefix="gate") as short:
        proc = _vehicle(f"unixdgram:{short}/bus", tmp_path, "--start-file", str(tmp_path / "never"),
                        "--start-timeout-s", "0.5")
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "never did not appear within 0.5 s" in err, err
