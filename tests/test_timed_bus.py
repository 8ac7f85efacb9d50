"""The timed unixdgram bus (``?bitrate=``): frame lengths against an independent ISO 11898-1 builder, times per
phase, arbitration by identifier across processes, TX completion, bad input, and a lockstep run on it."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from ecu.comms import codec, dbc
from ecu.comms.frame_time import BitTiming, FrameFormatError, FrameTimer, frame_bits
from ecu.comms.unixbus import UnixDatagramBus
from plant_hil import data

sys.path.insert(0, str(Path(__file__).resolve().parent))
from iso_frame_reference import LENGTHS_FD, build, longest_run  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 10_000


def _random_payload(rng: random.Random, n: int) -> bytes:
    # a third of the bytes from 0x00/0xFF/0x0F/0xF0 runs, so that long runs (stuff bits) are common
    return bytes(rng.choice((0x00, 0xFF, 0x0F, 0xF0)) if rng.random() < 0.33 else rng.randrange(256)
                 for _ in range(n))


def test_classical_bit_counts_equal_the_iso_reference():
    rng = random.Random(11898)
    timer = FrameTimer(BitTiming(500_000))
    py_timer = FrameTimer(BitTiming(500_000))
    py_timer.native = False  # the Python count, whether or not the C one is built
    stuffed_seen = set()
    for _ in range(N_FRAMES):
        ext = rng.random() < 0.3
        ident = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        remote = rng.random() < 0.05
        payload = b"" if remote else _random_payload(rng, rng.randrange(9))
        dlc = rng.randrange(9) if remote else len(payload)
        # a remote frame has no data field; its DLC is the length it asks for
        ref = _remote_reference(ident, ext, dlc) if remote else build(ident, payload, ext, fd=False, brs=False)
        got = frame_bits(ident, payload, extended=ext, remote=remote, dlc=dlc)
        fast = timer.bits(ident, payload, ext, False, False, False, remote, dlc)
        assert got.total_bits == len(ref["bits"]) == fast.total_bits, (hex(ident), ext, remote, payload.hex())
        assert got.stuff_bits == ref["stuff"] == fast.stuff_bits
        assert longest_run(ref["bits"][:-13]) <= 5  # the stuffed region never has 6 equal bits
        stuffed_seen.add(got.stuff_bits)
        assert timer.frame_ns(got) == round(len(ref["bits"]) * 2000)  # 500 kbit/s: 2 us a bit
        assert timer.wire_bits_ns(ident, payload, ext, False, False, False, remote, dlc) == (
            len(ref["bits"]), round(len(ref["bits"]) * 2000))
        assert py_timer.wire_bits_ns(ident, payload, ext, False, False, False, remote, dlc) == (
            len(ref["bits"]), round(len(ref["bits"]) * 2000))
    assert max(stuffed_seen) >= 10 and min(stuffed_seen) == 0  # the cases cover light and heavy stuffing


def _remote_reference(ident: int, ext: bool, dlc: int) -> dict:
    """A remote frame: no data field, its DLC field carries ``dlc`` (built with the reference's own fields)."""
    from iso_frame_reference import bits_msb, crc_long_division, dynamic_stuff

    seq = [0]
    if ext:
        seq += bits_msb(ident >> 18, 11) + [1, 1] + bits_msb(ident & 0x3FFFF, 18)
    else:
        seq += bits_msb(ident, 11)
    seq += [1, 0, 0] + bits_msb(dlc, 4)
    seq += crc_long_division(seq, 0xC599, 15)
    stuffed, count, _ = dynamic_stuff(seq, after_last=True)
    return {"bits": stuffed + [1] * 13, "stuff": count}


def test_fd_bit_counts_and_phase_times_equal_the_iso_reference():
    rng = random.Random(2015)
    sp_n, sp_d = 0.8, 0.7
    timing = BitTiming(500_000, 2_000_000, sample_point=sp_n, data_sample_point=sp_d)
    tn, td = 2000.0, 500.0
    timer = FrameTimer(timing)
    for _ in range(N_FRAMES):
        ext = rng.random() < 0.3
        ident = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        n = rng.choice(LENGTHS_FD)
        payload = _random_payload(rng, n)
        brs, esi = rng.random() < 0.7, rng.random() < 0.1
        ref = build(ident, payload, ext, fd=True, brs=brs, esi=esi)
        got = frame_bits(ident, payload, extended=ext, fd=True, brs=brs, esi=esi)
        assert got == timer.bits(ident, payload, ext, True, brs, esi, False, n)
        bits, i_brs, i_del = ref["bits"], ref["brs_index"], ref["crc_delim_index"]
        assert got.total_bits == len(bits), (hex(ident), ext, brs, payload.hex())
        assert got.stuff_bits == ref["stuff"]
        assert bits[i_brs] == int(brs) and bits[i_del] == 1
        assert longest_run(bits[:i_del]) <= 5
        if brs:
            # nominal up to BRS's sample point, data rate up to the CRC delimiter's sample point, nominal after
            expected = ((i_brs + sp_n) * tn + ((1 - sp_d) + (i_del - i_brs - 1) + sp_d) * td
                        + ((1 - sp_n) + len(bits) - i_del - 1) * tn)
        else:
            expected = len(bits) * tn
        assert abs(timer.frame_ns(got) - expected) <= 0.5, (expected, timer.frame_ns(got))
        assert timer.wire_bits_ns(ident, payload, ext, True, brs, esi, False, n) == (len(bits), timer.frame_ns(got))


def test_known_lengths_and_refused_frames():
    # ISO lengths without stuffing (Linux can/length.h): Classical 8 bytes 111 bits, FD 64 bytes 579 bits
    assert frame_bits(0x2AA, b"\x55" * 8).total_bits - frame_bits(0x2AA, b"\x55" * 8).stuff_bits == 111
    assert frame_bits(0x2AA, b"\x55" * 64, fd=True).total_bits == 579 + frame_bits(0x2AA, b"\x55" * 64,
                                                                                    fd=True).stuff_bits
    for bad in (dict(arbitration_id=0x800, data=b""), dict(arbitration_id=1, data=bytes(9)),
                dict(arbitration_id=1, data=bytes(10), fd=True), dict(arbitration_id=1, data=b"", fd=True,
                                                                      remote=True)):
        with pytest.raises(FrameFormatError):
            frame_bits(**bad)


# ---------------------------------------------------------------------------------------------- the wire
@pytest.fixture
def channel(tmp_path):
    return str(tmp_path / "bus")


_CHILD = """
import json, sys, time
import can
from ecu.comms.unixbus import UnixDatagramBus
channel, ident, offset_ns = sys.argv[1], int(sys.argv[2], 16), int(sys.argv[3])
with UnixDatagramBus(channel) as bus:
    print("ready", flush=True)
    at_ns = int(sys.stdin.readline()) + offset_ns  # the start, once every process is ready
    while time.monotonic_ns() < at_ns:
        time.sleep(0.0002)
    bus.send(can.Message(arbitration_id=ident, is_extended_id=False, data=bytes([ident & 0xFF] * 8)))
    row = bus.stats()["wire"]["by_id"][f"{ident:X}"]
    print(json.dumps({"id": ident, "queue_ns": row["queue_ns"]}), flush=True)
"""


def test_a_burst_goes_out_in_identifier_order_across_processes(channel):
    """One frame is on the wire (5 kbit/s: 25 ms) while five processes queue theirs in falling identifier order,
    one every 0.5 ms from 5 ms on: the wire sends them back to back in rising identifier order, each delivered at
    the end of its EOF (the receiver's timestamps are those instants), the one on the wire first, though it has
    the highest identifier: arbitration is only among the frames pending when the wire is free. (The margins,
    5 ms before the first and 18 ms after the last, are for a loaded machine's scheduling, not the model.)"""
    ch = f"{channel}?bitrate=5000"
    plan = [(0x700, 0)] + [(ident, 5_000_000 + k * 500_000)
                          for k, ident in enumerate((0x500, 0x400, 0x300, 0x200, 0x100))]
    with UnixDatagramBus(ch) as rx:
        procs = [subprocess.Popen([sys.executable, "-c", _CHILD, ch, f"{i:X}", str(at)], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, cwd=REPO) for i, at in plan]
        try:
            for p in procs:
                assert p.stdout.readline().strip() == "ready"
            t0 = time.monotonic_ns() + 200_000_000
            for p in procs:
                p.stdin.write(f"{t0}\n")
                p.stdin.flush()
            got = []
            deadline = time.monotonic() + 15
            while len(got) < len(plan) and time.monotonic() < deadline:
                m = rx.recv(0.5)
                if m is not None:
                    got.append(m)
            reports = [json.loads(p.stdout.readline()) for p in procs]
        finally:
            for p in procs:
                p.wait(10)
    by_time = sorted(got, key=lambda m: m.timestamp)
    assert [m.arbitration_id for m in by_time] == [0x700, 0x100, 0x200, 0x300, 0x400, 0x500]
    timing = BitTiming(5_000)
    lengths = {m.arbitration_id: timing.frame_ns(frame_bits(m.arbitration_id, bytes(m.data))) for m in got}
    for a, b in zip(by_time, by_time[1:]):
        # back to back: the next frame's EOF ends one whole frame (with its intermission) after this one's
        assert abs((b.timestamp - a.timestamp) * 1e9 - lengths[b.arbitration_id]) < 50_000
    queued = {r["id"]: r["queue_ns"] for r in reports}
    assert queued[0x700] == 0 and all(queued[i] > 0 for i in (0x100, 0x200, 0x300, 0x400, 0x500))


def test_send_returns_at_tx_completion_and_the_timestamp_is_the_end_of_eof(channel):
    ch = f"{channel}?bitrate=50000"
    with UnixDatagramBus(ch, receive_own_messages=True) as tx, UnixDatagramBus(ch) as rx:
        msg = codec.encode_wheel_speed(50.0, 20.0, 100.0, 0, 1)
        bits = frame_bits(msg.arbitration_id, bytes(msg.data))
        frame_ns = BitTiming(50_000).frame_ns(bits) - 3 * 20_000  # delivered before the intermission
        t_call = time.time()
        t0 = time.monotonic_ns()
        tx.send(msg)
        took_ns = time.monotonic_ns() - t0
        m = rx.recv(1.0)
        own = tx.recv(1.0)
    assert took_ns >= frame_ns
    assert m is not None and own is not None and m.timestamp == own.timestamp
    assert 0 <= (m.timestamp - t_call) * 1e9 - frame_ns < 1_000_000  # the call's own cost, well below a frame
    st = tx.stats()["wire"]
    assert st["frames"] == 1 and st["bits"] == bits.total_bits and st["wire_ns"] == BitTiming(50_000).frame_ns(bits)
    row = st["by_id"][f"{msg.arbitration_id:X}"]  # an idle wire: no queueing, the response is the wire time
    assert row["queue_ns"] == 0 and row["max_response_ns"] == st["wire_ns"]


def test_bad_input_is_a_clear_error_or_a_counted_reject(channel, tmp_path):
    for opt, words in (("bitrate=fast", "not a bit rate"), ("bitrate=2000000", "1..1000000"),
                       ("bitrate=500k&data_bitrate=250k", "below the nominal"),
                       ("bitrate=500k&sample_point=1.5", "sample point"), ("data_bitrate=2M", "only with bitrate="),
                       ("bitrate=1M&wire=fast", "delay or count"), ("bitrate=1M&untimed_ids=zz", "hexadecimal")):
        with pytest.raises(ValueError, match=words):
            UnixDatagramBus(f"{channel}?{opt}")
    with UnixDatagramBus(f"{channel}?bitrate=1M") as tx, UnixDatagramBus(f"{channel}?bitrate=1M") as rx:
        fd = can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, data=bytes(12))
        with pytest.raises(can.CanOperationError, match="Classical CAN bus"):
            tx.send(fd)
        bad = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8), check=False)
        bad.dlc = 5
        with pytest.raises(can.CanOperationError, match="DLC 5"):
            tx.send(bad)
        # a DLC the DBC does not allow for the frame is a frame a controller sends: the receiver's codec
        # counts it as BAD_DLC and never uses it
        short = codec.encode_wheel_speed(50.0, 20.0, 100.0, 0, 1)
        tx.send(can.Message(arbitration_id=short.arbitration_id, is_extended_id=False, data=bytes(short.data[:5])))
        m = rx.recv(1.0)
        assert m is not None and m.dlc == 5
        assert codec.decode_wheel_speed(m) is codec.RejectReason.BAD_DLC
        st = tx.stats()["wire"]
    assert st["rejected"] == {"fd_on_classic_bus": 1, "bad_frame": 1} and st["frames"] == 1
    # an FD frame on an FD bus goes out, with its data phase at the data bit rate
    with UnixDatagramBus(f"{channel}?bitrate=500k&data_bitrate=2M") as tx, \
            UnixDatagramBus(f"{channel}?bitrate=500k&data_bitrate=2M") as rx:
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True,
                            data=bytes(range(48))))
        m = rx.recv(1.0)
        st = tx.stats()["wire"]
    assert m is not None and m.is_fd and m.bitrate_switch and bytes(m.data) == bytes(range(48))
    b = frame_bits(0x123, bytes(range(48)), fd=True, brs=True)
    assert st["wire_ns"] == BitTiming(500_000, 2_000_000).frame_ns(b) < b.total_bits * 2000
    # the run refuses the option before it starts a process: exit 2, one line, no traceback
    r = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "run", "paper", "--lockstep", "--no-figures",
                        "--bus", "unixdgram:?bitrate=fast", "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "bitrate='fast' is not a bit rate" in r.stderr and "Traceback" not in r.stderr


# ---------------------------------------------------------------------------------------------- a run
MAX_TIME_S = 1.5


@pytest.fixture(scope="module")
def timed_lockstep_run(tmp_path_factory):
    from plant_hil.runs.runner import RunOptions, run

    src = data.folder("scenario") / "paper.toml"
    text = src.read_text()
    assert "max_time_s" not in text
    sc_path = tmp_path_factory.mktemp("sc") / "paper_short.toml"
    sc_path.write_text(text.replace("[run]\n", f"[run]\nmax_time_s = {MAX_TIME_S}\n", 1))
    out = tmp_path_factory.mktemp("timed_run")
    summary = run(RunOptions(scenario_path=sc_path, out=out, bus="unixdgram:?bitrate=1000000", mode="lockstep",
                             figures=False, progress=False, timeout_s=300.0))
    return sc_path, out, summary


def _log_load(bus_log: Path, period_s: float, bitrate_bps: int) -> tuple[float, int]:
    """(load, frames) of a bus log by the independent ISO builder: every frame with wire time, over the LockstepTick
    periods the log holds."""
    untimed = {dbc.frame_id(n) for n in ("LockstepTick", "VehicleTruth", "VehicleTruth4W")}
    bits = frames = ticks = 0
    with can.LogReader(str(bus_log)) as log:
        for m in log:
            if m.arbitration_id == dbc.frame_id("LockstepTick"):
                ticks += 1
            if m.arbitration_id in untimed:
                continue
            bits += len(build(m.arbitration_id, bytes(m.data), m.is_extended_id, fd=False, brs=False)["bits"])
            frames += 1
    assert ticks > 1000
    return bits / (bitrate_bps * ticks * period_s), frames


def test_a_four_wheel_lockstep_run_on_the_timed_bus_equals_offline(tmp_path):
    import tomllib

    from plant_hil.runs.dbc_link4w import DbcLink4W
    from plant_hil.runs.offline4w import simulate_4w
    from plant_hil.runs.results import read_trace
    from plant_hil.runs.runner import RunOptions, run
    from plant_hil.vehicle.scenario4w import load_scenario4w, resolve_scenario4w_path

    text = resolve_scenario4w_path("paper_4w").read_text()
    assert "max_time_s" not in tomllib.loads(text).get("run", {})
    sc_path = tmp_path / "paper_4w_short.toml"
    sc_path.write_text(text.replace("[run]\n", f"[run]\nmax_time_s = {MAX_TIME_S}\n", 1))
    out = tmp_path / "run"
    summary = run(RunOptions(scenario_path=sc_path, out=out, bus="unixdgram:?bitrate=500k", mode="lockstep",
                             figures=False, progress=False, timeout_s=300.0))
    sc = load_scenario4w(sc_path)
    offline = simulate_4w(sc, "acm", link=DbcLink4W(sc.run.control_period_s))
    trace = read_trace(out)
    assert summary["fallback_periods"] == 0 and len(trace["time_s"]) == len(offline.trace["time_s"]) > 1000
    for name, col in offline.trace.items():
        np.testing.assert_array_equal(trace[name], col, err_msg=name)
    wire = summary["bus_wire"]
    computed, frames = _log_load(out / "bus.log", sc.run.control_period_s, 500_000)
    assert wire["bitrate_bps"] == 500_000 and frames == wire["frames"]
    assert abs(wire["load"] - computed) <= 0.01 * computed, (wire["load"], computed)
    assert 0.7 * wire["dbc_worst_case_load"] < wire["load"] < wire["dbc_worst_case_load"]
    assert json.loads((out / "timing.json").read_text())["bus_wire"] == wire


def test_lockstep_on_the_timed_bus_equals_offline_and_measures_the_load(timed_lockstep_run):
    from plant_hil.runs.dbc_link import DbcLink
    from plant_hil.runs.offline import simulate
    from plant_hil.runs.results import read_trace
    from plant_hil.vehicle.scenario import load_scenario

    sc_path, out, summary = timed_lockstep_run
    sc = load_scenario(sc_path)
    offline = simulate(sc, "acm", link=DbcLink())
    trace = read_trace(out)
    assert summary["fallback_periods"] == 0
    assert len(trace["time_s"]) == len(offline.trace["time_s"]) > 1000
    for name, col in offline.trace.items():
        np.testing.assert_array_equal(trace[name], col, err_msg=name)
    for key in ("iae", "stop_distance_m", "steps"):
        assert summary[key] == offline.summary[key], key

    wire = json.loads((out / "summary.json").read_text())["bus_wire"]
    assert wire["wire"] == "count" and wire["bitrate_bps"] == 1_000_000 and not wire["rejected"]
    # the load computed from the run's bus log with the independent ISO builder, over the same simulated time
    computed, frames = _log_load(out / "bus.log", sc.controller.period_s, 1_000_000)
    assert frames == wire["frames"]
    assert abs(wire["load"] - computed) <= 0.01 * computed, (wire["load"], computed)
    print(f"measured load {wire['load']:.6f}, computed from the bus log {computed:.6f}, "
          f"DBC worst case {wire['dbc_worst_case_load']:.6f}")
    # the DBC's worst case (worst-case stuffing on every frame) bounds it, and real stuffing is well below it
    assert 0.7 * wire["dbc_worst_case_load"] < wire["load"] < wire["dbc_worst_case_load"]
    # every frame with wire time has its bound from the schedulability analysis, and no frame exceeds it
    assert all(row["rta_bound_ns"] is not None for row in wire["by_id"].values()) and wire["over_rta_bound"] == []
    timing = json.loads((out / "timing.json").read_text())
    assert timing["bus_wire"]["load"] == wire["load"]
    assert os.path.exists(out / "bus.log")


def test_injected_errors_make_a_node_error_passive_then_bus_off(channel):
    """ISO 11898-1 fault confinement of the transmitter: +8 per error frame, -1 per frame sent; error passive above
    127, bus-off above 255 (its frames refused, counted), back to error active after 128 x 11 bit times; an ACK
    error of an error-passive node counts nothing (a lone node never goes bus-off). Each failed attempt takes
    its bits up to the error plus the error frame on the wire, and the frame is sent again."""
    rate = 1_000_000
    ch = f"{channel}?bitrate={rate}"
    msg = codec.encode_wheel_speed(50.0, 20.0, 100.0, 0, 1)
    b = frame_bits(msg.arbitration_id, bytes(msg.data)).total_bits
    with UnixDatagramBus(ch) as tx, UnixDatagramBus(ch) as rx:
        tx.timed.inject_tx_errors(31, "bit")
        t0 = time.monotonic_ns()
        tx.send(msg)
        took_us = (time.monotonic_ns() - t0) / 1e3
        fc = tx.stats()["wire"]["fault_confinement"]
        assert (fc["state"], fc["tec"], fc["error_frames"]) == ("error_passive", 31 * 8 - 1, 31)
        # 16 attempts while error active (TEC 0..120 before each), 15 while passive (with the suspend after each)
        active, passive = 16 * (b - 13 + 23), 15 * (b - 13 + 17 + 8)
        assert took_us >= active + passive + b - 3
        assert tx.stats()["wire"]["error_ns"] == (16 * (b - 13 + 23) + 15 * (b - 13 + 17)) * 1000
        got = [m for m in iter(lambda: rx.recv(0.2), None)]
        assert len(got) == 1 and bytes(got[0].data) == bytes(msg.data)  # the failed attempts reach nobody
        tx.timed.inject_tx_errors(2, "bit")  # TEC 247 -> 255 -> 263: bus-off
        with pytest.raises(can.CanOperationError, match="bus-off"):
            tx.send(msg)
        with pytest.raises(can.CanOperationError, match="bus-off"):
            tx.send(msg)  # still bus-off: 1408 us have not passed
        st = tx.stats()["wire"]
        assert st["rejected"] == {"bus_off": 2} and st["fault_confinement"]["bus_off_count"] == 1
        time.sleep(128 * 11 / rate + 0.002)
        tx.send(msg)
        fc = tx.stats()["wire"]["fault_confinement"]
        assert (fc["state"], fc["tec"]) == ("error_active", 0)
        tx.timed.inject_tx_errors(40, "ack")  # alone on the bus: error passive at TEC 128, and there it stays
        tx.send(msg)
        fc = tx.stats()["wire"]["fault_confinement"]
        assert fc["bus_off_count"] == 1 and fc["tec"] == 127 and fc["error_frames"] == 31 + 2 + 40
        assert len([m for m in iter(lambda: rx.recv(0.2), None)]) == 2
    with UnixDatagramBus(f"{channel}?bitrate=1M&wire=count") as counted, pytest.raises(can.CanOperationError):
        counted.timed.inject_tx_errors(1)


def test_the_jitter_report_lists_every_timed_frame_with_its_bound(timed_lockstep_run):
    from plant_hil.jitter.measure import bus_wire_lines

    _, out, _ = timed_lockstep_run
    wire = json.loads((out / "summary.json").read_text())["bus_wire"]
    lines = bus_wire_lines(wire)
    assert lines[0].startswith("bus: 1000 kbit/s, measured load 27.")
    rows = {ln.split()[0]: ln.split() for ln in lines[2:]}
    assert set(rows) == set(wire["by_id"]) == {f"{dbc.frame_id(n):X}" for n in
                                               ("WheelSpeed", "BrakeCmd", "EcuStatus", "EcuRxDiag", "EcuModelDebug",
                                                "EcuTiming")} | ({"301"} & set(wire["by_id"]))
    for fid, row in rows.items():
        assert float(row[-1]) * 1e3 == pytest.approx(wire["by_id"][fid]["rta_bound_ns"], abs=500)
    assert bus_wire_lines(None) == []
