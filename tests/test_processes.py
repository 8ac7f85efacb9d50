"""Process hygiene of a bus run: the ECU never imports rerun; Ctrl-C stops everything, nothing is left behind."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from proc_util import alive

from plant_hil import data


def _children_of(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-eo", "pid,ppid"], capture_output=True, text=True).stdout.split("\n")[1:]
    kids = []
    for line in out:
        parts = line.split()
        if len(parts) == 2 and int(parts[1]) == pid:
            kids.append(int(parts[0]))
    return kids


def test_ecu_process_never_imports_rerun():
    code = ("import sys, ecu.__main__, ecu.app, ecu.runtime, ecu.comms.bus; "
            "bad = [m for m in sys.modules if m == 'rerun' or m.startswith('rerun.') or m.startswith('plant_hil')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ctrl_c_stops_every_process(repo, tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "plant_hil.cli.main", "run", str(data.folder("scenario") / "paper.toml"),
                             "--out", str(tmp_path), "--no-figures"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    # wait until the vehicle runs (its stderr log appears once the ECU is ready), bounded
    deadline = time.monotonic() + 60
    while not (tmp_path / "vehicle.stderr.log").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    time.sleep(1.0)
    kids = _children_of(proc.pid)
    assert len(kids) >= 3  # bus server, recorder, ECU, vehicle
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("abs-hil run did not stop within 30 s of Ctrl-C") from None
    assert proc.returncode != 0
    time.sleep(0.5)
    left = [k for k in kids if alive(k)]
    assert not left, f"processes left after Ctrl-C: {left}"
