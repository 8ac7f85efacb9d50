"""The diagnostic description (``dbc/abs_diag.toml``, packaged into the wheel as ``ecu/data/abs_diag.toml``): DIDs,
DTCs, routines and their scaling, loaded once.

This is the one source for what the ECU's UDS server answers and for how a tester decodes it: the server builds
its tables from :func:`load_description`, the tester builds its udsoncan ``DataIdentifier`` codecs from the same
object (``plant_hil.nodes.diag_tester``), and both encode and decode values with :meth:`Did.encode` / :meth:`Did.decode`
below, so the scaling exists once.

Lookup order for the file: ``$ABS_DIAG`` if set, else the shipped ``abs_diag.toml`` (``ecu.data.data_path``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import struct
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ecu.data import data_path
from ecu.errors import AbsHilError

ENV_DIAG = "ABS_DIAG"
DEFAULT_DIAG_PATH = data_path("abs_diag.toml")

_FORMATS = {"u8": "B", "u16": "H", "i16": "h", "u32": "I", "i32": "i"}
_KINDS = ("identification", "live", "calibration")


class DescriptionError(AbsHilError, ValueError):
    """The diagnostic description is wrong; the message names the file, the entry and what was expected."""


class ValueOutOfRange(AbsHilError, ValueError):
    """A physical value does not fit its field (raw type or declared min/max)."""


@dataclasses.dataclass(frozen=True)
class Field:
    name: str
    type: str  # u8 | u16 | i16 | u32 | i32 | ascii
    scale: float = 1.0
    offset: float = 0.0
    unit: str = ""
    length: int = 0  # bytes: ascii length, else from the type
    minimum: float | None = None  # optional physical limits beyond the raw type's
    maximum: float | None = None

    @property
    def size(self) -> int:
        return self.length if self.type == "ascii" else struct.calcsize(">" + _FORMATS[self.type])

    def raw_limits(self) -> tuple[int, int]:
        n = 8 * self.size
        return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if self.type[0] == "i" else (0, (1 << n) - 1)

    def physical_limits(self) -> tuple[float, float]:
        """Smallest and largest physical value this field can carry (declared limits included)."""
        lo_raw, hi_raw = self.raw_limits()
        a, b = lo_raw * self.scale + self.offset, hi_raw * self.scale + self.offset
        lo, hi = min(a, b), max(a, b)
        if self.minimum is not None:
            lo = max(lo, self.minimum)
        if self.maximum is not None:
            hi = min(hi, self.maximum)
        return lo, hi

    def encode(self, value: Any, *, saturate: bool = False) -> bytes:
        """Physical ``value`` -> bytes. Out of range: ValueOutOfRange, or clamped with ``saturate``."""
        if self.type == "ascii":
            text = str(value).encode("ascii", "replace")[: self.length]
            return text.ljust(self.length, b" ")
        v = float(value)
        if not math.isfinite(v):
            if not saturate:
                raise ValueOutOfRange(f"{self.name}: {value!r} is not a finite number")
            v = 0.0
        lo, hi = self.physical_limits()
        if not lo - 1e-9 * max(1.0, abs(lo)) <= v <= hi + 1e-9 * max(1.0, abs(hi)):
            if not saturate:
                raise ValueOutOfRange(f"{self.name}: {v:g} {self.unit} outside [{lo:g}, {hi:g}]".rstrip())
            v = min(max(v, lo), hi)
        raw = round((v - self.offset) / self.scale)
        rlo, rhi = self.raw_limits()
        raw = min(max(raw, rlo), rhi)
        return struct.pack(">" + _FORMATS[self.type], raw)

    def decode(self, data: bytes) -> Any:
        if self.type == "ascii":
            return data.decode("ascii", "replace").rstrip(" \x00")
        (raw,) = struct.unpack(">" + _FORMATS[self.type], data)
        if self.scale == 1.0 and self.offset == 0.0:
            return raw
        # rounded to the field's resolution: 1500 * 0.0001 reads 0.15, not 0.15000000000000002
        return round(raw * self.scale + self.offset, max(0, math.ceil(-math.log10(self.scale)) + 1))


@dataclasses.dataclass(frozen=True)
class Did:
    id: int
    name: str
    kind: str  # identification | live | calibration
    fields: tuple[Field, ...]
    value: str = ""  # identification: the constant ("@installation": generated per NVM folder)
    calibration: str = ""  # calibration: the ControllerConfig field

    @property
    def size(self) -> int:
        return sum(f.size for f in self.fields)

    @property
    def writable(self) -> bool:
        return self.kind == "calibration"

    def encode(self, value: Any, *, saturate: bool = False) -> bytes:
        """A single-field DID takes its value; a multi-field DID a mapping (or sequence) of its fields."""
        if len(self.fields) == 1:
            return self.fields[0].encode(value, saturate=saturate)
        if isinstance(value, dict):
            return b"".join(f.encode(value[f.name], saturate=saturate) for f in self.fields)
        return b"".join(f.encode(v, saturate=saturate) for f, v in zip(self.fields, value, strict=True))

    def decode(self, data: bytes) -> Any:
        if len(data) != self.size:
            raise ValueError(f"DID 0x{self.id:04X} {self.name}: {len(data)} bytes, expected {self.size}")
        if len(self.fields) == 1:
            return self.fields[0].decode(data)
        out, i = {}, 0
        for f in self.fields:
            out[f.name] = f.decode(data[i:i + f.size])
            i += f.size
        return out


@dataclasses.dataclass(frozen=True)
class Dtc:
    number: int
    name: str
    text: str
    monitor: str
    fdc_fail_step: int
    fdc_pass_step: int
    warning_indicator: bool


@dataclasses.dataclass(frozen=True)
class Routine:
    id: int
    name: str
    text: str
    start: tuple[Field, ...]
    results: tuple[Field, ...]

    @staticmethod
    def pack(fields: tuple[Field, ...], values: Iterable[Any]) -> bytes:
        return b"".join(f.encode(v) for f, v in zip(fields, values, strict=True))

    @staticmethod
    def unpack(fields: tuple[Field, ...], data: bytes) -> dict[str, Any]:
        if len(data) != sum(f.size for f in fields):
            raise ValueError(f"{len(data)} bytes, expected {sum(f.size for f in fields)}")
        out, i = {}, 0
        for f in fields:
            out[f.name] = f.decode(data[i:i + f.size])
            i += f.size
        return out


@dataclasses.dataclass(frozen=True)
class Description:
    path: Path
    physical_request: str
    physical_response: str
    functional_request: str
    padding: int
    security_level: int
    seed_bytes: int
    key_bytes: int
    dids: dict[int, Did]
    dtcs: dict[int, Dtc]
    routines: dict[int, Routine]
    snapshot_record: int
    snapshot_dids: tuple[int, ...]
    ext_records: dict[str, int]  # occurrence_counter / aging_counter / fault_detection_counter -> record number

    def did_by_name(self, name: str) -> Did:
        for d in self.dids.values():
            if d.name == name:
                return d
        raise KeyError(f"no DID named {name!r} in {self.path} (known: {', '.join(d.name for d in self.dids.values())})")

    def dtc_by_name(self, name: str) -> Dtc:
        for d in self.dtcs.values():
            if d.name == name:
                return d
        raise KeyError(f"no DTC named {name!r} in {self.path} (known: {', '.join(d.name for d in self.dtcs.values())})")

    def calibration_dids(self) -> dict[str, Did]:
        """ControllerConfig field -> its DID."""
        return {d.calibration: d for d in self.dids.values() if d.kind == "calibration"}


def description_path() -> Path:
    override = os.environ.get(ENV_DIAG, "").strip()
    return Path(override).expanduser().resolve() if override else DEFAULT_DIAG_PATH


def _field(raw: dict[str, Any], where: str, path: Path) -> Field:
    try:
        t = raw["type"]
        if t != "ascii" and t not in _FORMATS:
            raise DescriptionError(f"{path}: {where}: type {t!r}: expected one of ascii, {', '.join(_FORMATS)}")
        if t == "ascii" and int(raw.get("length", 0)) <= 0:
            raise DescriptionError(f"{path}: {where}: ascii field needs length > 0")
        scale = float(raw.get("scale", 1.0))
        if scale <= 0:
            raise DescriptionError(f"{path}: {where}: scale must be > 0, got {scale}")
        return Field(raw["name"], t, scale, float(raw.get("offset", 0.0)), str(raw.get("unit", "")),
                     int(raw.get("length", 0)), raw.get("min"), raw.get("max"))
    except KeyError as exc:
        raise DescriptionError(f"{path}: {where}: missing key {exc}") from None


@functools.lru_cache(maxsize=4)
def _load(path: Path) -> Description:
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise DescriptionError(f"diagnostic description not found: {path}; set ${ENV_DIAG} or reinstall the "
                               f"package (it ships dbc/abs_diag.toml)") from None
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(f"{path}: not valid TOML ({exc})") from None
    try:
        tr, sec = data["transport"], data["security"]
        dids: dict[int, Did] = {}
        for i, d in enumerate(data["did"]):
            where = f"did[{i}] ({d.get('name', '?')})"
            if d.get("kind") not in _KINDS:
                raise DescriptionError(f"{path}: {where}: kind: expected one of {_KINDS}, got {d.get('kind')!r}")
            if not 0 <= int(d["id"]) <= 0xFFFF or d["id"] in dids:
                raise DescriptionError(f"{path}: {where}: id 0x{d['id']:X}: expected a unique 16-bit DID")
            fields = tuple(_field(f, f"{where}.fields[{j}]", path) for j, f in enumerate(d["fields"]))
            if d["kind"] == "calibration" and (len(fields) != 1 or not d.get("calibration")):
                raise DescriptionError(f"{path}: {where}: a calibration DID has one field and names its "
                                       f"ControllerConfig field in 'calibration'")
            dids[int(d["id"])] = Did(int(d["id"]), d["name"], d["kind"], fields, str(d.get("value", "")),
                                     str(d.get("calibration", "")))
        dtcs: dict[int, Dtc] = {}
        for i, d in enumerate(data["dtc"]):
            n = int(d["number"])
            if not 0 < n <= 0xFFFFFF or n in dtcs:
                raise DescriptionError(f"{path}: dtc[{i}]: number 0x{n:X}: expected a unique 3-byte DTC")
            fail, pas = int(d["fdc_fail_step"]), int(d["fdc_pass_step"])
            if not (1 <= fail <= 127 and 1 <= pas <= 128):
                raise DescriptionError(f"{path}: dtc[{i}]: fdc steps: expected fail 1..127, pass 1..128")
            dtcs[n] = Dtc(n, d["name"], d["text"], d["monitor"], fail, pas, bool(d.get("warning_indicator", False)))
        routines: dict[int, Routine] = {}
        for i, r in enumerate(data.get("routine", [])):
            routines[int(r["id"])] = Routine(
                int(r["id"]), r["name"], r.get("text", ""),
                tuple(_field(f, f"routine[{i}].start[{j}]", path) for j, f in enumerate(r.get("start", []))),
                tuple(_field(f, f"routine[{i}].results[{j}]", path) for j, f in enumerate(r.get("results", []))))
        snap = data["snapshot"]
        snapshot_dids = tuple(int(x) for x in snap["dids"])
        for x in snapshot_dids:
            if x not in dids:
                raise DescriptionError(f"{path}: snapshot.dids: 0x{x:04X} is not a DID of this file")
        ext = {k: int(v) for k, v in data["extended_data"].items()}
        return Description(path, tr["physical_request"], tr["physical_response"], tr["functional_request"],
                           int(tr.get("padding", 0xCC)), int(sec["level"]), int(sec["seed_bytes"]),
                           int(sec["key_bytes"]), dids, dtcs, routines, int(snap["record"]), snapshot_dids, ext)
    except KeyError as exc:
        raise DescriptionError(f"{path}: missing table or key {exc}") from None


def load_description(path: str | Path | None = None) -> Description:
    """The parsed description (cached per path)."""
    return _load(Path(path).resolve() if path else description_path())
