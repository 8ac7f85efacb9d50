"""The memory image the XCP slave serves: constants, the calibration segment (two pages) and the measurements.

Addresses (address extension 0, byte granularity, Intel byte order), fixed per ECU kind and listed in the A2L
(``ecu.xcp.a2l``):

* ``ID_BASE``: read-only constants: the GET_ID strings and the DAQ event names;
* ``CAL_BASE``: segment 0, the CHARACTERISTICs: the calibration DIDs of ``dbc/abs_diag.toml`` with the
  same raw type and scaling, page 0 the working page (RAM, what the ECU runs on), page 1 the reference page
  (flash: the TOML values with the NVM calibration block over them);
* ``MEAS_BASE``: the MEASUREMENTs, packed from the ECU's state (``Conversion.pack_into``) into one preallocated
  bytearray when they are read (UPLOAD, a DAQ entry that copies part of one); a DAQ entry that is one whole
  measurement is packed straight into its DTO by its list's compiled sampler (``ecu.xcp.daq_plan``).

Integer measurements are fixed point (physical = raw * scale + offset) as on a real ECU: eight of them fit three
classic-CAN DTOs where eight floats need five (the bus budget, docs/xcp.md). A value beyond its raw range
saturates, NaN reads 0.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import struct
from collections.abc import Callable, Sequence
from typing import Any

from ecu.config import ControllerConfig
from ecu.diag.description import Description
from ecu.xcp.protocol import ERR_ACCESS_DENIED, ERR_WRITE_PROTECTED, XcpError

ID_BASE = 0x0000_1000
CAL_BASE = 0x0001_0000
MEAS_BASE = 0x0002_0000

#: A2L data type -> struct format (little endian: BYTE_ORDER MSB_LAST)
DTYPES = {"UBYTE": "B", "SBYTE": "b", "UWORD": "H", "SWORD": "h", "ULONG": "I", "SLONG": "i",
          "FLOAT32_IEEE": "f"}
_DID_TYPES = {"u8": "UBYTE", "u16": "UWORD", "i16": "SWORD", "u32": "ULONG", "i32": "SLONG"}
_WHEELS = ("fl", "fr", "rl", "rr")
F32_MAX = 3.4e38  # a float measurement saturates here (FLOAT32_IEEE holds up to 3.40282e38)


@dataclasses.dataclass(frozen=True)
class Quantity:
    """One MEASUREMENT or CHARACTERISTIC: where it is, its raw type and its conversion to physical."""

    name: str
    address: int
    dtype: str  # a key of DTYPES
    scale: float = 1.0  # physical = raw * scale + offset
    offset: float = 0.0
    unit: str = ""
    lower: float = 0.0  # physical limits (A2L LowerLimit / UpperLimit)
    upper: float = 0.0
    comment: str = ""

    @property
    def size(self) -> int:
        return struct.calcsize("<" + DTYPES[self.dtype])

    @property
    def is_float(self) -> bool:
        return self.dtype.startswith("FLOAT")

    def raw_limits(self) -> tuple[int, int]:
        n = 8 * self.size
        return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if self.dtype[0] == "S" else (0, (1 << n) - 1)

    def physical_limits(self) -> tuple[float, float]:
        if self.is_float:
            return -3.4e38, 3.4e38
        lo, hi = self.raw_limits()
        a, b = lo * self.scale + self.offset, hi * self.scale + self.offset
        return min(a, b), max(a, b)


@dataclasses.dataclass(frozen=True)
class _Source:
    name: str
    dtype: str
    getter: Callable[[], float]
    scale: float = 1.0
    unit: str = ""
    comment: str = ""


@dataclasses.dataclass(frozen=True)
class Conversion:
    """How a measurement's value becomes its raw bytes: ``get()`` now, as ``fmt`` (a struct code, little endian);
    an integer is ``get() / scale`` rounded half to even and saturated to [``lo``, ``hi``] (NaN: 0), a float
    saturated to the FLOAT32 range (NaN: 0.0). ``pack_into`` is the definition; ``ecu.xcp.daq_plan`` compiles
    the same steps into a DAQ list's sampler (tests/test_xcp_daq_plan.py: the same bytes)."""

    get: Callable[[], float]
    fmt: str  # a value of DTYPES
    st: struct.Struct  # "<" + fmt
    inv_scale: float  # 1 / scale (integers)
    lo: int  # raw limits (integers)
    hi: int
    is_float: bool

    @staticmethod
    def of(s: _Source) -> Conversion:
        q = Quantity(s.name, 0, s.dtype, s.scale)
        lo, hi = q.raw_limits()
        fmt = DTYPES[s.dtype]
        return Conversion(s.getter, fmt, struct.Struct("<" + fmt), 1.0 / s.scale, lo, hi, q.is_float)

    def pack_into(self, buf: bytearray, pos: int) -> None:
        """Pack the value now into (``buf``, ``pos``)."""
        if self.is_float:
            v = float(self.get())
            self.st.pack_into(buf, pos, v if -F32_MAX < v < F32_MAX else (0.0 if v != v else math.copysign(F32_MAX, v)))
            return
        x = float(self.get()) * self.inv_scale
        if x != x:
            x = 0.0
        lo, hi = self.lo, self.hi
        self.st.pack_into(buf, pos, lo if x <= lo else hi if x >= hi else round(x))


def _read(root: Any, expr: str) -> Callable[[], Any]:
    """The getter of ``expr``: Python over ``{o}``, the object ``root``, made of attribute names and constant
    indexes only (from this module, never from a master), looked up at every read (a calibration write replaces
    the controller objects). Its ``inline`` attribute is (``root``, ``expr``): a DAQ list's compiled sampler
    (``ecu.xcp.daq_plan``) writes the same expression into its code instead of a call per value."""
    fn = eval(compile(f"lambda: {expr.format(o='o')}", "<ecu.xcp.memory>", "eval"), {"o": root})  # noqa: S307
    setattr(fn, "inline", (root, expr))  # noqa: B010 - an attribute of a function object
    getter: Callable[[], Any] = fn
    return getter


def measurement_sources(app: Any) -> list[_Source]:
    """What the ECU measures: slip, mu-hat, active model, each model's V estimate, torque, mode, loop timing;
    the four-channel ECU (``app.abs4``) per wheel and its reference speed."""
    src: list[_Source] = []
    add = src.append
    four = getattr(app, "abs4", None)
    if four is None:
        add(_Source("slip", "SWORD", _read(app, "{o}.ctrl.slip"), 1e-4, "-", "wheel slip the controller sees"))
        add(_Source("slip_setpoint", "SWORD", _read(app, "{o}.ctrl.slip_target"), 1e-4, "-", "slip the controller holds"))
        add(_Source("mu_hat", "UWORD", _read(app, "{o}.ctrl.mu_hat"), 1e-3, "-", "estimated road friction"))
        add(_Source("active_model", "UBYTE", _read(app, "{o}.ctrl.active_model"), 1.0, "",
                    "0 = adaptive estimate, i = model i of the bank"))
        add(_Source("torque_cmd_nm", "UWORD", _read(app, "{o}.ctrl.torque_cmd_nm"), 0.1, "Nm", "commanded brake torque"))
        add(_Source("vehicle_speed_mps", "UWORD", _read(app, "{o}.vehicle_speed_mps"), 0.01, "m/s",
                    "vehicle speed of the last sample"))
        for i in range(len(app.ctrl.v_est)):
            label = "adaptive estimate" if i == 0 else f"model {i}"
            add(_Source(f"v_est_{i}", "FLOAT32_IEEE", _read(app, f"{{o}}.ctrl.v_est[{i}]"), 1.0, "-",
                        f"Lyapunov function estimate V of the {label} (eq. 42)"))
    else:
        for w, name in enumerate(_WHEELS):
            add(_Source(f"slip_{name}", "SWORD", _read(four, f"{{o}}.slip[{w}]"), 1e-4, "-", f"slip {name.upper()}"))
            add(_Source(f"mu_hat_{name}", "UWORD", _read(four, f"{{o}}.mu_hat[{w}]"), 1e-3, "-",
                        f"estimated friction {name.upper()}"))
            add(_Source(f"active_model_{name}", "UBYTE", _read(four, f"{{o}}.active_model[{w}]"), 1.0, "",
                        f"active model {name.upper()} (0 = adaptive estimate)"))
            add(_Source(f"torque_cmd_{name}_nm", "UWORD", _read(four, f"{{o}}.cores[{w}].torque_cmd_nm"), 0.1, "Nm",
                        f"brake torque the core of {name.upper()} commands"))
            add(_Source(f"pressure_cmd_{name}_bar", "UWORD", _read(app, f"{{o}}.pressure_cmd_bar[{w}]"), 0.1, "bar",
                        f"pressure command {name.upper()} on the bus"))
        # the reference estimator's own attributes, the values FourChannelAbs's properties of the same names return:
        # a DAQ sampler reads them with no property (a Python call, microseconds cold after the loop's sleep)
        add(_Source("reference_speed_mps", "UWORD", _read(four, "{o}.reference.speed_mps"), 0.01, "m/s",
                    "reference (vehicle) speed estimated from the wheels"))
        add(_Source("reference_accel_mps2", "SWORD", _read(four, "{o}.reference.accel_mps2"), 0.01, "m/s^2",
                    "reference deceleration"))
        for w, name in enumerate(_WHEELS):
            for i in range(len(four.cores[w].v_est)):
                label = "adaptive estimate" if i == 0 else f"model {i}"
                add(_Source(f"v_est_{name}_{i}", "FLOAT32_IEEE", _read(four, f"{{o}}.cores[{w}].v_est[{i}]"), 1.0,
                            "-", f"V estimate of the {label}, {name.upper()} (eq. 42)"))
    add(_Source("ecu_mode", "UBYTE", _read(app, "int({o}.mode)"), 1.0, "", "0 passive, 1 active, 2 fail-safe"))
    add(_Source("cycle_count", "ULONG", _read(app, "{o}.cycle_count"), 1.0, "", "ECU cycles since start"))
    add(_Source("overruns", "ULONG", _read(app, "{o}.overruns"), 1.0, "", "cycles that missed their deadline"))
    return src


def _layout(sources: Sequence[_Source], base: int) -> list[tuple[_Source, int]]:
    """Addresses: the sources in order of falling size, each aligned to its size (no padding needed)."""
    ordered = sorted(sources, key=lambda s: -struct.calcsize("<" + DTYPES[s.dtype]))
    out, addr = [], base
    for s in ordered:
        out.append((s, addr))
        addr += struct.calcsize("<" + DTYPES[s.dtype])
    return out


class MemoryImage:
    """The slave's memory: read (UPLOAD, DAQ) and written (DOWNLOAD to the working page) by address."""

    def __init__(self, app: Any, description: Description, texts: dict[str, str]):
        self.description = description
        # ---- constants: GET_ID strings and event names, NUL-free ASCII, back to back
        self.texts: dict[str, tuple[int, int]] = {}
        const = bytearray()
        for key, text in texts.items():
            data = text.encode("ascii", "replace")
            self.texts[key] = (ID_BASE + len(const), len(data))
            const += data
        self._const = bytes(const)
        # ---- calibration segment: the calibration DIDs in description order, their raw type and scaling
        self.characteristics: list[Quantity] = []
        addr = CAL_BASE
        bounds = {f.name: f.metadata for f in dataclasses.fields(ControllerConfig)}
        for field, did in description.calibration_dids().items():
            f = did.fields[0]
            lo, hi = f.physical_limits()
            meta = bounds[field]
            for key in ("ge", "gt"):
                if meta.get(key) is not None:
                    lo = max(lo, float(meta[key]))
            for key in ("le", "lt"):
                if meta.get(key) is not None:
                    hi = min(hi, float(meta[key]))
            q = Quantity(field, addr, _DID_TYPES[f.type], f.scale, f.offset, f.unit, lo, hi,
                         f"calibration {field} (UDS DID 0x{did.id:04X})")
            self.characteristics.append(q)
            addr += q.size
        self.cal_size = addr - CAL_BASE
        self._cal_structs = [struct.Struct("<" + DTYPES[q.dtype]) for q in self.characteristics]
        self.pages = (bytearray(self.cal_size), bytearray(self.cal_size))  # working, reference
        # ---- measurements
        placed = _layout(measurement_sources(app), MEAS_BASE)
        self.measurements: list[Quantity] = []
        self._refreshers: list[Callable[[], None]] = []
        self._conversions: dict[tuple[int, int], Conversion] = {}
        self._meas = bytearray(sum(struct.calcsize("<" + DTYPES[s.dtype]) for s, _ in placed))
        for s, a in placed:
            q = Quantity(s.name, a, s.dtype, s.scale, 0.0, s.unit, 0.0, 0.0, s.comment)
            lo, hi = q.physical_limits()
            self.measurements.append(dataclasses.replace(q, lower=lo, upper=hi))
            conv = Conversion.of(s)
            self._conversions[(a, q.size)] = conv
            self._refreshers.append(functools.partial(conv.pack_into, self._meas, a - MEAS_BASE))
        self.meas_size = len(self._meas)

    def conversion_at(self, address: int, size: int) -> Conversion | None:
        """The conversion of the measurement at exactly (``address``, ``size``), if there is one: a DAQ entry that
        is one whole measurement is packed straight into its DTO (``ecu.xcp.daq_plan``)."""
        return self._conversions.get((address, size))

    # ------------------------------------------------------------------ refresh
    def refresh_all(self) -> None:
        for r in self._refreshers:
            r()

    def refreshers_for(self, ranges: Sequence[tuple[int, int]]) -> tuple[Callable[[], None], ...]:
        """The refresh functions of the measurements that overlap any (address, size) of ``ranges``."""
        out = []
        for q, r in zip(self.measurements, self._refreshers):
            if any(a < q.address + q.size and q.address < a + n for a, n in ranges):
                out.append(r)
        return tuple(out)

    def set_page(self, page: int, config: ControllerConfig) -> None:
        """Pack ``config``'s calibration values into ``page`` (0 working, 1 reference)."""
        buf = self.pages[page]
        for q, st in zip(self.characteristics, self._cal_structs):
            lo, hi = q.raw_limits()
            raw = round((float(getattr(config, q.name)) - q.offset) / q.scale)
            st.pack_into(buf, q.address - CAL_BASE, min(max(raw, lo), hi))

    # ------------------------------------------------------------------ access by address
    def region(self, address: int, size: int, page: int) -> tuple[bytearray | bytes, int]:
        """(buffer, offset) holding ``size`` bytes at ``address`` (calibration: of ``page``), else
        ERR_ACCESS_DENIED."""
        for base, buf in ((ID_BASE, self._const), (CAL_BASE, self.pages[page]), (MEAS_BASE, self._meas)):
            if base <= address and address + size <= base + len(buf):
                return buf, address - base
        raise XcpError(ERR_ACCESS_DENIED, f"0x{address:08X}+{size} is outside the memory image")

    def read(self, address: int, size: int, page: int) -> bytes:
        buf, pos = self.region(address, size, page)
        return bytes(buf[pos:pos + size])

    def decode_write(self, address: int, data: bytes) -> dict[str, float]:
        """The calibration values a write of ``data`` at ``address`` to the working page gives: field ->
        physical value, decoded exactly as the UDS write decodes its DID (ecu.diag.description.Field.decode).
        Nothing is written here; outside the calibration segment: ERR_WRITE_PROTECTED / ERR_ACCESS_DENIED."""
        if not (CAL_BASE <= address and address + len(data) <= CAL_BASE + self.cal_size):
            self.region(address, len(data), 0)  # ERR_ACCESS_DENIED if nothing is there
            raise XcpError(ERR_WRITE_PROTECTED, f"0x{address:08X}: not in the calibration segment")
        image = bytearray(self.pages[0])
        image[address - CAL_BASE:address - CAL_BASE + len(data)] = data
        dids = self.description.calibration_dids()
        out: dict[str, float] = {}
        for q, st in zip(self.characteristics, self._cal_structs):
            if q.address < address + len(data) and address < q.address + q.size:
                (raw,) = st.unpack_from(image, q.address - CAL_BASE)
                f = dids[q.name].fields[0]
                out[q.name] = float(f.decode(struct.pack(">" + DTYPES[q.dtype], raw)))
        return out
