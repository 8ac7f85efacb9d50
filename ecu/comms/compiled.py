"""Compiled frame codec: per-frame encode/decode functions generated at load time from the cantools Database.

For every frame, the layout (start bit, length, byte order, signedness, float), the scaling (scale, offset and
which of cantools' conversion rules applies), the range, the multiplexer ids and the value tables are read from
the cantools ``Message`` / ``Signal`` objects once; they are written as constants into the Python source of two
straight-line functions, which are ``exec``-compiled. No offset is written by hand and the hot path calls no
cantools: one ``int.from_bytes`` / ``int.to_bytes``, shifts and masks, the scaling arithmetic in the same order
cantools uses (so results are bit-identical, see tests/test_codec_compiled.py), and a 256-entry table CRC.

E2E profile 2 CRC: CRC-8/H2F (AUTOSAR ``Crc_CalculateCRC8H2F``: poly 0x2F, init 0xFF, xor-out 0xFF, not
reflected) over bytes 1..n-1 then ``DataIDList[counter]``, as ``cantools.autosar.compute_profile2_crc`` computes
it with crccheck's ``Crc8Autosar``.

``python -m ecu.comms.codec FRAME`` prints the generated source of one frame (the codec builds the frames; a
``main`` here would import it back: an import cycle).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from math import isfinite
from typing import Any, NamedTuple

import can
from cantools.database.can import Message, Signal
from cantools.database.conversion import BaseConversion, IdentityConversion, LinearIntegerConversion

# Signal policies (same constants as ecu.comms.codec).
PHYS, BOOL, ENUM, ROLL = "phys", "bool", "enum", "roll"

_CRC8_H2F_POLY = 0x2F


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: CRC-8/H2F lookup table (MSB first, poly 0x2F).
CRC8_H2F_TABLE = _crc8_table(_CRC8_H2F_POLY)


def crc8_h2f(data: Iterable[int], init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """CRC-8/H2F of ``data`` (check value of b"123456789" is 0xDF)."""
    t = CRC8_H2F_TABLE
    crc = init
    for b in data:
        crc = t[crc ^ b]
    return crc ^ xor_out


def profile2_crc(payload: Sequence[int], data_id: int) -> int:
    """AUTOSAR E2E profile 2 CRC of ``payload`` (bytes 1..n-1, then ``data_id``)."""
    t = CRC8_H2F_TABLE
    crc = 0xFF
    for i in range(1, len(payload)):
        crc = t[crc ^ payload[i]]
    return t[crc ^ data_id] ^ 0xFF


class FieldSpec(NamedTuple):
    """One codec field: Python name, DBC signal, encode policy, decode conversion (None, bool or an enum)."""

    field: str
    signal: str
    kind: str
    conv: Callable[[Any], Any] | None


class E2ESpec(NamedTuple):
    data_ids: tuple[int, ...]
    counter_byte: int  # profile 2: byte 1, low nibble


class Compiled(NamedTuple):
    encode: Callable[[Sequence[Any]], can.Message]  # values tuple -> can.Message
    decode: Callable[..., Any]  # (msg, tracker) -> tuple_cls instance | RejectReason
    source: str


def _conversion_kind(sig: Signal) -> tuple[str, float, float]:
    """Which of cantools' scaling rules applies to ``sig`` (BaseConversion.factory, without choices)."""
    conv = BaseConversion.factory(scale=sig.scale, offset=sig.offset, choices=None, is_float=sig.is_float)
    if isinstance(conv, IdentityConversion):
        return "identity", 1, 0
    if isinstance(conv, LinearIntegerConversion):
        return "linint", conv.scale, conv.offset
    return "linear", conv.scale, conv.offset


def _network_start(sig: Signal) -> int:
    """Bit index counted from the MSB of byte 0 (cantools' sawtooth -> network numbering, big endian)."""
    return 8 * (sig.start // 8) + (7 - (sig.start % 8))


class _Gen:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.ns: dict[str, object] = {}
        self._n = 0

    def const(self, value: object, hint: str = "K") -> str:
        for k, v in self.ns.items():
            if v is value and k.startswith(hint):
                return k
        self._n += 1
        name = f"{hint}{self._n}"
        self.ns[name] = value
        return name

    def emit(self, indent: int, text: str) -> None:
        self.lines.append("    " * indent + text)


def compile_frame(message: Message, fields: tuple[FieldSpec, ...], tuple_cls: type, e2e: E2ESpec | None,
                  reasons: Mapping[str, object], message_factory: Callable[..., can.Message], crc_signal: str | None = None) -> Compiled:
    """Generate encode/decode for one cantools ``message``.

    ``fields``: the codec's fields in NamedTuple order (every signal of the frame except the E2E CRC, which is
    computed). ``reasons``: RejectReason members by name. ``message_factory``: builds the ``can.Message``.
    Semantics are those of ``ecu.comms.reference_codec.CantoolsFrameCodec`` (encode policy, AUTOSAR check
    order, cantools' decode), which the tests compare against.
    """
    signals = {s.name: s for s in message.signals}
    length = message.length
    nbits = 8 * length
    name = message.name
    for s in message.signals:
        if s.multiplexer_signal is not None and signals[s.multiplexer_signal].multiplexer_signal is not None:
            raise ValueError(f"{name}: nested multiplexing ({s.name}) is not supported by the compiled codec")
        if s.is_float and s.length not in (16, 32, 64):
            raise ValueError(f"{name}.{s.name}: float signal of {s.length} bits")
    g = _Gen()
    g.ns.update({"isfinite": isfinite, "_msg": message_factory, "_new": tuple.__new__, "_cls": tuple_cls,
                 "T": CRC8_H2F_TABLE, "OverflowError": OverflowError})
    for rname, rv in reasons.items():
        g.ns[f"R_{rname}"] = rv
    float_fmt = {16: "e", 32: "f", 64: "d"}
    structs: dict[str, tuple[str, str]] = {}
    for s in message.signals:
        if s.is_float:
            fmt = "<" + float_fmt[s.length]
            structs[s.name] = (g.const(struct.Struct(fmt).pack, "PK"), g.const(struct.Struct(fmt).unpack, "UP"))
    any_be = any(s.byte_order == "big_endian" for s in message.signals)
    any_le = any(s.byte_order != "big_endian" for s in message.signals)

    def position(s: Signal) -> int:
        """Shift of the signal's LSB in the little-endian (Intel) or big-endian (Motorola) payload integer."""
        if s.byte_order == "big_endian":
            return nbits - (_network_start(s) + s.length)
        return s.start

    # ------------------------------------------------------------------------------------------ encode
    g.emit(0, "def encode(values):")
    g.emit(1, f"if len(values) != {len(fields)}:")
    msg_len = f"{name}: expected {len(fields)} values {tuple(f.field for f in fields)}, got "
    g.emit(2, f"raise TypeError({msg_len!r} + str(len(values)))")
    vs = [f"v{i}" for i in range(len(fields))]
    g.emit(1, (", ".join(vs) + ("," if len(vs) == 1 else "")) + " = values")
    raw_names: dict[str, str] = {}
    provably_in_range: set[str] = set()  # bool / rolling count: 0..2**length-1 by construction
    for i, f in enumerate(fields):
        s = signals[f.signal]
        v = vs[i]
        lo, hi = _signal_range(s)
        where = f"{name}.{f.signal} ({f.field})"
        if f.kind == PHYS:
            g.emit(1, f"if not isfinite({v}):")
            g.emit(2, f"raise ValueError({where + ': expected a finite number, got '!r} + repr({v}))")
            klo, khi = g.const(lo), g.const(hi)
            g.emit(1, f"if {v} < {klo}:")
            g.emit(2, f"{v} = {klo}")
            g.emit(1, f"elif {v} > {khi}:")
            g.emit(2, f"{v} = {khi}")
        elif f.kind == BOOL:
            g.emit(1, f"{v} = 1 if {v} else 0")
        else:
            g.emit(1, f"if not isfinite({v}) or {v} != int({v}):")
            g.emit(2, f"raise ValueError({where + ': expected an integer, got '!r} + repr({v}))")
            g.emit(1, f"{v} = int({v})")
            if f.kind == ROLL:
                g.emit(1, f"if {v} < 0:")
                g.emit(2, f"raise ValueError({where + ': expected a count >= 0, got '!r} + str({v}))")
                g.emit(1, f"{v} %= {1 << s.length}")
            else:
                klo, khi = g.const(lo), g.const(hi)
                g.emit(1, f"if not {klo} <= {v} <= {khi}:")
                g.emit(2, f"raise ValueError({where!r} + ': expected ' + format({klo}, 'g') + '..' + "
                          f"format({khi}, 'g') + ', got ' + str({v}))")
        if f.kind != PHYS and not s.is_float and _conversion_kind(s)[0] == "identity":
            raw_names[f.signal] = v  # already an int: cantools' round(v) is v
            provably_in_range.add(s.name) if f.kind in (BOOL, ROLL) and not s.is_signed else None
        else:
            raw_names[f.signal] = _emit_scaled_to_raw(g, s, v, f"r{i}", structs)
    # every signal packed (CRC as 0: written afterwards)
    le_terms: list[str] = []
    be_terms: list[str] = []
    for s in message.signals:
        if s.name not in raw_names:
            if s.name != crc_signal:
                raise ValueError(f"{name}: signal {s.name} has no codec field")
            continue
        r = raw_names[s.name]
        mask = (1 << s.length) - 1
        if not s.is_float and s.name not in provably_in_range:
            if s.is_signed:
                g.emit(1, f"if not {-(1 << (s.length - 1))} <= {r} <= {(1 << (s.length - 1)) - 1}:")
                g.emit(2, f"raise OverflowError('Signed integer value ' + str({r}) + ' out of range.')")
                g.emit(1, f"{r} &= {mask}")
            else:
                g.emit(1, f"if not 0 <= {r} <= {mask}:")
                g.emit(2, f"raise OverflowError('Unsigned integer value ' + str({r}) + ' out of range.')")
        term = f"({r} << {position(s)})" if position(s) else r
        (be_terms if s.byte_order == "big_endian" else le_terms).append(term)
    parts = []
    if le_terms:
        parts.append(f"bytearray(({' | '.join(le_terms)}).to_bytes({length}, 'little'))")
    if be_terms:
        parts.append(f"bytearray(({' | '.join(be_terms)}).to_bytes({length}, 'big'))")
    if len(parts) == 2:
        g.emit(1, f"d = bytearray((int.from_bytes({parts[0]}, 'little') | int.from_bytes({parts[1]}, 'little'))"
                  f".to_bytes({length}, 'little'))")
    elif parts:
        g.emit(1, f"d = {parts[0]}")
    else:
        g.emit(1, f"d = bytearray({length})")
    if e2e is not None:
        ids = g.const(tuple(e2e.data_ids), "IDS")
        g.emit(1, _crc_expr("d", length, ids, e2e.counter_byte, "c"))
        g.emit(1, "d[0] = c ^ 255")
    g.emit(1, f"return _msg({message.frame_id}, {bool(message.is_extended_frame)}, False, {length}, d)")
    g.emit(0, "")

    # ------------------------------------------------------------------------------------------ decode
    g.emit(0, "def decode(msg, tracker=None):")
    g.emit(1, "try:")
    ext = "not msg.is_extended_id" if message.is_extended_frame else "msg.is_extended_id"
    g.emit(2, f"if msg.arbitration_id != {message.frame_id} or {ext}:")
    g.emit(3, "return R_UNKNOWN_ID")
    g.emit(2, "if msg.is_remote_frame or msg.is_error_frame:")
    g.emit(3, "return R_DECODE_ERROR")
    g.emit(2, "d = msg.data")
    g.emit(2, f"if msg.dlc != {length} or len(d) != {length}:")
    g.emit(3, "return R_BAD_DLC")
    if e2e is not None:
        ids = g.const(tuple(e2e.data_ids), "IDS")
        g.emit(2, _crc_expr("d", length, ids, e2e.counter_byte, "c"))
        g.emit(2, "if c ^ 255 != d[0]:")
        g.emit(3, "return R_BAD_CRC")
        g.emit(2, "if tracker is not None:")
        g.emit(3, f"reason = tracker.check(d[{e2e.counter_byte}] & 15)")
        g.emit(3, "if reason is not None:")
        g.emit(4, "return reason")
    if any_le:
        g.emit(2, "w = int.from_bytes(d, 'little')")
    if any_be:
        g.emit(2, "wb = int.from_bytes(d, 'big')")

    def extract(s: Signal, target: str, indent: int) -> None:
        word = "wb" if s.byte_order == "big_endian" else "w"
        pos = position(s)
        mask = (1 << s.length) - 1
        expr = f"({word} >> {pos}) & {mask}" if pos else f"{word} & {mask}"
        if s.is_float:
            _, up = structs[s.name]
            g.emit(indent, f"{target} = {up}(({expr}).to_bytes({s.length // 8}, 'little'))[0]")
        else:
            g.emit(indent, f"{target} = {expr}")
            if s.is_signed:
                g.emit(indent, f"if {target} & {1 << (s.length - 1)}:")
                g.emit(indent + 1, f"{target} -= {1 << s.length}")

    # cantools decodes the multiplexer first and raises DecodeError for an id it has no signals for
    mux_vars: dict[str, str] = {}
    mux_tree: dict[str, set[Any]] = {}
    for s in message.signals:
        if s.multiplexer_signal is not None:
            mux_tree.setdefault(s.multiplexer_signal, set()).update(s.multiplexer_ids or ())
    for mux_name, nodes in mux_tree.items():
        ms = signals[mux_name]
        var = f"m_{len(mux_vars)}"
        extract(ms, var, 2)
        _emit_raw_to_scaled(g, ms, var, var, 2)
        g.emit(2, f"if int({var}) not in {g.const(frozenset(nodes), 'MX')}:")
        g.emit(3, "return R_DECODE_ERROR")
        mux_vars[mux_name] = var
    outs = []
    for i, f in enumerate(fields):
        s = signals[f.signal]
        p = f"p{i}"
        if s.multiplexer_signal is not None and not set(s.multiplexer_ids or ()) >= mux_tree[s.multiplexer_signal]:
            g.emit(2, f"if int({mux_vars[s.multiplexer_signal]}) not in "
                      f"{g.const(frozenset(s.multiplexer_ids or ()), 'MX')}:")
            g.emit(3, "return R_DECODE_ERROR")
        if s.name in mux_vars:
            g.emit(2, f"{p} = {mux_vars[s.name]}")
        else:
            extract(s, p, 2)
            _emit_raw_to_scaled(g, s, p, p, 2)
        if s.is_float:
            g.emit(2, f"if not isfinite({p}):")
            g.emit(3, "return R_NON_FINITE")
        check, dec_lo, dec_hi = _decode_bounds(s)
        if check:
            g.emit(2, f"if {p} < {g.const(dec_lo, 'LO')} or {p} > {g.const(dec_hi, 'HI')}:")
            g.emit(3, "return R_OUT_OF_RANGE")
        if f.conv is None:
            outs.append(p)
        elif f.conv is bool:
            outs.append(f"{p} != 0")
        else:
            table = _value_table(s, f.conv)
            if table is not None:
                outs.append(f"{g.const(table, 'EN')}[{p}]")
            else:
                outs.append(f"{g.const(f.conv, 'CV')}({p})")
    g.emit(2, f"return _new(_cls, ({', '.join(outs)}{',' if len(outs) == 1 else ''}))")
    # What a malformed frame can raise: no attribute (not a can.Message), a payload that is not bytes (TypeError),
    # bytes out of 0..255 indexing a table (IndexError), a value no conversion takes (ValueError). Anything else
    # is a bug of this codec and raises.
    g.emit(1, "except (AttributeError, TypeError, IndexError, ValueError):  # malformed: reject, never raise")
    g.emit(2, "return R_DECODE_ERROR")
    source = "\n".join(g.lines) + "\n"
    code = compile(source, f"<compiled codec {name}>", "exec")
    ns: dict[str, Any] = dict(g.ns)
    exec(code, ns)  # noqa: S102 - source generated above from the DBC's numbers only
    return Compiled(ns["encode"], ns["decode"], source)


_KINDS = {PHYS: 0, BOOL: 1, ENUM: 2, ROLL: 3}


#: Fields per frame the C codec takes (frame_kernel.c's MAX_FIELDS).
NATIVE_MAX_FIELDS = 64


def native_tables(message: Message, fields: tuple[FieldSpec, ...], e2e: E2ESpec | None,
                  crc_signal: str | None = None) -> tuple[tuple[Any, ...] | None, str]:
    """The field table of ``ecu.comms._native.frame_kernel.Frame`` (the C codec) for ``message``, read from the same
    cantools objects and by the same rules as the generated Python functions, or None and why the frame stays
    Python (what the C codec does not take: big-endian, float or multiplexed signals, integer scaling, signals
    over 53 bits, Classical frames over 8 bytes, FD frames over 64, frames over NATIVE_MAX_FIELDS fields, a
    conversion that is not a value table)."""
    signals = {s.name: s for s in message.signals}
    if message.length > (64 if message.is_fd else 8):
        return None, f"longer than {64 if message.is_fd else 8} bytes"
    if not 1 <= len(fields) <= NATIVE_MAX_FIELDS:
        return None, f"{len(fields)} fields (the C codec takes 1..{NATIVE_MAX_FIELDS})"
    if e2e is not None and (len(e2e.data_ids) != 16 or e2e.counter_byte != 1 or crc_signal not in signals
                            or (signals[crc_signal].start, signals[crc_signal].length) != (0, 8)):
        return None, "E2E layout other than CRC in byte 0, counter in byte 1, 16 data IDs"

    def exact(x: float) -> bool:  # a constant the C double holds exactly (the Python code compares it exactly)
        return isinstance(x, float) or float(x) == x

    table = []
    for f in fields:
        s = signals[f.signal]
        if s.byte_order == "big_endian" or s.is_float or s.multiplexer_signal is not None or s.is_multiplexer:
            return None, f"{s.name}: big-endian, float or multiplexed"
        if s.length > 53:
            return None, f"{s.name}: over 53 bits"
        kind, scale, offset = _conversion_kind(s)
        if kind == "linint":
            return None, f"{s.name}: integer scaling"
        lo, hi = _signal_range(s)
        if not all(exact(x) for x in (lo, hi, scale, offset)):
            return None, f"{s.name}: a constant that is not a double"
        check, dec_lo, dec_hi = _decode_bounds(s)
        conv, values = 0, None
        if f.conv is bool:
            conv = 1
        elif f.conv is not None:
            values = _value_table(s, f.conv)
            if values is None:
                return None, f"{s.name}: a conversion that is not a value table"
            conv = 2
        table.append((_KINDS[f.kind], 0 if kind == "identity" else 1, conv, s.start, s.length, int(s.is_signed),
                      int(check), float(lo), float(hi), float(scale), float(offset), float(dec_lo),
                      float(dec_hi), values))
    covered = {f.signal for f in fields} | ({crc_signal} if e2e is not None else set())
    if set(signals) - covered:
        return None, "a signal without a codec field"
    return tuple(table), ""


def _crc_expr(d: str, length: int, ids: str, counter_byte: int, out: str) -> str:
    """One expression: profile 2 CRC (before xor-out) of payload ``d`` into ``out``."""
    expr = f"T[255 ^ {d}[1]]"
    for i in range(2, length):
        expr = f"T[{expr} ^ {d}[{i}]]"
    return f"{out} = T[{expr} ^ {ids}[{d}[{counter_byte}] & 15]]"


def _emit_scaled_to_raw(g: _Gen, s: Signal, v: str, r: str, structs: dict[str, tuple[str, str]]) -> str:
    """Emit cantools' ``numeric_scaled_to_raw`` for ``s`` (same operations, same order); float signals are
    converted to their bit pattern as bitstruct packs them (IEEE, round to nearest, overflow to inf)."""
    kind, scale, offset = _conversion_kind(s)
    if kind == "identity":
        g.emit(1, f"{r} = {v}" if s.is_float else f"{r} = round({v})")
    elif kind == "linint":
        g.emit(1, f"_raw = {v} - {offset}")
        g.emit(1, f"_q, _rem = divmod(_raw, {scale})")
        g.emit(1, "if _rem == 0:")
        g.emit(2, "_raw = _q")
        g.emit(1, "else:")
        g.emit(2, f"_raw /= {scale}")
        g.emit(1, f"{r} = round(_raw)")
    else:
        ks, ko = g.const(scale, "SC"), g.const(offset, "OF")
        g.emit(1, f"{r} = ({v} - {ko}) / {ks}" if s.is_float else f"{r} = round(({v} - {ko}) / {ks})")
    if s.is_float:
        pk, _ = structs[s.name]
        inf = g.const(float("inf"), "INF")
        g.emit(1, "try:")
        g.emit(2, f"{r} = int.from_bytes({pk}({r}), 'little')")
        g.emit(1, "except OverflowError:")
        g.emit(2, f"{r} = int.from_bytes({pk}({inf} if {r} > 0 else -{inf}), 'little')")
    return r


def _signal_range(s: Signal) -> tuple[float, float]:
    """The DBC range of ``s``, open where the DBC gives none (what encode saturates or checks to)."""
    return (s.minimum if s.minimum is not None else -float("inf"),
            s.maximum if s.maximum is not None else float("inf"))


def _decode_bounds(s: Signal) -> tuple[bool, float, float]:
    """(whether decode must range-check ``s``, its low and high bound): the DBC range widened by the tolerance
    cantools applies to its own check; no check where every raw value scales inside it (scaling is monotonic in
    the raw value), always one for a float signal."""
    lo, hi = _signal_range(s)
    tol = abs(s.scale) * 1e-6
    check = s.is_float or not lo - tol <= _scaled(s, _raw_min(s)) <= hi + tol or \
        not lo - tol <= _scaled(s, _raw_max(s)) <= hi + tol
    return check, lo - tol, hi + tol


def _value_table(s: Signal, conv: Callable[[Any], Any]) -> dict[int, Any] | None:
    """raw -> ``conv(raw)`` over the DBC range of an unscaled integer signal of at most 4097 values, or None
    (then decode calls ``conv``)."""
    lo, hi = _signal_range(s)
    if s.scale == 1 and s.offset == 0 and not s.is_float and hi - lo <= 4096:
        try:
            return {k: conv(k) for k in range(int(lo), int(hi) + 1)}
        except (ValueError, TypeError):
            return None
    return None


def _raw_min(s: Signal) -> int:
    return -(1 << (s.length - 1)) if s.is_signed else 0


def _raw_max(s: Signal) -> int:
    return (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1


def _scaled(s: Signal, raw: int) -> float:
    """cantools' raw_to_scaled of ``raw`` for ``s`` (the arithmetic the generated decoder runs)."""
    kind, scale, offset = _conversion_kind(s)
    return raw if kind == "identity" else raw * scale + offset


def _emit_raw_to_scaled(g: _Gen, s: Signal, raw: str, out: str, indent: int) -> None:
    """Emit cantools' ``raw_to_scaled`` (decode_choices=False) for ``s``."""
    kind, scale, offset = _conversion_kind(s)
    if kind == "identity":
        if raw != out:
            g.emit(indent, f"{out} = {raw}")
    elif kind == "linint":
        g.emit(indent, f"{out} = {raw} * {scale} + {offset}")
    else:
        g.emit(indent, f"{out} = {raw} * {g.const(scale, 'SC')} + {g.const(offset, 'OF')}")
