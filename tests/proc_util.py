"""Process helpers shared by the tests that start and stop real processes."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = subprocess.run(["ps", "-o", "stat=", "-p", str(pid)], capture_output=True, text=True).stdout.strip()
    return bool(stat) and not stat.startswith("Z")


def cpu_ticks(pid: int) -> tuple[str, int]:
    """(state, utime + stime) from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return fields[0], int(fields[11]) + int(fields[12])


def wait_idle(proc: subprocess.Popen, timeout_s: float) -> bool:
    """True once ``proc`` sleeps and burns no CPU over two samples: it has drained its socket and waits in recv."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.3)
        now = cpu_ticks(proc.pid)
        if last is not None and now[0] == "S" and now == last:
            return True
        last = now
    return False
