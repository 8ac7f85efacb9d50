"""Worst-case response times with CAN FD frames in them (plant_hil.jitter.can_rta): an FD frame's worst-case
transmission (``ecu.comms.frame_time.worst_case_bits``) bounds every real frame of its DLC, the analysis schedules
it on a mixed Classical + FD bus, and a real-time run on a timed FD bus stays within every frame's bound."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest

from ecu.comms import dbc
from ecu.comms.frame_time import FD_LENGTHS, BitTiming, FrameTimer, frame_bits, worst_case_bits
from plant_hil.jitter.can_rta import CanFrame, response_times, rig_frames
from plant_hil.vehicle.scenario4w import resolve_scenario4w_path

sys.path.insert(0, str(Path(__file__).parent))
from iso_frame_reference import build  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
N_SAME_DLC = 10_000  # random payloads of the DBC's FD frame's own DLC
N_OTHER = 300  # per (DLC, format, BRS) otherwise
#: bytes whose bits come in long runs: random frames of these stuff far more than uniform ones
RUNNY = (0x00, 0xFF, 0x0F, 0xF0, 0x07, 0x83, 0xC1, 0xE0, 0x1F, 0x3E, 0x7C, 0xF8, 0x78, 0x87)
#: one byte of each phase of the bit pattern 11110000: repeated, a stuff bit after every 4 data bits
ALIGNED = tuple((0xF0F0 >> k) & 0xFF for k in range(8))
#: two bus timings: the rig's 500 k / 2 M and a faster data phase with other sample points (the phase split)
TIMINGS = (BitTiming(500_000, 2_000_000), BitTiming(1_000_000, 8_000_000, sample_point=0.8, data_sample_point=0.6))
UNTIMED = {dbc.frame_id(n) for n in dbc.untimed_frames()}


def _payload(rng: random.Random, n: int) -> bytes:
    pick = rng.random()
    if pick < 0.4:
        return rng.randbytes(n)
    if pick < 0.8:
        return bytes(rng.choice(RUNNY) for _ in range(n))
    return bytes([rng.choice(ALIGNED)]) * n


def _check(ident: int, data: bytes, ext: bool, brs: bool, bound) -> int:
    got = frame_bits(ident, data, extended=ext, fd=True, brs=brs)
    assert got.total_bits <= bound.total_bits, (hex(ident), ext, brs, data.hex())
    for t in TIMINGS:
        assert t.frame_ns(got) <= t.frame_ns(bound), (hex(ident), ext, brs, data.hex(), t)
    return got.total_bits


def test_the_fd_worst_case_bounds_every_frame_of_its_dlc():
    rng = random.Random(2007)
    fd_msg = dbc.message("AbsWheelStatusFd")
    bound = worst_case_bits(fd_msg.length, fd=True, brs=True)
    # the DBC's FD frame itself (its identifier, BRS) with random payloads, through the exact count and, for a
    # share, the independent ISO builder's transmitted sequence
    for i in range(N_SAME_DLC):
        data = _payload(rng, fd_msg.length)
        n = _check(fd_msg.frame_id, data, False, True, bound)
        if i % 20 == 0:
            assert len(build(fd_msg.frame_id, data, False, fd=True, brs=True)["bits"]) == n
    for dlc, n in enumerate(FD_LENGTHS):
        for ext in (False, True):
            for brs in (False, True):
                b = worst_case_bits(n, extended=ext, fd=True, brs=brs)
                assert b.data_bits == 0 if not brs else b.data_bits > 0
                for _ in range(N_OTHER):
                    ident = rng.randrange(1 << (29 if ext else 11))
                    _check(ident, _payload(rng, n), ext, brs, b)
                # the bound is reached but for the header: a payload aligned to the stuffing reaches the data
                # field's most, so only the stuff bits SOF..DLC may hold (fixed bits break runs there) are left
                idents = (0, (1 << (29 if ext else 11)) - 1, 0x323, 0x0F0F0F0F & ((1 << (29 if ext else 11)) - 1))
                most = max(_check(i, bytes([a]) * n, ext, brs, b) for i in idents for a in ALIGNED)
                header_stuff = ((41 if ext else 22) - 2) // 4
                assert b.total_bits - header_stuff <= most, (dlc, ext, brs, most, b)


def test_the_classical_worst_case_is_the_dbcs_and_bounds_every_frame():
    rng = random.Random(11898)
    timer = FrameTimer(BitTiming(500_000))
    for n in range(9):
        for ext in (False, True):
            b = worst_case_bits(n, extended=ext)
            assert b.total_bits == dbc.frame_bits_worst_case(n, ext) and b.data_bits == 0
            for _ in range(N_OTHER):
                ident = rng.randrange(1 << (29 if ext else 11))
                assert timer.bits(ident, _payload(rng, n), ext, False, False, False, False, n).total_bits <= b.total_bits
    with pytest.raises(ValueError, match="FD frame carries"):
        worst_case_bits(10, fd=True)
    with pytest.raises(ValueError, match="0..8 bytes"):
        worst_case_bits(12)


def test_the_fd_rig_schedule_has_the_fd_frame_in_place_of_the_classical_one():
    classic = {f.name: f for f in rig_frames("FourWheel", 500_000, UNTIMED)}
    fd = {f.name: f for f in rig_frames("FourWheel", 500_000, UNTIMED, 2_000_000, fd=True)}
    assert set(fd) == set(classic) - {"AbsWheelStatus"} | {"AbsWheelStatusFd"}
    f = fd["AbsWheelStatusFd"]
    msg = dbc.message("AbsWheelStatusFd")
    assert f.frame_id == msg.frame_id and f.period_ns == round(dbc.cycle_time_s("AbsWheelStatusFd") * 1e9)
    assert f.tx_ns == TIMINGS[0].frame_ns(worst_case_bits(msg.length, fd=True, brs=dbc.bitrate_switch(msg.name)))
    for name, c in classic.items():  # Classical frames keep their C on the FD bus (nominal rate throughout)
        if name in fd:
            assert fd[name].tx_ns == c.tx_ns == dbc.frame_bits_worst_case(dbc.message(name).length) * 2000
    bounds = response_times(list(fd.values()), 2000.0)
    assert all(bounds[n] is not None for n in fd), bounds  # every busy period closes (load < 1 at every level)
    # at 1 Mbit/s with an 8 Mbit/s data phase every frame meets its deadline (its period)
    fast = rig_frames("FourWheel", 1_000_000, UNTIMED, 8_000_000, fd=True)
    bounds = response_times(fast, 1000.0)
    assert all(bounds[f.name] is not None and bounds[f.name] <= f.period_ns for f in fast), bounds


def test_a_lower_priority_fd_frame_blocks_with_its_own_length():
    """Mixed bus: 64 bytes without BRS is the longest frame, so a Classical frame of higher priority waits for
    it, at most once, then goes; with BRS (shorter than an 8-byte Classical frame at 8 Mbit/s) it blocks less."""
    t = BitTiming(500_000, 2_000_000)
    classic = CanFrame("hi", 0x100, 10_000_000, t.frame_ns(worst_case_bits(8)))
    for brs in (False, True):
        fd = CanFrame("fd", 0x200, 10_000_000, t.frame_ns(worst_case_bits(64, fd=True, brs=brs)))
        other = CanFrame("lo", 0x300, 10_000_000, t.frame_ns(worst_case_bits(8)))
        r = response_times([classic, fd, other], 2000.0)
        assert r["hi"] == max(fd.tx_ns, other.tx_ns) + classic.tx_ns
        assert r["fd"] == other.tx_ns + classic.tx_ns + fd.tx_ns
    assert t.frame_ns(worst_case_bits(64, fd=True)) > t.frame_ns(worst_case_bits(64, fd=True, brs=True))


def test_a_real_time_run_on_a_timed_fd_bus_stays_within_every_bound(tmp_path):
    text = resolve_scenario4w_path("paper_4w").read_text()
    sc = tmp_path / "paper_4w_fd.toml"
    sc.write_text(text.replace("[run]\n", "[run]\nmax_time_s = 1.5\n", 1) + "\n[can]\nfd = true\n")
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "run", str(sc), "--no-figures", "--bus",
                        "unixdgram:?bitrate=500k&data_bitrate=2M", "--out", str(out)],
                       capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr
    wire = json.loads((out / "summary.json").read_text())["bus_wire"]
    assert wire["wire"] == "delay" and wire["data_bitrate_bps"] == 2_000_000
    fid = f"{dbc.frame_id('AbsWheelStatusFd'):X}"
    assert wire["by_id"][fid]["frames"] > 100 and f"{dbc.frame_id('AbsWheelStatus'):X}" not in wire["by_id"]
    for k, row in wire["by_id"].items():
        assert row["rta_bound_ns"] is not None, k
        assert 0 < row["max_response_ns"] <= row["rta_bound_ns"], (k, row)
    assert wire["over_rta_bound"] == []
    n = len(wire["by_id"])
    assert f"frames over the schedulability bound: none (bound for {n} of {n})" in r.stdout, r.stdout


def _exact_worst(n: int, ext: bool, brs: bool, w_arb: float, w_data: float) -> tuple[float, int, bytes, bool]:
    """The true worst case over every identifier, ESI and payload of an FD data frame of ``n`` bytes: dynamic
    programming over the stuffing state (last bit, run length) through SOF..data, the fixed bits forced, each
    stuff bit weighted by its phase (``w_arb`` in SOF..BRS, ``w_data`` after), no stuff bit after the last data
    bit. Returns (weight, identifier, payload, esi) of a frame that reaches it, found by walking the choices back."""
    fixed = [0] + [None] * 11 + ([1, 1] + [None] * 18 if ext else []) + [0] + ([] if ext else [0]) + [1, 0, int(brs)]
    n_arb = len(fixed)
    bits = fixed + [None] + [None] * 4 + [None] * (8 * n)  # ESI, DLC (set below), data
    dlc = FD_LENGTHS.index(n)
    for i in range(4):
        bits[n_arb + 1 + i] = (dlc >> (3 - i)) & 1
    neg = float("-inf")
    # state: (last bit, run) -> best weight; back[i][state] = (previous state, bit chosen)
    best = {(0, 1): 0.0}
    back: list[dict] = [{(0, 1): (None, 0)}]
    for i in range(1, len(bits)):
        nxt: dict = {}
        step: dict = {}
        for (last, run), w in best.items():
            for b in ((bits[i],) if bits[i] is not None else (0, 1)):
                r = run + 1 if b == last else 1
                gain, state = 0.0, (b, r)
                if r == 5 and i < len(bits) - 1:  # stuffed: the complement starts the next run
                    gain = w_arb if i < n_arb - 1 else w_data
                    state = (1 - b, 1)
                if w + gain > nxt.get(state, neg):
                    nxt[state] = w + gain
                    step[state] = ((last, run), b)
        best, back = nxt, back + [step]
    state = max(best, key=best.get)
    weight = best[state]
    chosen = []
    for i in range(len(bits) - 1, 0, -1):
        state, b = back[i][state]
        chosen.append(b)
    seq = [0] + chosen[::-1]
    if ext:
        ident = (int("".join(map(str, seq[1:12])), 2) << 18) | int("".join(map(str, seq[14:32])), 2)
    else:
        ident = int("".join(map(str, seq[1:12])), 2)
    data_bits = seq[n_arb + 5:]
    data = bytes(int("".join(map(str, data_bits[8 * k:8 * k + 8])), 2) for k in range(n))
    return weight, ident, data, bool(seq[n_arb])


def test_the_fd_worst_case_is_at_or_above_the_exact_one():
    """The true longest frame of each FD length and format, found by search over all of them (not sampled), is
    one ``frame_bits`` counts as such, and the bound is at or above it in bits and in time, by at most the 3
    stuff bits the fixed header bits (RRS, IDE, FDF, res, BRS, DLC) rule out (1..3 by length and format)."""
    for n in FD_LENGTHS:
        for ext in (False, True):
            for brs in (False, True):
                bound = worst_case_bits(n, extended=ext, fd=True, brs=brs)
                stuff, ident, data, esi = _exact_worst(n, ext, brs, 1.0, 1.0)
                got = frame_bits(ident, data, extended=ext, fd=True, brs=brs, esi=esi)
                assert got.stuff_bits == stuff, (n, ext, brs)
                assert got.total_bits <= bound.total_bits <= got.total_bits + 3, (n, ext, brs, got, bound)
                for t in TIMINGS:
                    tn, td = 1e9 / t.bitrate_bps, 1e9 / t.data_bitrate_bps
                    _, ident, data, esi = _exact_worst(n, ext, brs, tn, td if brs else tn)
                    slow = frame_bits(ident, data, extended=ext, fd=True, brs=brs, esi=esi)
                    assert t.frame_ns(slow) <= t.frame_ns(bound), (n, ext, brs, t)
