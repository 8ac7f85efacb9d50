"""The compiled codec is bit-exact with cantools + cantools.autosar (ecu.comms.reference_codec), rejects included.

Two parts: hypothesis for the structured cases (values at and beyond the ranges, NaN/inf, rounding midpoints,
raw payloads with and without a valid CRC, wrong DLC/ID/frame type), and a seeded bulk loop of 10^5 signal
sets and 10^5 raw payloads per frame (the count the issue asks for; hypothesis would take minutes for it).
Compared: payload bytes and message fields, exception type on a refused value, and the decode result (every
field's type and repr, so 0.0 vs -0.0 and int vs float count) or the reject reason; alive-counter trackers fed
the same frames end in the same state.
"""

from __future__ import annotations

import math
import random
import struct
import zlib

import can
import cantools
import crccheck
import pytest
from cantools.autosar.end_to_end import apply_profile2_crc, compute_profile2_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu.comms import codec, compiled, dbc
from ecu.comms.reference_codec import CantoolsFrameCodec

FRAMES = codec.frame_names()
BULK_N = 100_000


def _encode(c, values):
    try:
        m = c.encode(values)
    except Exception as exc:  # noqa: BLE001 - the type is what is compared
        return ("raise", type(exc))
    return ("ok", bytes(m.data), m.arbitration_id, m.is_extended_id, m.dlc, m.is_rx, m.is_remote_frame, m.is_fd,
            m.bitrate_switch)


def _fingerprint(result):
    if type(result) is codec.RejectReason:
        return ("reject", result)
    return ("ok", type(result), tuple((type(v), repr(v)) for v in result))


def _signal(name, sig):
    return dbc.message(name).get_signal_by_name(sig)


def _range(s):
    lo = s.minimum if s.minimum is not None else -1e6
    hi = s.maximum if s.maximum is not None else 1e6
    return lo, hi


# ------------------------------------------------------------------------------------------------ CRC
def test_crc_table_matches_crccheck_and_autosar():
    assert compiled.crc8_h2f(b"123456789") == 0xDF  # CRC-8/H2F check value (AUTOSAR SWS CRC)
    ref = crccheck.crc.Crc8Autosar()
    for b in range(256):
        assert compiled.crc8_h2f(bytes([b])) == ref.calc(bytes([b]))
    rnd = random.Random(7)
    for _ in range(2000):
        payload = bytes(rnd.getrandbits(8) for _ in range(8))
        did = rnd.getrandbits(8)
        assert compiled.profile2_crc(payload, did) == compute_profile2_crc(payload, did)


# ------------------------------------------------------------------------------------------------ hypothesis
def _value_strategy(name, field, sig, kind):
    s = _signal(name, sig)
    lo, hi = _range(s)
    span = hi - lo
    if kind == codec.PHYS:
        raws = st.integers(min_value=-2, max_value=(1 << min(s.length, 24)) + 2)
        midpoints = raws.map(lambda r: (r + 0.5) * s.scale + s.offset)  # banker's rounding cases
        exact = raws.map(lambda r: r * s.scale + s.offset)
        return st.one_of(st.floats(lo - 0.1 * span, hi + 0.1 * span), midpoints, exact,
                         st.sampled_from([lo, hi, 0.0, -0.0, math.nan, math.inf, -math.inf]),
                         st.integers(int(lo) - 2, int(hi) + 2), st.floats(allow_nan=True))
    if kind == codec.BOOL:
        return st.one_of(st.booleans(), st.integers(-1, 3))
    if kind == codec.ENUM:
        return st.one_of(st.integers(int(lo) - 2, int(hi) + 2), st.sampled_from([1.0, 1.5, math.nan, -0.0]))
    return st.one_of(st.integers(-3, 4 << s.length), st.sampled_from([2.0, 2.5, math.inf]))


def _values_strategy(name):
    return st.tuples(*(_value_strategy(name, f, sig, kind) for f, sig, kind, _ in codec.layouts()[name][1]))


@pytest.mark.parametrize("name", FRAMES)
def test_encode_matches_cantools_hypothesis(name):
    c, r = codec.frame_codec(name), CantoolsFrameCodec(name)

    @settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(_values_strategy(name))
    def check(values):
        a, b = _encode(c, values), _encode(r, values)
        assert a == b, values
        if a[0] == "ok":
            m = c.encode(values)
            assert _fingerprint(c.decode(m)) == _fingerprint(r.decode(m))

    check()


def _frame_strategy(name):
    c = codec.frame_codec(name)
    cfg = c.e2e
    payload = st.binary(min_size=0, max_size=9)

    def build(args):
        data, with_crc, arb, ext, remote, error, dlc_delta = args
        if with_crc and cfg is not None and len(data) >= 2:
            data = bytes(apply_profile2_crc(data, cfg.data_ids[data[1] & 0x0F]))
        return can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=remote, is_error_frame=error,
                           dlc=max(0, len(data) + dlc_delta), data=data)

    return st.tuples(
        st.one_of(payload, st.binary(min_size=c.length, max_size=c.length)),
        st.booleans(),
        st.sampled_from([c.frame_id, c.frame_id, c.frame_id, c.frame_id + 1, 0]),
        st.sampled_from([False, False, False, True]),
        st.sampled_from([False] * 9 + [True]),
        st.sampled_from([False] * 9 + [True]),
        st.sampled_from([0] * 9 + [1, -1]),
    ).map(build)


@pytest.mark.parametrize("name", FRAMES)
def test_decode_matches_cantools_hypothesis(name):
    c, r = codec.frame_codec(name), CantoolsFrameCodec(name)

    @settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(_frame_strategy(name))
    def check(msg):
        assert _fingerprint(c.decode(msg)) == _fingerprint(r.decode(msg)), msg

    check()


def test_decode_never_raises_on_garbage():
    for name in FRAMES:
        c = codec.frame_codec(name)
        for junk in (None, 3, "x", object(), can.Message(data=None)):
            assert isinstance(c.decode(junk), codec.RejectReason)


# ------------------------------------------------------------------------------------------------ bulk
def _bulk_value_makers(name, rnd):
    makers = []
    for _, sig, kind, _ in codec.layouts()[name][1]:
        s = _signal(name, sig)
        lo, hi = _range(s)
        span = hi - lo
        if kind == codec.PHYS:
            def mk(lo=lo, hi=hi, span=span, s=s):
                u = rnd.random()
                if u < 0.80:
                    return lo + rnd.random() * span
                if u < 0.90:  # rounding midpoint
                    return (rnd.randrange(0, 1 << min(s.length, 30)) + 0.5) * s.scale + s.offset
                if u < 0.97:
                    return lo - 0.2 * span + rnd.random() * 1.4 * span
                return rnd.choice((lo, hi, -0.0, math.nan, math.inf, -math.inf))
        elif kind == codec.BOOL:
            def mk():
                return rnd.choice((True, False, 0, 1, 2))
        elif kind == codec.ENUM:
            def mk(lo=int(lo), hi=int(hi)):
                return rnd.randint(lo, hi) if rnd.random() < 0.97 else rnd.choice((lo - 1, hi + 1, 1.5, math.nan))
        else:
            def mk(mod=1 << s.length):
                return rnd.randrange(0, 3 * mod) if rnd.random() < 0.99 else rnd.choice((-1, 2.5))
        makers.append(mk)
    return makers


@pytest.mark.parametrize("name", FRAMES)
def test_bulk_signal_sets_and_raw_payloads(name):
    """10^5 seeded signal sets (encode) and 10^5 raw payloads (decode, with trackers on E2E frames)."""
    rnd = random.Random(zlib.crc32(name.encode()))
    c, r = codec.frame_codec(name), CantoolsFrameCodec(name)
    makers = _bulk_value_makers(name, rnd)
    refused = 0
    for _ in range(BULK_N):
        values = tuple(mk() for mk in makers)
        a, b = _encode(c, values), _encode(r, values)
        assert a == b, values
        refused += a[0] == "raise"
    # both the refusals and the encodes were exercised (a 32-field FD frame refuses a third of its random sets)
    assert 0 < refused < BULK_N // 2
    cfg = c.e2e
    ta = tb = None
    if cfg is not None:
        ta, tb = codec.CounterTracker.for_frame(name), codec.CounterTracker.for_frame(name)
    fid, length = c.frame_id, c.length
    getrandbits = rnd.getrandbits
    rejects: dict = {}
    for i in range(BULK_N):
        data = getrandbits(8 * length).to_bytes(length, "little")
        u = i % 16
        if cfg is not None and u < 10:  # valid CRC (by cantools.autosar), to reach the checks after it
            data = bytes(apply_profile2_crc(data, cfg.data_ids[data[1] & 0x0F]))
        if u == 15:
            data = data[: getrandbits(3)]
        msg = can.Message(arbitration_id=fid if u != 14 else fid ^ 1, is_extended_id=False, dlc=len(data),
                          data=data)
        fa, fb = _fingerprint(c.decode(msg, ta)), _fingerprint(r.decode(msg, tb))
        assert fa == fb, (name, data.hex())
        rejects[fa[1] if fa[0] == "reject" else "ok"] = rejects.get(fa[1] if fa[0] == "reject" else "ok", 0) + 1
    if ta is not None:
        assert (ta.last, ta.accepted, ta.lost, ta.repeated, ta.skipped) == \
               (tb.last, tb.accepted, tb.lost, tb.repeated, tb.skipped)
    # the bulk reached accepted frames and the reject paths, not just one of them
    assert rejects.get("ok", 0) > 0 and codec.RejectReason.BAD_DLC in rejects and \
        codec.RejectReason.UNKNOWN_ID in rejects, rejects


# ------------------------------------------------------------------------------------------------ generic
_SYNTH_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 100 Mixed: 8 A
 SG_ BeU12 : 7|12@0+ (0.5,-10) [-10|2037.5] "" B
 SG_ BeS9 : 27|9@0- (1,0) [-256|255] "" B
 SG_ LeS7 : 40|7@1- (0.25,1) [-15|16.75] "" B
 SG_ LeU9 : 47|9@1+ (4,0) [0|2044] "" B
 SG_ LeBit : 56|1@1+ (1,0) [0|1] "" B
BO_ 101 Floats: 8 A
 SG_ BeF32 : 7|32@0- (1,0) [-3e38|3e38] "" B
 SG_ LeF32 : 32|32@1- (2,1) [-1e30|1e30] "" B
SIG_VALTYPE_ 101 BeF32 : 1;
SIG_VALTYPE_ 101 LeF32 : 1;
"""


def test_big_endian_signed_and_float_layouts_match_cantools(tmp_path):
    """The generator handles Motorola order, signed raw values and float32, which abs.dbc does not use."""
    path = tmp_path / "synth.dbc"
    path.write_text(_SYNTH_DBC)
    db = cantools.database.load_file(str(path), strict=True)
    rnd = random.Random(3)
    reasons = {x.name: x for x in codec.RejectReason}
    for msg in db.messages:
        fields = tuple(compiled.FieldSpec(s.name.lower(), s.name, compiled.PHYS, None) for s in msg.signals)
        tup = tuple  # decoded values as a plain tuple
        cf = compiled.compile_frame(msg, fields, tup, None, reasons, codec._new_message)
        for _ in range(20000):
            vals = []
            for s in msg.signals:
                lo, hi = s.minimum, s.maximum
                vals.append(lo + rnd.random() * (hi - lo) if rnd.random() < 0.9 else rnd.choice((lo, hi, -0.0)))
            sat = {s.name: min(max(v, s.minimum), s.maximum) for s, v in zip(msg.signals, vals)}
            ref = msg.encode(sat, scaling=True, padding=False, strict=False)
            assert bytes(cf.encode(tuple(vals)).data) == ref, (msg.name, vals)
            data = rnd.getrandbits(64).to_bytes(8, "little")
            got = cf.decode(can.Message(arbitration_id=msg.frame_id, is_extended_id=False, data=data))
            dec = msg.decode(data, decode_choices=False, scaling=True)
            expect = None
            for s in msg.signals:
                v = dec[s.name]
                if s.is_float and not math.isfinite(v):
                    expect = codec.RejectReason.NON_FINITE
                    break
                tol = abs(s.scale) * 1e-6
                if v < s.minimum - tol or v > s.maximum + tol:
                    expect = codec.RejectReason.OUT_OF_RANGE
                    break
            if expect is None:
                expect = tuple(dec[s.name] for s in msg.signals)
                assert [(type(a), repr(a)) for a in got] == [(type(b), repr(b)) for b in expect], data.hex()
            else:
                assert got == expect, data.hex()
    assert struct.calcsize("<f") == 4
