"""XCP command round trip against a real ECU process on the default (unixdgram) bus, beside its floor.

    .venv/bin/python bench/xcp_round_trip.py                      # 500 commands of each kind
    .venv/bin/python bench/xcp_round_trip.py --commands 2000 --json /tmp/xcp_rtt.json

Measured in one run, against one ECU process (`python -m ecu`, quarter car, free-running 1 kHz loop):
  * pyxcp: GET_STATUS and SHORT_UPLOAD (4 bytes) through pyxcp's master (its listener thread, its queue);
  * raw XCP: the same GET_STATUS frame sent with python-can and its response awaited, no pyxcp;
  * floor: an 8-byte frame echoed by a child process on a second unixdgram channel (two bus hops, no ECU).
The slave takes a command at the end of an ECU cycle, at most every `command_interval_cycles` (2) cycles, so
the raw XCP round trip is the floor plus the wait for that cycle (0..2 ms). p50/p99 in us and the ratio to the
floor. Shared 2-core machine: compare only within one invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for p in (str(REPO), str(REPO / "tests")):
    if p not in sys.path:
        sys.path.insert(0, p)

sys.path.insert(0, str(REPO / "bench"))
from bus_latency import percentiles_us  # noqa: E402
from diag_bus_util import EcuProcess  # noqa: E402

from ecu.comms import dbc  # noqa: E402
from ecu.comms.bus import open_bus  # noqa: E402

TIMEOUT_S = 2.0


def echo_child(spec: str, count: int) -> int:
    """Echo ``count`` frames with ID 0x100 back as ID 0x101 on ``spec``."""
    deadline = time.monotonic() + 120.0
    with open_bus(spec, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}]) as bus:
        print("READY", flush=True)
        done = 0
        while done < count and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is not None:
                msg.arbitration_id = 0x101
                bus.send(msg)
                done += 1
    return 0


def floor(n: int) -> dict:
    import can

    spec = f"unixdgram:xcp-floor{os.getpid()}"
    child = subprocess.Popen([sys.executable, __file__, "--echo", spec, str(n)], stdout=subprocess.PIPE)
    samples = []
    try:
        with open_bus(spec, can_filters=[{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}]) as bus:
            assert child.stdout is not None and child.stdout.readline().strip() == b"READY"
            time.sleep(0.2)
            msg = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
            for _ in range(n):
                t0 = time.perf_counter_ns()
                bus.send(msg)
                if bus.recv(TIMEOUT_S) is None:
                    continue
                samples.append(time.perf_counter_ns() - t0)
    finally:
        child.terminate()
        child.wait(10)
    return percentiles_us(samples)


def raw_xcp(spec: str, n: int) -> dict:
    import can

    samples, lost = [], 0
    with open_bus(spec, can_filters=dbc.can_filters("XcpRes")) as bus:
        def cmd(data: bytes) -> bytes | None:
            bus.send(can.Message(arbitration_id=dbc.frame_id("XcpCmd"), data=data, is_extended_id=False))
            deadline = time.monotonic() + TIMEOUT_S
            while time.monotonic() < deadline:
                r = bus.recv(TIMEOUT_S)
                if r is not None and r.data[0] >= 0xFE:
                    return bytes(r.data)
            return None

        assert cmd(b"\xff\x00") is not None  # CONNECT
        for _ in range(n):
            t0 = time.perf_counter_ns()
            if cmd(b"\xfd") is None:  # GET_STATUS
                lost += 1
                continue
            samples.append(time.perf_counter_ns() - t0)
        cmd(b"\xfe")  # DISCONNECT
    return {**percentiles_us(samples), "lost": lost}


def with_pyxcp(spec: str, secret_file: Path, n: int) -> dict:
    from xcp_master import master

    from ecu.diag.security import load_secret

    out = {}
    with master(spec, load_secret(secret_file)) as x:
        x.connect()
        for name, fn in (("get_status", x.getStatus), ("short_upload", lambda: x.shortUpload(4, 0x00020000))):
            samples = []
            for _ in range(n):
                t0 = time.perf_counter_ns()
                fn()
                samples.append(time.perf_counter_ns() - t0)
            out[name] = percentiles_us(samples)
        x.disconnect()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--commands", type=int, default=500)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--echo", nargs=2, metavar=("SPEC", "N"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.echo:
        return echo_child(a.echo[0], int(a.echo[1]))
    folder = Path(tempfile.mkdtemp(prefix="xcp_rtt"))
    spec = f"unixdgram:xcp-rtt{os.getpid()}"
    ecu = EcuProcess(spec, folder, folder / "secret", extra_args=("--sync", "free"))
    ecu.start()
    try:
        doc = {"floor_unixdgram_echo": floor(a.commands), "raw_xcp_get_status": raw_xcp(spec, a.commands),
               "pyxcp": with_pyxcp(spec, folder / "secret", a.commands), "load_1min": os.getloadavg()[0]}
    finally:
        ecu.stop()
    base = doc["floor_unixdgram_echo"]
    print(f"{'round trip':<28} {'p50 us':>9} {'p99 us':>9} {'p50/floor':>10}")
    rows = [("floor: unixdgram echo", base), ("raw XCP GET_STATUS", doc["raw_xcp_get_status"]),
            ("pyxcp GET_STATUS", doc["pyxcp"]["get_status"]), ("pyxcp SHORT_UPLOAD 4 B", doc["pyxcp"]["short_upload"])]
    for label, r in rows:
        print(f"{label:<28} {r['p50_us']:>9.1f} {r['p99_us']:>9.1f} {r['p50_us'] / base['p50_us']:>10.1f}")
    print(f"(n = {a.commands} each; load {doc['load_1min']:.2f})")
    if a.json:
        a.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
