"""Round-trip latency over the default (unixdgram) bus and the remote bus vs a raw Unix socket, codec cost.

  A (this process) --WheelSpeed--> bus --> B (child) decodes, answers --BrakeCmd--> bus --> A

Measured in one run:
  * unixdgram bus (the default without vcan0): A encodes WheelSpeed, sends, waits for B's BrakeCmd, decodes it
    (codec cost of both sides is inside the figure: encode+decode in A and in B);
  * remote bus (``--remote``): the same through a python-can-remote server on 127.0.0.1 (plant_hil.nodes.bus_server);
  * raw: the same 8 bytes over a socketpair(AF_UNIX, SOCK_STREAM) to a child that echoes them (no codec);
  * raw and unixdgram again while this process holds a PM QoS CPU latency request (``--cpu-latency-us``, 0 by
    default: what a real-time or lockstep run holds, see ecu.rt.rt_options): idle CPUs then poll, and the
    figures are the hand-over's without the wake-up of a halted vCPU;
  * codec: encode and decode us per frame, for every frame of the DBC: the compiled codec and, for the ratio,
    the cantools reference (ecu.comms.reference_codec, cantools + crccheck E2E);
  * worst-case bus load of the DBC at its bit rate (``Baudrate``), per rig configuration (the DBC's
    ``RigVehicle`` attribute: the quarter car's frames, the four-wheel vehicle's, and those both send), and the
    worst configuration with a diagnostic (ISO-TP) transfer running.

Usage: .venv/bin/python bench/bus_latency.py [--exchanges 2000] [--warmup 200] [--remote] [--cpus 0]
                                            [--cpu-latency-us 0] [--json F] [--load-only]
Every wait is bounded (per-exchange timeout, overall deadline); the server and children are always stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from ecu.comms import codec, dbc  # noqa: E402
from ecu.comms.bus import open_bus  # noqa: E402
from ecu.rt.rt_options import release_cpu_latency, request_cpu_latency  # noqa: E402
from plant_hil.nodes.bus_server import BusServer  # noqa: E402

EXCHANGE_TIMEOUT_S = 2.0
OVERALL_DEADLINE_S = 120.0


# ---------------------------------------------------------------------------------------------- children
def responder(spec: str, count: int) -> int:
    """Process B: answer every WheelSpeed with a BrakeCmd (decode + control stand-in + encode)."""
    deadline = time.monotonic() + OVERALL_DEADLINE_S
    rx = codec.Receiver(["WheelSpeed"])
    answered = 0
    with open_bus(spec, can_filters=dbc.can_filters("WheelSpeed")) as bus:
        print("READY", flush=True)
        while answered < count and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is None:
                continue
            ws = rx.decode(msg)
            if isinstance(ws, codec.RejectReason):
                continue
            bus.send(codec.encode_brake_cmd(min(ws.brake_demand_nm, 2000.0), True, codec.EcuMode.ACTIVE,
                                            ws.alive_counter))
            answered += 1
    print(f"DONE {answered} rejected {rx.rejected}", flush=True)
    return 0


def echo(fd: int, count: int) -> int:
    """Raw child: echo ``count`` 8-byte messages on an inherited Unix socket."""
    sock = socket.socket(fileno=fd)
    sock.settimeout(OVERALL_DEADLINE_S)
    for _ in range(count):
        data = b""
        while len(data) < 8:
            chunk = sock.recv(8 - len(data))
            if not chunk:
                return 1
            data += chunk
        sock.sendall(data)
    return 0


# ---------------------------------------------------------------------------------------------- helpers
def percentiles_us(samples_ns: list[int]) -> dict[str, float]:
    s = sorted(samples_ns)
    if not s:
        return {}

    def q(p: float) -> float:
        return s[min(len(s) - 1, int(round(p * (len(s) - 1))))] / 1e3

    return {"n": len(s), "p50_us": q(0.50), "p90_us": q(0.90), "p99_us": q(0.99), "max_us": s[-1] / 1e3,
            "mean_us": statistics.fmean(s) / 1e3}


def read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    import select
    deadline = time.monotonic() + timeout_s
    buf = b""
    fd = proc.stdout.fileno()
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.1)
        if r:
            chunk = os.read(fd, 1)
            if not chunk:
                break
            if chunk == b"\n":
                return buf.decode()
            buf += chunk
    raise RuntimeError(f"child said nothing within {timeout_s} s (got {buf!r})")


def stop_child(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


def bench_remote(exchanges: int, warmup: int) -> dict:
    with BusServer() as server:
        out = bench_bus(f"remote:{server.url}", exchanges, warmup)
        out["server_port"] = server.port
    return out


def bench_bus(spec: str, exchanges: int, warmup: int) -> dict:
    total = exchanges + warmup
    samples: list[int] = []
    lost = 0
    if True:
        child = subprocess.Popen([sys.executable, __file__, "--responder", spec, str(total)],
                                 stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
        try:
            with open_bus(spec, can_filters=dbc.can_filters("BrakeCmd")) as bus:
                if read_line(child, 60.0) != "READY":
                    raise RuntimeError("responder did not start")
                rx = codec.Receiver(["BrakeCmd"])
                deadline = time.monotonic() + OVERALL_DEADLINE_S
                perf = time.perf_counter_ns
                for i in range(total):
                    if time.monotonic() > deadline:
                        break
                    t0 = perf()
                    bus.send(codec.encode_wheel_speed(110.0, 38.0, 1500.0, True, i))
                    msg = bus.recv(EXCHANGE_TIMEOUT_S)
                    if msg is None:
                        lost += 1
                        continue
                    cmd = rx.decode(msg)
                    t1 = perf()
                    if isinstance(cmd, codec.RejectReason):
                        lost += 1
                        continue
                    if i >= warmup:
                        samples.append(t1 - t0)
            done = read_line(child, 30.0)
            child.wait(30.0)
        finally:
            stop_child(child)
    out = percentiles_us(samples)
    out.update({"lost_or_rejected": lost, "responder": done})
    return out


def bench_raw(exchanges: int, warmup: int) -> dict:
    total = exchanges + warmup
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    child = subprocess.Popen([sys.executable, __file__, "--echo", str(b.fileno()), str(total)],
                             pass_fds=(b.fileno(),), stdin=subprocess.DEVNULL)
    b.close()
    samples: list[int] = []
    try:
        a.settimeout(EXCHANGE_TIMEOUT_S)
        payload = codec.encode_wheel_speed(110.0, 38.0, 1500.0, True, 0).data
        perf = time.perf_counter_ns
        for i in range(total):
            t0 = perf()
            a.sendall(payload)
            got = b""
            while len(got) < 8:
                chunk = a.recv(8 - len(got))
                if not chunk:
                    raise RuntimeError("echo child closed the socket")
                got += chunk
            t1 = perf()
            if i >= warmup:
                samples.append(t1 - t0)
        child.wait(30.0)
    finally:
        a.close()
        stop_child(child)
    return percentiles_us(samples)


def bench_codec(n: int = 20000, reference: bool = False) -> dict:
    args = {
        "WheelSpeed": (110.5, 38.2, 1500.0, True, 5),
        "BrakeCmd": (987.6, True, codec.EcuMode.ACTIVE, 9, 4, True),
        "EcuStatus": (0.153, 0.18, 0.87, 2, codec.EcuMode.ACTIVE, 0, 12, 3),
        "EcuModelDebug": (3, 1.25e-4, -0.42),
        "EcuTiming": (37, 12, 1004, 4321),
        "VehicleTruth": (6.85, 151.23, 0.2, 0.12, 1200, False),
        "EcuSwitchEvent": (8150, 2, 1, 11, -5.2e-4),
        "EcuRxDiag": (0, 3, 250, 1, 7, 0, 0, 2),
        "WheelSpeedFront": (110.5, 109.8, 85.37, True, True, True, 5),
        "WheelSpeedRear": (111.2, 110.1, True, True, 4321, 6),
        "BrakePressureCmd": (85.3, 120.0, 40.1, 0.0, True, codec.EcuMode.ACTIVE, 9, 5, True),
        "Inertial": (-8.123, 0.456, -0.0123, True, 3),
        "AbsWheelSpeeds": (37.995, 38.0, 36.5, 0.0),
        "AbsVehicleState": (38.125, -8.5, 5, False, True, False, 1, codec.EcuMode.ACTIVE, True, 4, False, 0.043,
                            17),
        "AbsWheelStatus": (2, 0.153, 0.18, 0.87, 3, True, False, 12, 1.024),
        "AbsWheelStatusFd": (0.153, 0.18, 0.87, 3, True, False, 12, 1.024) * 4,  # CAN FD: 32 bytes, 32 fields
        "VehicleTruth4W": (6.85, 38.21, -0.123, 0.031, -0.45, False),
    }
    out = {}
    from ecu.comms.reference_codec import CantoolsFrameCodec

    if reference:
        n = max(1, n // 10)
    for name, values in args.items():
        c = CantoolsFrameCodec(name) if reference else codec.frame_codec(name)
        msg = c.encode(values)
        perf = time.perf_counter_ns
        t0 = perf()
        for _ in range(n):
            c.encode(values)
        t1 = perf()
        for _ in range(n):
            c.decode(msg)
        t2 = perf()
        out[name] = {"encode_us": (t1 - t0) / n / 1e3, "decode_us": (t2 - t1) / n / 1e3}
    return out


def _load_figures() -> dict:
    rig, worst = dbc.worst_rig_load()
    return {"bitrate_bps": dbc.bitrate_bps(),
            "bus_load_per_rig": {r: load.load for r, load in dbc.bus_loads_per_rig().items()},
            "diagnostic_load": dbc.diagnostic_load(), "worst_rig": rig, "worst_load_with_diagnostics": worst}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--exchanges", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--load-only", action="store_true", help="print the bus load per rig configuration and stop")
    p.add_argument("--remote", action="store_true", help="also measure the python-can-remote bus")
    p.add_argument("--cpus", default=None, help="pin this process, the server and the children to these CPUs "
                   "(e.g. 0): on this VM a wake-up of an idle vCPU costs ~60 us, same-CPU hand-offs ~7 us")
    p.add_argument("--cpu-latency-us", type=int, default=0,
                   help="also measure raw and unixdgram under this PM QoS CPU latency request (the runs' default "
                        "0); negative: not")
    p.add_argument("--responder", nargs=2, metavar=("URL", "COUNT"), help=argparse.SUPPRESS)
    p.add_argument("--echo", nargs=2, metavar=("FD", "COUNT"), help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.responder:
        return responder(ns.responder[0], int(ns.responder[1]))
    if ns.echo:
        return echo(int(ns.echo[0]), int(ns.echo[1]))
    if ns.load_only:
        print(f"DBC: {dbc.dbc_path()}")
        print(dbc.format_rig_loads())
        if ns.json:
            ns.json.write_text(json.dumps(_load_figures(), indent=2))
        return 0

    if ns.cpus:
        os.sched_setaffinity(0, {int(c) for c in ns.cpus.split(",")})  # inherited by every child
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, "
          f"affinity {sorted(os.sched_getaffinity(0))}")
    codec_us = bench_codec()
    ref_us = bench_codec(reference=True)
    print("codec, us per frame: compiled (ecu.comms.codec) vs cantools + crccheck (ecu.comms.reference_codec):")
    for name, r in codec_us.items():
        c_sum, r_sum = r["encode_us"] + r["decode_us"], ref_us[name]["encode_us"] + ref_us[name]["decode_us"]
        print(f"  {name:<14} encode {r['encode_us']:6.2f}  decode {r['decode_us']:6.2f}  sum {c_sum:6.2f}   "
              f"cantools sum {r_sum:6.1f}   ratio {r_sum / c_sum:5.1f}x")
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        spec = f"unixdgram:{tmp}/bus"
        raw = bench_raw(ns.exchanges, ns.warmup)
        udg = bench_bus(spec, ns.exchanges, ns.warmup)
    held = None
    if ns.cpu_latency_us >= 0:
        latency, fd = request_cpu_latency(ns.cpu_latency_us)
        held = {"request": dataclasses.asdict(latency)}
        if fd is not None:
            try:
                with tempfile.TemporaryDirectory() as tmp:
                    held["raw"] = bench_raw(ns.exchanges, ns.warmup)
                    held["unixdgram"] = bench_bus(f"unixdgram:{tmp}/bus", ns.exchanges, ns.warmup)
            finally:
                release_cpu_latency(fd)
    remote = bench_remote(ns.exchanges, ns.warmup) if ns.remote else None

    def row(label: str, r: dict) -> str:
        return (f"  {label:<44} n {r.get('n', 0):5d}  p50 {r.get('p50_us', float('nan')):8.1f}  "
                f"p90 {r.get('p90_us', float('nan')):8.1f}  p99 {r.get('p99_us', float('nan')):8.1f}  "
                f"max {r.get('max_us', float('nan')):8.1f}  mean {r.get('mean_us', float('nan')):8.1f}")

    print(f"round trip, us ({ns.exchanges} exchanges after {ns.warmup} warm-up):")
    print(row("raw Unix socketpair, 8 B echo", raw))
    print(row("unixdgram bus, WheelSpeed -> BrakeCmd (+codec)", udg))
    print(f"  unixdgram: lost/rejected {udg['lost_or_rejected']}, responder: {udg['responder']}; "
          f"p50 ratio to raw {udg['p50_us'] / raw['p50_us']:.2f}x")
    if held is not None and "raw" in held:
        print(f"  with a CPU latency request of {ns.cpu_latency_us} us held (as the runs hold it):")
        print(row("raw Unix socketpair, 8 B echo", held["raw"]))
        print(row("unixdgram bus, WheelSpeed -> BrakeCmd (+codec)", held["unixdgram"]))
        print(f"  unixdgram: lost/rejected {held['unixdgram']['lost_or_rejected']}; p50 ratio to raw "
              f"{held['unixdgram']['p50_us'] / held['raw']['p50_us']:.2f}x")
    elif held is not None:
        print(f"  CPU latency request refused ({held['request']['error']}): not measured with it")
    if remote is not None:
        print(row("remote bus, WheelSpeed -> BrakeCmd (+codec)", remote))
        print(f"  remote: lost/rejected {remote['lost_or_rejected']}, responder: {remote['responder']}; "
              f"p50 ratio to raw {remote['p50_us'] / raw['p50_us']:.2f}x")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    print(dbc.format_rig_loads())
    if ns.json:
        ns.json.write_text(json.dumps({"codec": codec_us, "codec_cantools": ref_us, "raw": raw, "unixdgram": udg,
                                       "remote": remote, "with_cpu_latency_request": held,
                                       "bus_load": dbc.bus_load().load, **_load_figures()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
