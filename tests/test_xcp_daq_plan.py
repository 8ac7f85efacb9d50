"""The compiled DAQ sampler (ecu.xcp.daq_plan) gives byte for byte the DTOs its definition gives: each whole
measurement as ``Conversion.pack_into`` packs it, every other entry the memory image's bytes at its address, the
rest of the frame 0x00."""

from __future__ import annotations

import functools
import math
import random
import struct
import time

import pytest

from ecu.build4w import four_wheel_ecu
from ecu.diag.config import DiagConfig
from ecu.diag.node import DiagNode
from ecu.diag.nvm import NvmStore
from ecu.xcp.daq import MAX_DTO, MAX_DTO_FD, TIMESTAMP_BYTES, fd_length
from ecu.xcp.daq_plan import KERNEL, Copied, OdtPlan, Packed, compile_list
from ecu.xcp.memory import CAL_BASE, DTYPES, ID_BASE, MEAS_BASE, Conversion
from ecu.xcp.protocol import MODE_TIMESTAMP, XcpError
from plant_hil.vehicle.scenario import resolve_scenario_path

#: values that probe every branch of the conversion: NaN, infinities, beyond every raw range, exact halves
#: (round half to even), both signs of zero, the FLOAT32 limit
AWKWARD = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300, -1e300, 3.4e38, -3.4e38, 3.5e38, 0.5, 1.5, 2.5, -0.5,
           -2.5, 32767.4, 32767.5, -32768.5, 65535.5, 1e-9, 4294967295.5, -2147483648.5, 127.5, -128.5, 255.5]


#: integers and booleans a getter may return (float() of each), the exact and the rounded
INTEGERS = [0, 1, -1, 255, 256, 65535, 65536, 2**31, -2**31 - 1, 2**53 + 1, 10**20, True, False]
#: the packings to prove: the generated Python (the reference) and, where it is built, dto_kernel.c
PACKINGS = [False] + ([True] if KERNEL == "compiled" else [])


def _msg(n: int, data: bytearray) -> tuple[int, bytes]:
    return n, bytes(data)


@pytest.mark.parametrize("kernel", PACKINGS)
@pytest.mark.parametrize("fmt", sorted(set(DTYPES.values())))
def test_each_conversion_packs_as_its_definition(fmt, kernel):
    rng = random.Random(fmt)
    for scale in (1.0, 0.1, 0.01, 1e-3, 1e-4, 3.0):
        value = [0.0]
        lo, hi = (0, 0) if fmt == "f" else _raw_limits(fmt)
        conv = Conversion(functools.partial(value.__getitem__, 0), fmt, struct.Struct("<" + fmt), 1.0 / scale,
                          lo, hi, fmt == "f")
        size = conv.st.size
        sample = compile_list([OdtPlan(7, fd_length(1 + size), [Packed(1, conv)])], False, _msg, kernel=kernel)
        for v in AWKWARD + INTEGERS + [rng.uniform(-1e6, 1e6) for _ in range(200)] + [rng.uniform(-3, 3) for _ in range(200)]:
            value[0] = v
            out: list[tuple[int, bytes]] = []
            assert sample(0, out) == 1
            ref = bytearray(fd_length(1 + size))
            ref[0] = 7
            conv.pack_into(ref, 1)
            assert out == [(len(ref), bytes(ref))], (fmt, scale, v, sample.source)  # type: ignore[attr-defined]


def _raw_limits(fmt: str) -> tuple[int, int]:
    n = 8 * struct.calcsize(fmt)
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if fmt.islower() else (0, (1 << n) - 1)


@pytest.fixture(scope="module")
def ecu(tmp_path_factory):
    app = four_wheel_ecu(resolve_scenario_path("paper_4w"), "acm")
    app.attach_diagnostics(DiagNode(nvm=NvmStore(tmp_path_factory.mktemp("nvm") / "nvm"), secret=b"t" * 16,
                                    config=DiagConfig(), clock=time.monotonic))
    return app


def _scramble(app, rng: random.Random) -> None:
    """The ECU's measured state set to values of every kind (plain lists of the four-channel core)."""
    a = app.abs4
    for seq in (a.slip, a.mu_hat, app.pressure_cmd_bar):
        for i in range(4):
            seq[i] = rng.choice(AWKWARD + INTEGERS + [rng.uniform(-2, 2), rng.uniform(0, 500)])
    for i in range(4):
        a.active_model[i] = rng.randrange(0, 300)
    app.cycle_count = rng.randrange(0, 1 << 33)


def _entries(image, rng: random.Random, room: int) -> list[tuple[int, int]]:
    """Random ODT entries filling at most ``room`` bytes: whole measurements, parts of them, calibration bytes
    and constants (what a master may WRITE_DAQ)."""
    out = []
    while room > 0 and len(out) < 6:
        kind = rng.random()
        if kind < 0.5:
            q = rng.choice(image.measurements)
            address, size = q.address, q.size
        elif kind < 0.75:
            address, size = MEAS_BASE + rng.randrange(image.meas_size - 1), rng.randrange(1, 4)
            size = min(size, MEAS_BASE + image.meas_size - address)
        elif kind < 0.9:
            address, size = CAL_BASE + rng.randrange(image.cal_size - 1), 1
        else:
            address, size = ID_BASE, 2
        if size > room:
            break
        out.append((address, size))
        room -= size
    return out or [(image.measurements[-1].address, 1)]


class _Frame:
    """A frame that keeps the buffer it is given (what a reused DTO frame must do)."""

    __slots__ = ("n", "data")

    def __init__(self, n: int, data: bytearray) -> None:
        self.n, self.data = n, data


@pytest.mark.parametrize("kernel", PACKINGS)
@pytest.mark.parametrize("reuse", [False, True])
@pytest.mark.parametrize("max_dto", [MAX_DTO, MAX_DTO_FD])
def test_compiled_lists_send_what_the_image_holds(ecu, max_dto, reuse, kernel):
    """Random DAQ lists on the real ECU's memory image: each DTO is PID, timestamp (first ODT, if on), then the
    image's bytes at each entry's address once the image is refreshed, padded to its frame length; with frames
    reused, the same at every event, in each ODT's one frame."""
    daq = ecu.diag.xcp.daq
    image = daq.image
    saved = daq.max_dto, daq.max_entry_size, daq.make, daq.reuse_frames, daq.kernel
    daq.max_dto, daq.max_entry_size, daq.reuse_frames, daq.kernel = max_dto, max_dto - 1, reuse, kernel
    daq.make = _Frame if reuse else _msg
    rng = random.Random(max_dto)
    try:
        for trial in range(60):
            daq.free()
            n_lists = rng.randrange(1, 4)
            daq.alloc_daq(n_lists)
            shapes = [rng.randrange(1, 4) for _ in range(n_lists)]
            stamps = [rng.random() < 0.6 for _ in range(n_lists)]
            for i, n in enumerate(shapes):
                daq.alloc_odt(i, n)
            layout: dict[tuple[int, int], list[tuple[int, int]]] = {}
            for i, n in enumerate(shapes):
                for j in range(n):
                    room = max_dto - 1 - (TIMESTAMP_BYTES if j == 0 and stamps[i] else 0)
                    layout[(i, j)] = _entries(image, rng, min(room, daq.max_entry_size))
                    daq.alloc_entries(i, j, len(layout[(i, j)]))
            for (i, j), entries in layout.items():
                daq.set_ptr(i, j, 0)
                for address, size in entries:
                    daq.write(0xFF, size, 0, address)
            for i in range(n_lists):
                daq.set_mode(MODE_TIMESTAMP if stamps[i] else 0, i, 0, 1, 0)
                daq.start_stop(1, i)
            frames = None
            for _ in range(5):
                _scramble(ecu, rng)
                got: list = []
                daq.sample(ecu.cycle_count, got)
                if reuse:
                    assert frames is None or all(a is b for a, b in zip(got, frames, strict=True))
                    frames = got
                out = [(f.n, bytes(f.data)) for f in got] if reuse else got
                image.refresh_all()
                want = []
                pid = 0
                for i, n in enumerate(shapes):
                    for j in range(n):
                        head = bytes((pid,)) + (struct.pack("<H", ecu.cycle_count & 0xFFFF)
                                                if j == 0 and stamps[i] else b"")
                        body = head + b"".join(image.read(a, s, 0) for a, s in layout[(i, j)])
                        want.append((fd_length(len(body)), body + bytes(fd_length(len(body)) - len(body))))
                        pid += 1
                assert out == want, (trial, layout)
    finally:
        daq.free()
        daq.max_dto, daq.max_entry_size, daq.make, daq.reuse_frames, daq.kernel = saved


def _snapshot(frames: list, reuse: bool) -> list:
    return [(f.n, bytes(f.data)) for f in frames] if reuse else list(frames)


@pytest.mark.parametrize("reuse", [False, True])
def test_the_cycle_sampler_sends_what_the_lists_send(ecu, reuse):
    """What the ECU cycle runs (``cycle_sampler``, all running lists in one compiled function) against the
    definition (``sample``, list by list): the same DTOs, byte for byte, and the same prescaler counts and DTO
    count, cycle after cycle, over lists on events of every period and prescalers, started and stopped."""
    daq = ecu.diag.xcp.daq
    image = daq.image
    saved = daq.make, daq.reuse_frames
    daq.reuse_frames = reuse
    daq.make = _Frame if reuse else _msg
    rng = random.Random(26)
    try:
        for trial in range(12):
            daq.free()
            n_lists = rng.randrange(1, 5)
            daq.alloc_daq(n_lists)
            shapes = [rng.randrange(1, 4) for _ in range(n_lists)]
            for i, n in enumerate(shapes):
                daq.alloc_odt(i, n)
            layout = {(i, j): _entries(image, rng, MAX_DTO - 1 - TIMESTAMP_BYTES)
                      for i, n in enumerate(shapes) for j in range(n)}
            for (i, j), entries in layout.items():
                daq.alloc_entries(i, j, len(entries))
            for (i, j), entries in layout.items():
                daq.set_ptr(i, j, 0)
                for address, size in entries:
                    daq.write(0xFF, size, 0, address)
            for i in range(n_lists):
                daq.set_mode(MODE_TIMESTAMP if rng.random() < 0.6 else 0, i, rng.randrange(len(daq.events)),
                             rng.randrange(1, 4), 0)
                daq.start_stop(1, i)
            start = rng.randrange(0, 1 << 20)
            for cycle in range(start, start + 250):
                if rng.random() < 0.02:  # a list stopped or started: the running set's function changes
                    i = rng.randrange(n_lists)
                    daq.start_stop(0 if daq.lists[i].running else 1, i)
                _scramble(ecu, rng)
                counts, sent = [lst.count for lst in daq.lists], daq.dtos_sent
                got: list = []
                daq.cycle_sampler(cycle, got)
                got_frames = _snapshot(got, reuse)
                got_state = [lst.count for lst in daq.lists], daq.dtos_sent - sent
                for lst, c in zip(daq.lists, counts, strict=True):
                    lst.count = c
                sent = daq.dtos_sent
                want: list = []
                daq.sample(cycle, want)
                assert got_frames == _snapshot(want, reuse), (trial, cycle)
                assert got_state == ([lst.count for lst in daq.lists], daq.dtos_sent - sent), (trial, cycle)
    finally:
        daq.free()
        daq.make, daq.reuse_frames = saved


def test_the_reference_measurements_read_what_the_properties_return(ecu):
    """``reference_speed_mps`` and ``reference_accel_mps2`` are read from the reference estimator itself (no
    property call in a DAQ sampler): the values of FourChannelAbs's properties of those names."""
    a = ecu.abs4
    image = ecu.diag.xcp.daq.image
    convs = {q.name: image.conversion_at(q.address, q.size) for q in image.measurements}
    for v in AWKWARD:
        a.reference.speed_mps = v
        a.reference.accel_mps2 = -v
        for name, prop in (("reference_speed_mps", a.reference_speed_mps), ("reference_accel_mps2",
                                                                              a.reference_accel_mps2)):
            got = convs[name].get()
            assert got == prop or (math.isnan(got) and math.isnan(prop)), (name, v)
    a.reset()


def test_a_reused_frame_must_keep_its_buffer():
    conv = Conversion(lambda: 1.0, "H", struct.Struct("<H"), 1.0, 0, 65535, False)
    with pytest.raises(ValueError, match="buffer"):
        compile_list([OdtPlan(0, 3, [Packed(1, conv)])], False, _msg, reuse=True)  # a tuple of a copy


def test_an_overlapping_or_oversized_plan_is_refused():
    conv = Conversion(lambda: 1.0, "H", struct.Struct("<H"), 1.0, 0, 65535, False)
    with pytest.raises(ValueError, match="overlaps"):
        compile_list([OdtPlan(0, 8, [Packed(1, conv), Packed(2, conv)])], False, _msg)
    with pytest.raises(ValueError, match="frame"):
        compile_list([OdtPlan(0, 2, [Packed(1, conv)])], False, _msg)
    with pytest.raises(ValueError, match="overlaps"):
        compile_list([OdtPlan(0, 8, [Copied(1, b"abc", 0, 2)])], True, _msg)  # the timestamp's bytes


def test_write_daq_outside_the_image_is_still_refused(ecu):
    daq = ecu.diag.xcp.daq
    daq.free()
    daq.alloc_daq(1)
    daq.alloc_odt(0, 1)
    daq.alloc_entries(0, 0, 1)
    daq.set_ptr(0, 0, 0)
    with pytest.raises(XcpError):
        daq.write(0xFF, 2, 0, 0x10)
    daq.free()
