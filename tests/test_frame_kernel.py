"""The C codec (ecu/comms/_native/frame_kernel.c) against the generated Python functions it is derived with
(``FrameCodec.py_encode`` / ``py_decode``, themselves bit-exact with cantools: tests/test_codec_compiled.py, which
runs through the C codec wherever it is built): the same bytes, values, types, rejects and errors, on the C path
and on every hand-over to the Python functions (odd value types, refused values, malformed messages, a tracker
that raises); the tracker is consulted exactly once per frame either way."""

from __future__ import annotations

import enum
import math
import os
import random
import shutil
import sysconfig

import can
import pytest

from ecu.comms import codec

native = pytest.mark.skipif(codec.KERNEL != "compiled", reason="the C codec was not built here")
HOT = ("WheelSpeed", "BrakeCmd", "EcuStatus", "EcuTiming", "EcuRxDiag", "LockstepTick")
#: the frames compared path by path: the loops' own, and the CAN FD frame (32 bytes, 32 fields: read and written
#: field by field, not as one 64-bit word)
C_FRAMES = HOT + ("AbsWheelStatusFd",)


def _enc(f, values):
    try:
        m = f(values)
    except Exception as exc:  # noqa: BLE001 - type and message are compared
        return ("raise", type(exc), str(exc))
    return ("ok", type(m), bytes(m.data), m.arbitration_id, m.is_extended_id, m.dlc, m.is_rx, m.is_remote_frame,
            m.is_error_frame, m.is_fd, m.channel, m.timestamp, m.bitrate_switch, m.error_state_indicator,
            type(m.data))


def _dec(f, *args):
    try:
        r = f(*args)
    except Exception as exc:  # noqa: BLE001
        return ("raise", type(exc), str(exc))
    if isinstance(r, codec.RejectReason):
        return ("reject", r)
    return ("ok", type(r), tuple((type(v), repr(v)) for v in r))


def test_the_kernel_is_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine: the codec runs its generated Python functions")
    if os.environ.get("ABS_HIL_KERNELS") == "python":
        pytest.skip("ABS_HIL_KERNELS=python: the Python reference was asked for")
    assert codec.KERNEL == "compiled"
    for name in HOT:  # the frames of the real-time and lockstep loops all run in C
        c = codec.frame_codec(name)
        assert c.native == "", (name, c.native)
        assert type(c.encode).__name__ == "builtin_function_or_method"
    assert codec.frame_codec("EcuModelDebug").native  # multiplexed: Python, and it says why
    fd = codec.frame_codec("AbsWheelStatusFd")  # the CAN FD frame too: its 32 bytes, is_fd and bitrate switch
    assert fd.native == "" and type(fd.encode).__name__ == "builtin_function_or_method"
    m = fd.encode(tuple(0.0 if k == codec.PHYS else 0 for _, _, k, _ in fd.layout))
    assert (m.is_fd, m.bitrate_switch, m.dlc, len(m.data)) == (True, True, 32, 32)
    assert codec.frame_codec("EcuSwitchEvent").native


class _Mode(enum.IntEnum):
    A = 1


class _Flag(enum.IntFlag):
    B = 2


class _Odd(int):
    """An int whose conversions are not int's: the C codec must leave it to the Python one."""

    def __int__(self):
        return 0

    def __float__(self):
        return 0.5


class _Msg(can.Message):
    __slots__ = ()


def _value_sets(name, rnd):
    """Plain values (the C path) and every kind of value it hands over."""
    c = codec.frame_codec(name)
    out = []
    for _ in range(3000):
        vals = []
        for _, sig, kind, _ in c.layout:
            s = c.message.get_signal_by_name(sig)
            lo = s.minimum if s.minimum is not None else -1e6
            hi = s.maximum if s.maximum is not None else 1e6
            u = rnd.random()
            if kind == codec.PHYS:
                v = lo + rnd.random() * (hi - lo) if u < 0.8 else rnd.choice(
                    (lo - 1.0, hi + 1.0, -0.0, math.nan, math.inf, int(lo), (rnd.randrange(0, 1000) + 0.5) * s.scale,
                     True, _Mode.A, _Odd(3), 2**60, "x", None))
            elif kind == codec.BOOL:
                v = rnd.choice((True, False, 0, 1, 2, -1, 0.0, 1.5, "", [1], None, _Mode.A, _Odd(0), _Flag.B))
            elif kind == codec.ENUM:
                v = rnd.randint(int(lo), int(hi)) if u < 0.8 else rnd.choice(
                    (int(lo) - 1, int(hi) + 1, 1.0, 1.5, math.nan, _Mode.A, _Flag.B, _Odd(1), True, 2**70, "1"))
            else:
                v = rnd.randrange(0, 3 << s.length) if u < 0.8 else rnd.choice((-1, 2.5, 2.0, True, 2**70, None, _Mode.A,
                                                                                 _Odd(5), 2**53 + 1))
            vals.append(v)
        out.append(tuple(vals))
        if rnd.random() < 0.05:
            out.append(list(vals))
        if rnd.random() < 0.02:
            out.append(tuple(vals[:-1]))
    return out


@native
@pytest.mark.parametrize("name", C_FRAMES)
def test_encode_is_the_python_codecs(name):
    c = codec.frame_codec(name)
    rnd = random.Random(name)
    paths = set()
    for values in _value_sets(name, rnd):
        a, b = _enc(c.encode, values), _enc(c.py_encode, values)
        assert a == b, values
        paths.add(a[0])
    assert paths == {"ok", "raise"}
    assert _enc(c.encode, iter([0] * len(c.fields))) == _enc(c.py_encode, iter([0] * len(c.fields)))


@native
def test_enum_and_int_values_take_the_c_path():
    """What the ECU and a user's test pass (an EcuMode, an int for a physical value) is encoded in C: the Python
    function is not called for it."""
    c = codec.frame_codec("BrakeCmd")
    calls = []
    frame = codec._frame_kernel.Frame  # noqa: SLF001 - a second Frame on a spy, same tables as the codec's
    from ecu.comms import compiled, e2e

    tables, _ = compiled.native_tables(c.message, c.layout, compiled.E2ESpec(c.e2e.data_ids, 1), e2e.CRC_SIGNAL)
    spy = frame(c.frame_id, False, c.length, tables, tuple(c.e2e.data_ids), lambda v: calls.append(v) or
                c.py_encode(v), c.py_decode, can.Message, c.tuple_cls,
                tuple(codec.RejectReason[r] for r in ("UNKNOWN_ID", "DECODE_ERROR", "BAD_DLC", "BAD_CRC",
                                                     "OUT_OF_RANGE")))
    for values in ((987.6, True, codec.EcuMode.ACTIVE, 9, 4, True), (1000, 1, 2, 3, 4, 0)):
        assert _enc(spy.encode, values) == _enc(c.py_encode, values)
    assert calls == []
    with pytest.raises(ValueError, match="expected 0..2, got 7"):  # out of range: the Python function refuses it
        spy.encode((987.6, True, 7, 9, 4, True))
    assert len(calls) == 1


@native
@pytest.mark.parametrize("name", C_FRAMES)
def test_decode_is_the_python_codecs_with_the_tracker_called_once(name):
    c = codec.frame_codec(name)
    rnd = random.Random(name + "d")
    with_e2e = c.e2e is not None
    ta, tb = (codec.CounterTracker.for_frame(name), codec.CounterTracker.for_frame(name)) if with_e2e else (None,
                                                                                                           None)
    seen = set()
    for i in range(20000):
        vals = _value_sets(name, rnd)[0] if i % 500 == 0 else None
        try:
            good = c.py_encode(vals) if vals is not None else None
        except (ValueError, TypeError, OverflowError):
            good = None
        data = bytes(good.data) if good is not None else rnd.getrandbits(8 * c.length).to_bytes(c.length, "little")
        if with_e2e and i % 3:
            data = bytes(c.py_encode(tuple(0 if k != codec.PHYS else 0.0 for _, _, k, _ in c.layout)).data[:1]) + \
                data[1:] if i % 7 == 0 else data
        u = i % 20
        kw = dict(arbitration_id=c.frame_id if u != 1 else c.frame_id + 1, is_extended_id=u == 2,
                  is_remote_frame=u == 3, is_error_frame=u == 4, dlc=c.length if u != 5 else c.length - 1,
                  data=data if u != 6 else data[:-1])
        msg = (_Msg if u == 7 else can.Message)(**kw)
        if u == 8:
            msg.data = bytes(msg.data)
        elif u == 9:
            msg.data = memoryview(bytes(msg.data))
        elif u == 10:
            msg.arbitration_id = float(msg.arbitration_id)
        elif u == 11:
            msg.is_extended_id = 0
        args_a, args_b = ((msg, ta), (msg, tb)) if with_e2e and u != 12 else ((msg,), (msg,))
        a, b = _dec(c.decode, *args_a), _dec(c.py_decode, *args_b)
        assert a == b, (name, i, data.hex())
        seen.add(a[1] if a[0] == "reject" else a[0])
    assert "ok" in seen and codec.RejectReason.UNKNOWN_ID in seen and codec.RejectReason.BAD_DLC in seen
    if with_e2e:
        assert codec.RejectReason.BAD_CRC in seen
        assert (ta.last, ta.accepted, ta.lost, ta.repeated, ta.skipped) == \
               (tb.last, tb.accepted, tb.lost, tb.repeated, tb.skipped)
        assert ta.accepted > 0


class _Raising:
    def __init__(self, exc):
        self.exc, self.calls = exc, 0

    def check(self, counter):
        self.calls += 1
        raise self.exc


@native
def test_a_tracker_that_raises_is_mapped_as_the_python_decode_maps_it():
    c = codec.frame_codec("WheelSpeed")
    msg = c.py_encode((10.0, 5.0, 100.0, True, 3))
    for exc, mapped in ((ValueError("x"), True), (IndexError("x"), True), (RuntimeError("x"), False),
                        (KeyError("x"), False)):
        ta, tb = _Raising(exc), _Raising(exc)
        a, b = _dec(c.decode, msg, ta), _dec(c.py_decode, msg, tb)
        assert a == b and ta.calls == tb.calls == 1
        assert (a == ("reject", codec.RejectReason.DECODE_ERROR)) == mapped


@native
def test_a_rejected_frame_never_raises_and_a_decoded_one_is_the_value_tuple():
    c = codec.frame_codec("BrakeCmd")
    m = c.encode((812.3, True, 1, 5, 9, True))
    r = c.decode(m)
    assert type(r) is codec.BrakeCmd and r.ecu_mode is codec.EcuMode.ACTIVE and abs(r.brake_torque_cmd_nm - 812.3) < 0.05
    assert repr(r) == repr(c.py_decode(m))
    for junk in (None, 3, object(), "frame", can.Message(data=b"")):
        assert isinstance(c.decode(junk), codec.RejectReason)
    with pytest.raises(TypeError):
        c.decode()
