"""The bus contract: locate, load (once) and query ``abs.dbc`` (the repository's ``dbc/abs.dbc``, packaged into
the wheel as ``ecu/data/abs.dbc``; ``ecu.data.data_path`` finds it in either).

Everything about a frame (ID, layout, scale, range, cycle time, E2E data IDs) comes from the DBC; code asks this
module by frame name and never hard-codes an ID or a byte offset.

Lookup order for the file: ``$ABS_DBC`` if set, else the shipped ``abs.dbc`` (``ecu.data.data_path``).

``python -m ecu.comms.dbc`` prints the frame table and the worst-case bus load.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can.typechecking
import cantools
from cantools.database.can import Database, Message

from ecu.data import data_path
from ecu.errors import AbsHilError

#: Environment variable that overrides the DBC location.
ENV_DBC = "ABS_DBC"
#: The shipped bus contract (``dbc/abs.dbc``, in the wheel: the ECU is flashed with it).
DEFAULT_DBC_PATH = data_path("abs.dbc")
#: Bit rate used for the bus-load figure when the DBC has no ``Baudrate`` attribute (chassis CAN is 500 kbit/s).
DEFAULT_BITRATE_BPS = 500_000


class DbcError(AbsHilError, RuntimeError):
    """The bus contract is missing, unreadable or lacks something the code relies on."""


def dbc_path() -> Path:
    """Path of the DBC in use: ``$ABS_DBC`` if set (non-empty), else the shipped ``dbc/abs.dbc``."""
    override = os.environ.get(ENV_DBC, "").strip()
    return Path(override).expanduser().resolve() if override else DEFAULT_DBC_PATH


@functools.lru_cache(maxsize=4)
def _load(path: Path) -> Database:
    origin = f"${ENV_DBC}" if os.environ.get(ENV_DBC, "").strip() else "the default location"
    if not path.is_file():
        raise DbcError(
            f"CAN database not found: {path} (from {origin}). "
            f"Set {ENV_DBC}=/path/to/abs.dbc or reinstall the package (it ships dbc/abs.dbc)."
        )
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types for a bad file
        raise DbcError(f"cannot parse CAN database {path} (from {origin}): {exc}") from exc
    if not isinstance(db, Database):  # database_format="dbc" always yields a CAN database
        raise DbcError(f"{path}: not a CAN database (got {type(db).__name__})")
    return db


def clear_cache() -> None:
    """Forget the loaded CAN databases (after changing ``$ABS_DBC`` or the file)."""
    _load.cache_clear()


def load_db() -> Database:
    """The parsed DBC (cantools ``Database``), loaded once per path and cached."""
    return _load(dbc_path())


#: former frame names users' tests and tools may still use: the vehicle's truth frames were "PlantTruth"
FRAME_ALIASES = {"PlantTruth": "VehicleTruth", "PlantTruth4W": "VehicleTruth4W"}


def message(name: str) -> Message:
    """The cantools message object for frame ``name`` (e.g. ``"WheelSpeed"``; a name of ``FRAME_ALIASES`` gives
    the frame it was renamed to)."""
    db = load_db()
    try:
        return db.get_message_by_name(FRAME_ALIASES.get(name, name))
    except KeyError:
        known = ", ".join(m.name for m in db.messages)
        raise DbcError(f"frame {name!r} is not in {dbc_path()} (frames: {known})") from None


def messages() -> dict[str, Message]:
    """All frames of the contract by name, in DBC order."""
    return {m.name: m for m in load_db().messages}


def frame_id(name: str) -> int:
    """Arbitration ID of frame ``name``."""
    return message(name).frame_id


def cycle_time_s(name: str) -> float:
    """Transmission period of frame ``name`` in seconds, from its ``GenMsgCycleTime`` attribute (ms)."""
    msg = message(name)
    if not msg.cycle_time:
        raise DbcError(f"frame {name!r} (0x{msg.frame_id:03X}) has no GenMsgCycleTime attribute in {dbc_path()}")
    return msg.cycle_time / 1000.0


def cycle_times_s() -> dict[str, float]:
    """``{frame name: period in s}`` for every frame."""
    return {name: cycle_time_s(name) for name in messages()}


def message_attribute(name: str, attribute: str, default: Any = None) -> Any:
    """Value of the DBC message attribute ``attribute`` (``BA_ ... BO_``) of frame ``name``, else its default."""
    msg = message(name)
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    if attribute in attrs:
        return attrs[attribute].value
    specifics = load_db().dbc
    definitions = specifics.attribute_definitions if specifics is not None else {}
    if attribute in definitions and definitions[attribute].default_value is not None:
        return definitions[attribute].default_value
    return default


def bitrate_bps() -> int:
    """Nominal bit rate of the bus, from the database ``Baudrate`` attribute."""
    buses = load_db().buses
    if buses and buses[0].baudrate:
        return int(buses[0].baudrate)
    return DEFAULT_BITRATE_BPS


def can_filters(*names: str) -> list[can.typechecking.CanFilter]:
    """python-can ``can_filters`` that pass exactly the frames ``names`` (11-bit IDs)."""
    return [{"can_id": frame_id(n), "can_mask": 0x7FF, "extended": False} for n in names]


def frame_bits_worst_case(data_bytes: int, extended_id: bool = False) -> int:
    """Worst-case length on the wire of a classic CAN data frame, in bits, including the 3-bit interframe space.

    C = g + 8 s + 13 + floor((g + 8 s - 1) / 4), g = 34 (11-bit ID) or 54 (29-bit ID), s = data bytes:
    the stuff-bit bound of Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability analysis:
    refuted, revisited and revised", Real-Time Systems 35 (2007), eq. (15). 8 bytes, 11-bit ID: 135 bits.
    """
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {data_bytes}")
    g = 54 if extended_id else 34
    return g + 8 * data_bytes + 13 + (g + 8 * data_bytes - 1) // 4


@dataclass(frozen=True)
class FrameLoad:
    name: str
    frame_id: int
    period_s: float
    bits: int  # worst-case bits per frame
    bits_per_s: float


@dataclass(frozen=True)
class BusLoad:
    bitrate_bps: int
    frames: tuple[FrameLoad, ...]

    @property
    def bits_per_s(self) -> float:
        return sum(f.bits_per_s for f in self.frames)

    @property
    def load(self) -> float:
        """Worst-case utilisation, 0..1 (can exceed 1: then the schedule is infeasible)."""
        return self.bits_per_s / self.bitrate_bps


#: GenMsgSendType of frames that flow only while a tester talks (ISO-TP): not part of the cyclic schedule.
ON_REQUEST = "OnRequest"


#: GenMsgSendType of rig-only frames that a vehicle bus never carries (the lockstep tick): never in the load.
RIG_ONLY = "NoMsgSendType"


#: DBC message attribute naming the rig configuration that sends a frame, and its value for "every rig".
RIG_ATTRIBUTE = "RigVehicle"
RIG_ANY = "Any"


#: How the DBC comment of a frame that only the rig sends and no vehicle bus carries begins (its ground truth).
RIG_ONLY_COMMENT = "Rig-only"


def untimed_frames() -> tuple[str, ...]:
    """Frames no vehicle bus carries, so a timed bus gives them no wire time: the lockstep tick (``RIG_ONLY``
    send type) and the rig's ground truth (comment ``Rig-only ...``), in DBC order."""
    return tuple(n for n, m in messages().items()
                 if m.send_type == RIG_ONLY or str(m.comment or "").startswith(RIG_ONLY_COMMENT))


def rig_vehicle(name: str) -> str:
    """Rig configuration that sends frame ``name`` (``RigVehicle``: "Any", "QuarterCar" or "FourWheel").

    cantools gives an explicit ENUM value as its index and the default as its name; both are returned as names."""
    value = message_attribute(name, RIG_ATTRIBUTE, RIG_ANY)
    if isinstance(value, int):
        specifics = load_db().dbc
        definition = specifics.attribute_definitions.get(RIG_ATTRIBUTE) if specifics is not None else None
        choices = list(definition.choices or ()) if definition is not None else []
        if not 0 <= value < len(choices):
            raise DbcError(f"frame {name!r} in {dbc_path()}: {RIG_ATTRIBUTE} {value} is not one of {choices}")
        return str(choices[value])
    return str(value)


def rig_configurations() -> tuple[str, ...]:
    """The rig configurations of the DBC (the ``RigVehicle`` values but "Any"), in definition order."""
    specifics = load_db().dbc
    definition = specifics.attribute_definitions.get(RIG_ATTRIBUTE) if specifics is not None else None
    if definition is None:
        return ()
    return tuple(str(c) for c in definition.choices or () if c != RIG_ANY)


def rig_frames(rig: str, *, fd: bool = False) -> tuple[str, ...]:
    """Frames on the bus of rig configuration ``rig``: its own and those of every rig ("Any"), in DBC order;
    the CAN FD frames (``fd_frames``) only with ``fd`` (a Classical CAN bus never carries them)."""
    known = rig_configurations()
    if rig not in known:
        raise DbcError(f"rig configuration {rig!r} is not in {dbc_path()} ({RIG_ATTRIBUTE}: {', '.join(known)})")
    return tuple(n for n, m in messages().items() if rig_vehicle(n) in (RIG_ANY, rig) and (fd or not m.is_fd))


#: The message attribute of Vector's tools that says whether an FD frame switches to the data bit rate.
BRS_ATTRIBUTE = "CANFD_BRS"


def fd_frames() -> tuple[str, ...]:
    """The CAN FD frames of the DBC (``VFrameFormat`` StandardCAN_FD / ExtendedCAN_FD), in DBC order: sent only
    on a CAN FD bus, never part of a Classical CAN bus's load."""
    return tuple(n for n, m in messages().items() if m.is_fd)


def bitrate_switch(name: str) -> bool:
    """Whether frame ``name`` is sent with bit rate switching (FD frames: ``CANFD_BRS``, Vector's default 1;
    a Classical CAN frame never switches). cantools gives an explicit ENUM value as its index ("0", "1")."""
    if not message(name).is_fd:
        return False
    return str(message_attribute(name, BRS_ATTRIBUTE, "1")) == "1"


def on_request_frames(*, fd: bool = False) -> tuple[str, ...]:
    """Frames sent on request only (the diagnostic ISO-TP link, XCP), by name; their CAN FD frames
    (``fd_frames``) only with ``fd``, like ``rig_frames`` (the Classical bus loads count the Classical ones)."""
    return tuple(n for n, m in messages().items() if m.send_type == ON_REQUEST and (fd or not m.is_fd))


def bus_load(bitrate: int | None = None, *, on_request: bool = False, rig: str | None = None) -> BusLoad:
    """Worst-case bus load of the contract: every frame at its DBC cycle time, worst-case bit stuffing.

    Frames sent on request (diagnostics) are left out unless ``on_request``: then they count at their minimum
    interval, i.e. the load while a diagnostic transfer runs. Rig-only frames (``RIG_ONLY``: the lockstep tick)
    are never counted: a vehicle bus does not carry them, nor are the CAN FD frames (``fd_frames``: sent only on
    an FD bus). ``rig``: only the frames of that rig configuration (``rig_frames``); None counts every frame of
    the DBC as if all rigs shared one bus."""
    rate = bitrate or bitrate_bps()
    frames = []
    names = set(rig_frames(rig)) if rig is not None else None
    for name, msg in messages().items():
        if names is not None and name not in names:
            continue
        if (msg.send_type == ON_REQUEST and not on_request) or msg.send_type == RIG_ONLY or msg.is_fd:
            continue
        period = cycle_time_s(name)
        bits = frame_bits_worst_case(msg.length, msg.is_extended_frame)
        frames.append(FrameLoad(name, msg.frame_id, period, bits, bits / period))
    return BusLoad(rate, tuple(sorted(frames, key=lambda f: f.frame_id)))


def bus_loads_per_rig(bitrate: int | None = None, *, on_request: bool = False) -> dict[str, BusLoad]:
    """``{rig configuration: its worst-case bus load}`` for every configuration of the DBC."""
    return {rig: bus_load(bitrate, on_request=on_request, rig=rig) for rig in rig_configurations()}


def worst_rig_load(bitrate: int | None = None) -> tuple[str, float]:
    """The rig configuration with the highest worst-case load and that load (0..1), diagnostics on request
    counted at their minimum interval (one ISO-TP transfer running: the worst the bus sees)."""
    loads = bus_loads_per_rig(bitrate)
    diag = diagnostic_load(bitrate)
    rig = max(loads, key=lambda r: loads[r].load)
    return rig, loads[rig].load + diag


def diagnostic_load(bitrate: int | None = None) -> float:
    """Load (0..1) of one ISO-TP transfer at its minimum frame interval (half duplex: one frame at a time)."""
    rate = bitrate or bitrate_bps()
    diag = on_request_frames()
    if not diag:
        return 0.0
    return max(frame_bits_worst_case(message(n).length) / cycle_time_s(n) for n in diag) / rate


def format_frame_table() -> str:
    """Human-readable table: ID, name, cycle, sender, signals (unit, scale, range)."""
    lines = []
    for msg in sorted(load_db().messages, key=lambda m: m.frame_id):
        lines.append(
            f"0x{msg.frame_id:03X} {msg.name:<14} {msg.cycle_time:>3} ms  {msg.length} B  "
            f"{('CAN FD' + (' BRS' if bitrate_switch(msg.name) else '') + '  ') if msg.is_fd else ''}"
            f"{','.join(msg.senders)} -> {','.join(sorted(msg.receivers))}"
        )
        for sig in msg.signals:
            kind = "float32" if sig.is_float else f"{sig.length} bit{'s' if sig.length > 1 else ''}"
            mux = f" (mux {min(sig.multiplexer_ids)}..{max(sig.multiplexer_ids)})" if sig.multiplexer_ids else ""
            mux = " (multiplexer)" if sig.is_multiplexer else mux
            lines.append(
                f"      {sig.name:<20} @{sig.start:<2} {kind:<8} scale {sig.scale:<8g} offset {sig.offset:<5g} "
                f"[{sig.minimum:g} .. {sig.maximum:g}] {sig.unit or ''}{mux}"
            )
    return "\n".join(lines)


def format_bus_load(load: BusLoad | None = None, rig: str | None = None) -> str:
    load = load or bus_load(rig=rig)
    on = f" on the {rig} rig" if rig else ""
    lines = [f"worst-case bus load{on} at {load.bitrate_bps / 1000:g} kbit/s (11-bit IDs, worst-case stuffing):"]
    for f in load.frames:
        lines.append(
            f"  0x{f.frame_id:03X} {f.name:<14} every {f.period_s * 1e3:g} ms x {f.bits} bit = "
            f"{f.bits_per_s / 1000:7.1f} kbit/s ({100 * f.bits_per_s / load.bitrate_bps:5.1f} %)"
        )
    lines.append(f"  total {load.bits_per_s / 1000:.1f} kbit/s = {100 * load.load:.1f} %")
    diag = on_request_frames()
    if diag:
        one = max(frame_bits_worst_case(message(n).length) / cycle_time_s(n) for n in diag)
        lines.append(f"  + diagnostics on request ({', '.join(diag)}): one frame per {min(cycle_time_s(n) for n in diag) * 1e3:g} ms "
                     f"while a transfer runs = {100 * one / load.bitrate_bps:.1f} % (half duplex)")
    return "\n".join(lines)


def format_rig_loads(bitrate: int | None = None) -> str:
    """Every rig configuration's worst-case load table, then the worst one with a diagnostic transfer running."""
    parts = [format_bus_load(load, rig) for rig, load in bus_loads_per_rig(bitrate).items()]
    rig, worst = worst_rig_load(bitrate)
    parts.append(f"worst case: the {rig} rig with a diagnostic transfer running = {100 * worst:.1f} % "
                 f"of {(bitrate or bitrate_bps()) / 1000:g} kbit/s")
    return "\n\n".join(parts)


def main() -> None:
    print(f"DBC: {dbc_path()}")
    print(format_frame_table())
    print()
    print(format_rig_loads())


if __name__ == "__main__":
    main()
