"""The compiled sampler of one DAQ list: at START, its ODTs become one generated Python function.

``compile_list(odts, stamp, make)`` returns ``sample(cycle, out) -> int``, which appends the list's DTOs of this
cycle to ``out`` (``make(length, data)`` of each, in ODT order) and returns how many. Per ODT the generated code
reads each whole measurement's value (``Conversion.get``; a getter of ``ecu.xcp.memory`` that carries its
expression, ``inline``, is read by that expression written into the code, not called), converts it inline with the
steps of ``Conversion.pack_into`` (the definition: scale, NaN to 0, saturation, round half to even; a float
saturated to the FLOAT32 range), packs PID, timestamp and all values with one precompiled ``struct.Struct`` into the
DTO's zero-filled bytearray of its frame length (its padding), and copies the bytes of any other entry (part of a
measurement, a calibration value, a constant) from the memory image, which the caller has refreshed. No loop over
entries and no call per entry beyond a getter that is not inline. By default each DTO is a fresh frame with a fresh
buffer, because a receiver may keep the frame (an in-process bus, a cycle's list, a test's list); with
``reuse=True`` each ODT's frame is made once, here, and refilled in place at every event of the list (nothing
allocated per DTO), which is right only for a caller whose every consumer copies or has read the frame before the
list's next event (the ECU process: a python-can bus copies the frame's bytes in ``send``).
Where ``ecu/xcp/_native/dto_kernel.c`` is built (``KERNEL``), the conversion and packing of each ODT are one call
of its ``pack_odt`` instead (the values read by the same expressions, passed as arguments): the generated Python
above is its reference. Cold after the ECU loop's sleep, the Python's builtins and struct calls cost the 1 ms
list ~5 us more than the one C call (in-run A/B, bench xcp_daq_cycle's setting).
tests/test_xcp_daq_plan.py: byte for byte what the memory image holds at the entries' addresses, either way, and
each conversion as its definition packs it (NaN, infinities, saturation, halves, integers) with either packing.

The generated source uses only numbers, names bound here and the getters' expressions of ``ecu.xcp.memory``
(attribute names and constant indexes written there; no text from the master); ``source`` on the returned
function is the code, for a reader.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
from collections.abc import Callable, Sequence
from typing import Any

from ecu.xcp.memory import F32_MAX, Conversion

try:  # one ODT's packing in C (setup.py builds it where a C compiler is found; dto_kernel.c)
    from ecu.xcp._native import dto_kernel as _dto_kernel
except ImportError:  # pragma: no cover - a machine without a C compiler: the generated Python, the same bytes
    _dto_kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # the Python packing only (A/B runs)
    _dto_kernel = None  # type: ignore[assignment]

#: how a sampler packs an ODT by default: "compiled" (dto_kernel.c, called once per ODT) or "python"
KERNEL = "compiled" if _dto_kernel is not None else "python"
_PLAN_HEAD = struct.Struct("<BBBB")  # dto_kernel.c's plan: PID, timestamp on, values, bytes of the struct
_PLAN_VALUE = struct.Struct("<BB6xdqq")  # per value: position, struct format, 1 / scale, raw limits


@dataclasses.dataclass(frozen=True)
class Packed:
    """A DTO entry that is one whole measurement: converted and packed at ``pos``."""

    pos: int
    conv: Conversion


@dataclasses.dataclass(frozen=True)
class Copied:
    """A DTO entry copied from the memory image: ``size`` bytes of ``buf`` at ``at`` to ``pos``."""

    pos: int
    buf: bytearray | bytes
    at: int
    size: int


@dataclasses.dataclass(frozen=True)
class OdtPlan:
    """One ODT: its PID, its frame length (``fd_length`` of its bytes: padding past them), its entries."""

    pid: int
    length: int
    entries: Sequence[Packed | Copied]


Sampler = Callable[[int, list[Any]], int]


@dataclasses.dataclass(frozen=True)
class ListCode:
    """A DAQ list's sampling code: ``lines`` (statements at no indentation over the locals ``cycle`` and
    ``append``, the bound ``append`` of the caller's output list), the names they use (``env``, all starting with
    the list's prefix but the shared ones) and the number of DTOs they append."""

    lines: tuple[str, ...]
    env: dict[str, Any]
    dtos: int


def _shared_env() -> dict[str, Any]:
    return {"copysign": math.copysign, "F32_MAX": F32_MAX, "round": round, "float": float,
            "bytearray": bytearray}


def list_code(odts: Sequence[OdtPlan], stamp: bool, make: Callable[[int, bytearray], Any],
              timestamp_fmt: str = "H", reuse: bool = False, prefix: str = "", kernel: bool | None = None) -> ListCode:
    """The statements that append the DTOs of a DAQ list of ``odts`` (``compile_list``), each name bound for
    them starting with ``prefix`` (so that the code of several lists can share one function). ``kernel``: each
    ODT packed by one call of dto_kernel.c's ``pack_odt`` (None: where it is built, ``KERNEL``), its values read
    by the same expressions; else by the generated Python, the reference (module doc)."""
    use_kernel = (KERNEL == "compiled") if kernel is None else kernel
    if use_kernel and (_dto_kernel is None or (stamp and timestamp_fmt != "H")):
        raise ValueError("dto_kernel: not built, or a timestamp other than 2 bytes")
    env: dict[str, Any] = {f"{prefix}make": make}
    lines: list[str] = []
    n = 0
    for j, odt in enumerate(odts):
        fmt, args = ["<B"], [str(odt.pid)]
        buf = f"{prefix}d{j}" if reuse else f"{prefix}d"  # the DTO's bytes: its own frame's buffer, or a fresh one
        pos = 1
        if j == 0 and stamp:
            fmt.append(timestamp_fmt)
            args.append("cycle & 0xFFFF")
            pos += struct.calcsize("<" + timestamp_fmt)
        copies = []
        values: list[tuple[int, Conversion]] = []  # the kernel's plan: (position, conversion) of each value
        reads: list[str] = []  # the kernel's arguments: each value's read
        for e in sorted(odt.entries, key=lambda e: e.pos):
            if e.pos < pos:
                raise ValueError(f"ODT {odt.pid}: entry at {e.pos} overlaps the one before")
            if e.pos > pos:
                fmt.append(f"{e.pos - pos}x")
            if isinstance(e, Packed):
                c, v = e.conv, f"{prefix}v{n}"
                inline = getattr(c.get, "inline", None)  # (root, expression) of an ecu.xcp.memory getter
                if inline is not None:
                    env[f"{prefix}o{n}"], read = inline[0], inline[1].format(o=f"{prefix}o{n}")
                else:
                    env[f"{prefix}g{n}"], read = c.get, f"{prefix}g{n}()"
                if use_kernel:
                    values.append((e.pos, c))
                    reads.append(read)
                elif c.is_float:
                    lines += [f"{v} = float({read})",
                              f"if not -F32_MAX < {v} < F32_MAX:",
                              f"    {v} = 0.0 if {v} != {v} else copysign(F32_MAX, {v})"]
                else:
                    lo, hi = c.lo, c.hi
                    lines += [f"x = float({read}) * {c.inv_scale!r}",
                              "if x != x:",
                              "    x = 0.0",
                              f"{v} = {lo} if x <= {lo} else {hi} if x >= {hi} else round(x)"]
                fmt.append(c.fmt)
                args.append(v)
                pos = e.pos + c.st.size
            else:
                env[f"{prefix}b{n}"] = e.buf
                copies.append(f"{buf}[{e.pos}:{e.pos + e.size}] = {prefix}b{n}[{e.at}:{e.at + e.size}]")
                fmt.append(f"{e.size}x")
                pos = e.pos + e.size
            n += 1
        if pos > odt.length:
            raise ValueError(f"ODT {odt.pid}: {pos} bytes in a {odt.length}-byte frame")
        pack = f"{prefix}p{j}"
        if use_kernel:
            plan = _PLAN_HEAD.pack(odt.pid, 1 if j == 0 and stamp else 0, len(values), pos) + b"".join(
                _PLAN_VALUE.pack(at, ord(c.fmt), 0.0 if c.is_float else c.inv_scale, c.lo, c.hi) for at, c in values)
            env[pack], env[f"{prefix}q{j}"] = _dto_kernel.pack_odt, plan  # 0x00 where no value is: the copies' room
            args = [f"{prefix}q{j}", "cycle"] + reads
        else:
            env[pack] = struct.Struct("".join(fmt)).pack_into  # writes 0x00 to its pad bytes, the copies' too
            args = ["0"] + args
        if reuse:
            data = bytearray(odt.length)  # the padding past the struct stays 0x00
            frame = make(odt.length, data)
            if getattr(frame, "data", None) is not data:
                raise ValueError(f"ODT {odt.pid}: a reused frame must hold the buffer make() was given")
            env[f"{prefix}m{j}"], env[buf] = frame, data
            lines += [f"{pack}({buf}, {', '.join(args)})"] + copies + [f"append({prefix}m{j})"]
        else:
            lines += [f"{buf} = bytearray({odt.length})",
                      f"{pack}({buf}, {', '.join(args)})"] + copies + [f"append({prefix}make({odt.length}, {buf}))"]
    return ListCode(tuple(lines), env, len(odts))


def indented(lines: Sequence[str], depth: int) -> list[str]:
    """``lines`` at ``depth`` levels of 4 spaces."""
    pad = "    " * depth
    return [pad + line for line in lines]


def build(source: str, env: dict[str, Any], name: str) -> Any:
    """The function ``name`` of generated ``source`` over ``env`` (and the shared names); ``source`` on it."""
    scope = _shared_env() | env
    exec(compile(source, "<ecu.xcp.daq_plan>", "exec"), scope)  # noqa: S102 - numbers and bound names only
    fn = scope[name]
    fn.source = source
    return fn


def compile_list(odts: Sequence[OdtPlan], stamp: bool, make: Callable[[int, bytearray], Any],
                 timestamp_fmt: str = "H", reuse: bool = False, kernel: bool | None = None) -> Sampler:
    """The sampler of a DAQ list of ``odts`` (``stamp``: the first ODT carries the cycle, mod 2^16, after its PID
    as ``timestamp_fmt``). ``reuse``: one frame per ODT, made now, refilled in place at each event (module doc;
    ``make`` must then return a frame whose ``data`` is the bytearray it was given)."""
    return sampler_of(list_code(odts, stamp, make, timestamp_fmt, reuse, kernel=kernel))


def sampler_of(code: ListCode) -> Sampler:
    """One list's sampler of its ``code``: ``sample(cycle, out) -> int``, the DTOs appended to ``out``."""
    source = "\n".join(["def sample(cycle, out):", "    append = out.append"] + indented(code.lines, 1)
                       + [f"    return {code.dtos}"]) + "\n"
    sample: Sampler = build(source, code.env, "sample")
    return sample


@dataclasses.dataclass(frozen=True)
class Due:
    """A running DAQ list as the cycle sampler runs it: its code, the cycles between its event channel's events,
    its prescaler (``state.count`` counts the events towards it) and the refreshers of its copied entries."""

    code: ListCode
    every: int
    prescaler: int
    state: Any
    refresh: tuple[Callable[[], None], ...]


def compile_cycle(lists: Sequence[Due], counter: Any) -> Callable[[int, list[Any]], None]:
    """The cycle sampler of the running ``lists``, in their order: ``sample(cycle, out)`` runs the code of each
    list whose event is due in ``cycle`` (``cycle % every == 0``) and whose prescaler count is reached, after its
    refreshers, and adds its DTOs to ``counter.dtos_sent``; what a loop over the lists calling each one's sampler
    does (``ecu.xcp.daq.DaqProcessor.sample``), in one function: no call, loop or attribute read per list."""
    env: dict[str, Any] = {"C": counter}
    lines = ["def sample(cycle, out):", "    append = out.append"]
    for i, due in enumerate(lists):
        env.update(due.code.env)
        body: list[str] = []
        if due.refresh:
            env[f"r{i}"] = due.refresh
            body += [f"for r in r{i}:", "    r()"]
        body += list(due.code.lines) + [f"C.dtos_sent += {due.code.dtos}"]
        if due.prescaler > 1:
            env[f"s{i}"] = due.state
            body = [f"s{i}.count += 1", f"if s{i}.count >= {due.prescaler}:", f"    s{i}.count = 0"] + indented(body, 1)
        if due.every > 1:
            body = [f"if not cycle % {due.every}:"] + indented(body, 1)
        lines += indented(body, 1)
    if not lists:
        lines.append("    return")
    fn: Callable[[int, list[Any]], None] = build("\n".join(lines) + "\n", env, "sample")
    return fn
