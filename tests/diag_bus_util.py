"""Cross-process diagnostics rig for tests: the rig's default bus, a real ECU process (python -m ecu), a sensor
feeder thread sending WheelSpeed frames through the codec, and a udsoncan tester on the same bus."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from ecu.comms import codec
from ecu.comms.bus import open_bus, shutdown_quietly

REPO = Path(__file__).resolve().parents[1]
WHEEL_RADIUS_M = 0.344


@contextlib.contextmanager
def cross_process_bus(spec: str | None = None):
    """The bus the rig uses between processes (``abs-hil run``'s default), started if it needs a server."""
    from plant_hil.cli.run import default_bus
    from plant_hil.nodes.bus_server import BusServer

    spec = spec or default_bus()
    if spec == "remote":
        with BusServer(startup_timeout_s=30.0) as server:
            yield f"remote:{server.url}"
    else:
        yield spec


class Feeder:
    """WheelSpeed frames at ``rate_hz`` from a thread (the vehicle's sensor, simplified), through the codec."""

    def __init__(self, spec: str, rate_hz: float = 500.0):
        self.bus = open_bus(spec)
        self.period_s = 1.0 / rate_hz
        self.speed_mps = 0.0
        self.slip = 0.0
        self.demand_nm = 0.0
        self.enabled = True
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="feeder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        counter = 0
        nxt = time.monotonic()
        while not self._stop.is_set():
            if self.enabled:
                omega = self.speed_mps * (1.0 - self.slip) / WHEEL_RADIUS_M
                try:
                    self.bus.send(codec.encode_wheel_speed(omega, self.speed_mps, self.demand_nm, True, counter))
                except Exception:
                    return
                counter = (counter + 1) & 0x0F
                self.sent += 1
            nxt += self.period_s
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                nxt = time.monotonic()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        shutdown_quietly(self.bus)


class EcuProcess:
    """``python -m ecu`` in real time on ``spec`` with its NVM in ``folder``; kill -9 and restart."""

    def __init__(self, spec: str, folder: Path, secret_file: Path, config_toml: str = "",
                 extra_args: tuple[str, ...] = ()):
        self.spec = spec
        self.extra_args = extra_args
        self.folder = folder
        self.secret_file = secret_file
        self.config = folder / "ecu.toml"
        self.config.write_text(config_toml)
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, timeout_s: float = 60.0) -> None:
        self.starts += 1
        ready = self.folder / f"ready{self.starts}"
        self.stderr = (self.folder / f"ecu{self.starts}.stderr").open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ecu", "--bus", self.spec, "--mode", "realtime", "--nvm", str(self.folder / "nvm"),
             "--diag-secret", str(self.secret_file), "--config", str(self.config), "--duration-s", "300",
             "--ready-file", str(ready), "--out", str(self.folder / f"out{self.starts}"), *self.extra_args],
            cwd=REPO, stderr=self.stderr, stdout=subprocess.DEVNULL,
            # numpy's OpenBLAS pool (idle, native) is the only other thread an ECU process has; pinned to one
            # here so that a thread count of the process shows any thread the diagnostics might start.
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
        deadline = time.monotonic() + timeout_s
        while not ready.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"ECU did not start: {(self.folder / f'ecu{self.starts}.stderr').read_text()}")
            time.sleep(0.05)

    def kill9(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self.stderr.close()

    def stop(self) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            return -9
        finally:
            self.stderr.close()


def wait_until(cond, timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()
