"""The bus recorder loses nothing that was sent before its stop.

A burst of frames is sent as fast as the bus takes them and the recorder gets SIGTERM right after the last send:
frames still in the bus server's queue for the recorder, in its socket or in the unixdgram reader's queue were
sent before the stop and must all be in bus.log and bus.asc (CI once saw a kill -9 run's bus.log 343 WheelSpeed
frames short: the vehicle's last burst was on its way when the runner stopped the recorder).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import pytest

from ecu.comms import codec
from ecu.comms.bus import open_bus, private_run_spec, release_run_spec, shutdown_quietly
from plant_hil.can_logs import log_reader
from plant_hil.nodes.bus_server import BusServer

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 20_000


def _record_a_burst(spec: str, out: Path, formats: tuple[str, ...] = ()) -> subprocess.CompletedProcess[str]:
    ready = out / "ready"
    rec = subprocess.Popen([sys.executable, "-m", "plant_hil.nodes.bus_recorder", "--bus", spec, "--out",
                            str(out), "--duration-s", "120", "--ready-file", str(ready)]
                           + (["--formats", ",".join(formats)] if formats else []), cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert rec.poll() is None and time.monotonic() < deadline, rec.communicate()
            time.sleep(0.02)
        tx = open_bus(spec)
        try:
            for k in range(N_FRAMES):
                tx.send(codec.encode_wheel_speed(100.0, 30.0, float(k % 4000), True, k & 0x0F))
        finally:
            shutdown_quietly(tx)
        rec.send_signal(signal.SIGTERM)  # at once: part of the burst is still on its way to the recorder
        stdout, stderr = rec.communicate(timeout=60)
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait()
    return subprocess.CompletedProcess(rec.args, rec.returncode, stdout, stderr)


def _check_logs(out: Path, done: subprocess.CompletedProcess[str], names=("bus.log", "bus.asc")) -> None:
    assert done.returncode == 0, done.stderr
    for name in names:
        frames = list(log_reader(out / name))
        assert len(frames) == N_FRAMES, (name, len(frames), done.stderr)
        # in order, none twice: frame k's brake demand is k mod 4000 N m
        demand = [round(codec.decode_wheel_speed(m).brake_demand_nm) for m in frames]  # type: ignore[union-attr]
        assert demand == [k % 4000 for k in range(N_FRAMES)], name


def test_remote_recorder_writes_the_frames_in_flight_at_its_stop(tmp_path):
    with BusServer(log_path=tmp_path / "server.log") as server:
        done = _record_a_burst(f"remote:{server.url}", tmp_path)
    _check_logs(tmp_path, done)


def test_unixdgram_recorder_writes_the_frames_in_flight_at_its_stop(tmp_path, monkeypatch):
    with tempfile.TemporaryDirectory(prefix="rec") as short:  # socket paths must fit in 107 bytes
        monkeypatch.setenv("ABS_CANBUS_DIR", short)
        spec = private_run_spec("unixdgram", lockstep=True)  # a full queue makes the sender wait, not drop
        try:
            done = _record_a_burst(spec, tmp_path, ("log", "asc", "mf4"))
        finally:
            release_run_spec(spec)
    _check_logs(tmp_path, done, ("bus.log", "bus.asc", "bus.mf4"))  # MF4 too: saved at the stop, after the drain
    assert "(read directly: senders wait for room)" in done.stderr, done.stderr  # no reader thread needed


def test_unixdgram_recorder_without_back_pressure_explains_every_frame(tmp_path, monkeypatch):
    """Where senders drop for a full queue (a real-time run's bus) the recorder reads through its reader thread;
    every frame sent is in the logs or in the drops it reports (the sender's drops show as sequence gaps)."""
    import re

    with tempfile.TemporaryDirectory(prefix="rec") as short:
        monkeypatch.setenv("ABS_CANBUS_DIR", short)
        spec = private_run_spec("unixdgram")  # no tx_block_s: a full queue drops, counted
        try:
            done = _record_a_burst(spec, tmp_path)
        finally:
            release_run_spec(spec)
    assert done.returncode == 0, done.stderr
    assert "(through a reader thread)" in done.stderr, done.stderr
    dropped = re.search(r"(\d+) dropped by the bus", done.stderr)
    assert dropped is not None, done.stderr
    for name in ("bus.log", "bus.asc"):
        frames = list(can.LogReader(str(tmp_path / name)))
        assert len(frames) + int(dropped.group(1)) == N_FRAMES, (name, len(frames), done.stderr)
        demand = [round(codec.decode_wheel_speed(m).brake_demand_nm) for m in frames]  # type: ignore[union-attr]
        sent = iter(k % 4000 for k in range(N_FRAMES))
        assert all(d in sent for d in demand), name  # what is logged was sent, in send order


def test_only_a_unixdgram_bus_whose_senders_wait_skips_the_reader_thread():
    from ecu.comms.bus import parse_bus_spec, senders_wait

    assert senders_wait(parse_bus_spec(private_run_spec("unixdgram", lockstep=True)))
    assert not senders_wait(parse_bus_spec(private_run_spec("unixdgram")))
    assert senders_wait(parse_bus_spec("unixdgram:abs?rx_queue_size=10&tx_block_s=0.5"))
    assert not senders_wait(parse_bus_spec("unixdgram:abs?tx_block_s=0"))
    assert not senders_wait(parse_bus_spec("unixdgram:abs?tx_block_s=soon"))  # the bus reports it when it opens
    assert not senders_wait(parse_bus_spec("remote:ws://127.0.0.1:54701/"))
    assert not senders_wait(parse_bus_spec("virtual:abs"))


def test_a_runs_own_channel_converts_to_asc_and_blf(tmp_path):
    """A run's own channel name gives channel 1 in .asc and .blf, whatever its random part: python-can's writers
    take the number from a name's trailing digits, and a name ending in ``...b6175122`` once made the BLF writer
    fail (16-bit channel) on a run's bus.log."""
    from can.util import channel2int

    channels = {private_run_spec("unixdgram").partition(":")[2] for _ in range(400)}
    assert len(channels) == 400
    assert [c for c in channels if channel2int(c) is not None] == []
    msgs = [can.Message(timestamp=1.0 + k, arbitration_id=0xC0, is_extended_id=False, channel=c, data=bytes([k] * 8))
            for k, c in enumerate(sorted(channels)[:50])]
    with can.BLFWriter(str(tmp_path / "bus.blf")) as blf, can.ASCWriter(str(tmp_path / "bus.asc")) as asc:
        for m in msgs:
            blf.on_message_received(m)
            asc.on_message_received(m)
    for name in ("bus.blf", "bus.asc"):
        back = list(can.LogReader(str(tmp_path / name)))
        assert [bytes(m.data) for m in back] == [bytes(m.data) for m in msgs], name
        assert {m.channel for m in back} == {0}, name  # channel 1, which the readers give back 0-based


def test_drain_ends_when_a_sender_never_stops():
    from plant_hil.nodes.bus_recorder import drain

    class Endless:
        def recv(self, timeout: float) -> can.Message:
            time.sleep(0.001)
            return can.Message(arbitration_id=1)

    written: list[can.Message] = []
    t0 = time.monotonic()
    n, quiet = drain(Endless(), written.append, quiet_s=0.5, max_s=0.3)  # type: ignore[arg-type]
    assert not quiet and n == len(written) > 0
    assert time.monotonic() - t0 < 2.0


def test_drain_ends_once_the_bus_is_quiet():
    from plant_hil.nodes.bus_recorder import drain

    pending = [can.Message(arbitration_id=i) for i in range(3)]

    class Three:
        def recv(self, timeout: float) -> can.Message | None:
            return pending.pop(0) if pending else None

    written: list[can.Message] = []
    assert drain(Three(), written.append, quiet_s=0.2, max_s=5.0) == (3, True)  # type: ignore[arg-type]
    assert [m.arbitration_id for m in written] == [0, 1, 2]


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
