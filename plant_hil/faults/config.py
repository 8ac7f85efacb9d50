"""Fault files: what the fault-injection node sends and which scheduled events the runner executes.

A fault file is TOML, validated into frozen dataclasses (``ecu.typed_config.from_mapping``): an unknown key, a
wrong type or an impossible value is a :class:`~ecu.typed_config.ConfigError` naming the file, the field and
what was expected (``abs-hil`` exits 2 on it)::

    description = "..."
    clock = "sim"              # times below: "sim" = VehicleTruth.SimTime_s (s since braking started),
                               #              "wall" = s since the vehicle started sending
    seed = 1                   # every random choice of the injector (bits flipped, babble payloads)
    node_exit_timeout_s = 5.0  # after stop_bus_server every node must exit (non-zero) within this

    [[babble]]                 # a babbling node flooding the bus
    frame = "WheelSpeed"       # ... with this frame's ID, or
    id = 0x000                 # ... with any 11-bit ID (0x000 wins arbitration on a real bus)
    rate_hz = 2000.0
    payload = "random"         # "random" | "zeros" | "ones"
    dlc = 8
    start_s = 1.0              # window on `clock`; stop_s omitted = until the end
    stop_s = 2.0

    [[corrupt]]                # faulty copies of observed E2E frames (WheelSpeed, BrakeCmd; on the four-wheel
                               # rig WheelSpeedFront, WheelSpeedRear, Inertial, BrakePressureCmd)
    frame = "WheelSpeed"
    kind = "bad_crc"           # bad_crc | bit_flip | wrong_dlc | out_of_range | stuck_counter | skip_counter
                               # | duplicate | replay
    every_n = 10               # one copy per n genuine frames (or probability = 0.05: a seeded draw per frame)
    bits = 1                   # bit_flip only: bits flipped
    dlc = 7                    # wrong_dlc only: the DLC sent
    age_frames = 3             # replay only: resend the genuine frame seen this many frames ago

    [[events]]                 # executed by `abs-hil run` (the injector alone ignores them)
    at_s = 2.0
    action = "kill_ecu"        # kill_ecu (SIGKILL) | restart_ecu | stop_bus_server
    signal = "KILL"            # stop_bus_server only: "KILL" (crash) or "TERM" (orderly stop)

    [sensor_path]              # path faults (drop/delay/duplicate/reorder): handed to the vehicle's
    [command_path]             # --link-faults (plant_hil.nodes.link_faults) unchanged; validated there

What each corrupt kind does to the ECU's (or the vehicle's) receive check (``ecu.rx_guard.GuardedReceiver``:
range before counter, and a rejected frame moves no counter state, so no copy costs a genuine frame; the
plain ``codec.Receiver`` also rejects the genuine frame after an out_of_range, skip_counter or replay copy),
profile 2 and max delta 2:

=============  =======================================================  =====================================
kind           the copy                                                 receiver verdict
=============  =======================================================  =====================================
bad_crc        genuine payload, CRC byte xor a non-zero byte            BAD_CRC
bit_flip       genuine payload with ``bits`` random bits flipped         BAD_CRC (always for bits <= 3: CRC-8
                                                                        H2F has Hamming distance 4 here)
wrong_dlc      genuine payload cut or zero-padded to ``dlc``             BAD_DLC
out_of_range   next counter, valid CRC, a physical signal above its     OUT_OF_RANGE
               DBC maximum
stuck_counter  genuine content, valid CRC, counter frozen at the value  COUNTER_REPEATED / _SKIPPED (or, by
               seen when the window opened                              chance, accepted: its content is real)
skip_counter   genuine content, counter + max_delta + 3, valid CRC      COUNTER_SKIPPED
duplicate      the genuine frame again                                  COUNTER_REPEATED (or _SKIPPED if it
                                                                        arrives after the next genuine one)
replay         the genuine frame of ``age_frames`` frames ago            COUNTER_SKIPPED
=============  =======================================================  =====================================
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ecu.typed_config import ConfigError, from_mapping, load_toml, param
from plant_hil.faults.kinds import corrupt_kinds
from plant_hil.faults.vehicle_frames import E2E_FRAMES, VehicleFrames, vehicle_of_frames

CLOCKS = ("sim", "wall")
PAYLOADS = ("random", "zeros", "ones")
#: The corrupt kinds (``plant_hil.faults.kinds``, the one registry; plugins included).
CORRUPT_KINDS = tuple(corrupt_kinds())
#: Fields of ``[[corrupt]]`` that only one kind uses.
KIND_ONLY_FIELDS = {k.only_field: k.name for k in corrupt_kinds().values() if k.only_field}
ACTIONS = ("kill_ecu", "restart_ecu", "stop_bus_server")
SIGNALS = ("KILL", "TERM")
#: Tables handed to the vehicle's path-fault layer (plant_hil.nodes.link_faults) as they are.
PATH_TABLES = ("sensor_path", "command_path")


def _check_window(start_s: float, stop_s: float | None) -> None:
    if stop_s is not None and stop_s <= start_s:
        raise ValueError(f"stop_s: greater than start_s ({start_s}), got {stop_s}")


def _check_frame(frame: str) -> None:
    if frame not in E2E_FRAMES:
        raise ValueError(f"frame: one of {list(E2E_FRAMES)} (the E2E-protected frames of the quarter car's or the "
                         f"four-wheel rig's loop), got {frame!r}")


@dataclass(frozen=True)
class BabbleFault:
    """A babbling node: frames of one ID at a steady rate, whatever else is on the bus."""

    frame: str = param("", source="either frame (its DBC ID) or id")
    id: int = param(-1, ge=-1, le=0x7FF, source="11-bit ID; -1 = take frame's ID")
    rate_hz: float = param(1000.0, gt=0, le=20000.0, unit="Hz",
                           source="bounded: python-can-remote carries ~32k frames/s here (docs/sources.md)")
    payload: str = param("random", source="random bytes (seeded), all zeros or all ones")
    dlc: int = param(8, ge=0, le=8, source="classic CAN")
    start_s: float = param(0.0, ge=0, unit="s")
    stop_s: float | None = param(None, ge=0, unit="s", source="None: until the end")

    def __post_init__(self) -> None:
        if (self.frame == "") == (self.id < 0):
            raise ValueError(f"frame: exactly one of frame (a DBC frame name) or id (0..0x7FF), got "
                             f"frame={self.frame!r}, id={self.id}")
        if self.frame:
            _check_frame(self.frame)
        if self.payload not in PAYLOADS:
            raise ValueError(f"payload: one of {list(PAYLOADS)}, got {self.payload!r}")
        _check_window(self.start_s, self.stop_s)


@dataclass(frozen=True)
class CorruptFault:
    """Faulty copies of the genuine frames of ``frame``, sent right after the genuine one."""

    frame: str = param("WheelSpeed")
    kind: str = param("bad_crc")
    every_n: int = param(0, ge=0, le=1_000_000, source="0: use probability")
    probability: float = param(0.0, ge=0.0, le=1.0, source="0: use every_n")
    bits: int = param(1, ge=1, le=64, source="bit_flip: 1 bit, the classic single-event upset")
    dlc: int = param(7, ge=0, le=8, source="wrong_dlc: one byte short")
    age_frames: int = param(3, ge=1, le=64, source="replay: beyond max delta 2, so the receiver must reject it "
                                                   "(ages 16 n - 1, 16 n - 2 are refused: E2E cannot tell them)")
    start_s: float = param(0.0, ge=0, unit="s")
    stop_s: float | None = param(None, ge=0, unit="s", source="None: until the end")

    def __post_init__(self) -> None:
        _check_frame(self.frame)
        kinds = corrupt_kinds()
        if self.kind not in kinds:
            raise ValueError(f"kind: one of {list(kinds)}, got {self.kind!r}")
        if (self.every_n > 0) == (self.probability > 0):
            raise ValueError(f"every_n: exactly one of every_n >= 1 or probability in (0, 1], got every_n="
                             f"{self.every_n}, probability={self.probability}")
        check = kinds[self.kind].check
        if check is not None:
            check(self)
        _check_window(self.start_s, self.stop_s)


@dataclass(frozen=True)
class ScheduledEvent:
    """Something the runner does to the rig at ``at_s`` on the plan's clock."""

    at_s: float = param(0.0, ge=0, le=600.0, unit="s")
    action: str = param("kill_ecu")
    signal: str = param("KILL", source="stop_bus_server: KILL = the server crashes, TERM = orderly stop")

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"action: one of {list(ACTIONS)}, got {self.action!r}")
        if self.signal not in SIGNALS:
            raise ValueError(f"signal: one of {list(SIGNALS)}, got {self.signal!r}")


@dataclass(frozen=True)
class FaultPlan:
    """A validated fault file (``path_tables`` holds ``[sensor_path]``/``[command_path]`` as read)."""

    description: str = param("")
    clock: str = param("sim", source="simulated time: the same instant in lockstep and real time")
    seed: int = param(1, ge=0, source="seeded so a fault run is repeatable")
    node_exit_timeout_s: float = param(5.0, gt=0, le=60.0, unit="s",
                                       source="measured here: nodes exit ~0.1-0.2 s after the server dies")
    babble: tuple[BabbleFault, ...] = param(())
    corrupt: tuple[CorruptFault, ...] = param(())
    events: tuple[ScheduledEvent, ...] = param(())
    source: str = param("<faults>", source="file the plan came from (set by the loader)")
    path_tables: tuple[tuple[str, Any], ...] = dataclasses.field(default=(), compare=False)

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock: one of {list(CLOCKS)}, got {self.clock!r}")
        vehicle_of_frames(self.frames)  # ValueError for a mix of the two vehicles' frames
        ecu_alive, last_t = True, -1.0
        for i, ev in enumerate(self.events):
            if ev.at_s < last_t:
                raise ValueError(f"events[{i}].at_s: >= events[{i - 1}].at_s ({last_t}): events in time order, "
                                 f"got {ev.at_s}")
            last_t = ev.at_s
            if ev.action == "kill_ecu":
                if not ecu_alive:
                    raise ValueError(f"events[{i}].action: restart_ecu before another kill_ecu (the ECU is "
                                     f"already dead), got 'kill_ecu'")
                ecu_alive = False
            elif ev.action == "restart_ecu":
                if ecu_alive:
                    raise ValueError(f"events[{i}].action: kill_ecu before restart_ecu (the ECU is running), "
                                     f"got 'restart_ecu'")
                ecu_alive = True
            elif ev.action == "stop_bus_server" and i != len(self.events) - 1:
                raise ValueError(f"events[{i}].action: stop_bus_server as the last event (nothing runs after "
                                 f"it), got it before {len(self.events) - 1 - i} more")
            if ev.signal != "KILL" and ev.action != "stop_bus_server":
                raise ValueError(f"events[{i}].signal: only with action 'stop_bus_server' (kill_ecu is always "
                                 f"SIGKILL), got {ev.signal!r}")

    # ---- queries
    @property
    def frames(self) -> set[str]:
        """The frames the plan names (corrupt and babble tables)."""
        return {c.frame for c in self.corrupt} | {b.frame for b in self.babble if b.frame}

    @property
    def vehicle_frames(self) -> VehicleFrames | None:
        """The vehicle whose loop the named frames belong to (None: the plan names none, it fits either)."""
        return vehicle_of_frames(self.frames)

    @property
    def injects(self) -> bool:
        """True if the plan needs the injector node on the bus."""
        return bool(self.babble or self.corrupt)

    @property
    def ecu_dead_at_end(self) -> bool:
        """True if the last ECU event is a kill (the run ends without an ECU, on purpose)."""
        state = True
        for ev in self.events:
            if ev.action == "kill_ecu":
                state = False
            elif ev.action == "restart_ecu":
                state = True
        return not state

    @property
    def stops_bus(self) -> bool:
        return any(ev.action == "stop_bus_server" for ev in self.events)

    def path_faults(self) -> dict[str, Any]:
        """``{"sensor_path": {...}, "command_path": {...}}`` as read (only the tables present)."""
        return dict(self.path_tables)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["path_tables"] = self.path_faults()
        return d


def _precheck_corrupt(items: Any, source: str) -> None:
    """Kind-specific fields given for another kind are a mistake worth naming (bits on a bad_crc...)."""
    if not isinstance(items, list):
        return  # from_mapping names the type error
    for i, item in enumerate(items):
        if not isinstance(item, Mapping):
            continue
        kind = item.get("kind", "bad_crc")
        only = {k.only_field: k.name for k in corrupt_kinds().values() if k.only_field}
        for key, owner in only.items():
            if key in item and kind != owner:
                raise ConfigError(source, f"corrupt[{i}].{key}", f"only with kind '{owner}' (kind here is "
                                                                 f"{kind!r}); remove it")


def plan_from_mapping(data: Mapping[str, Any], *, source: str) -> FaultPlan:
    """Validate a parsed fault file (see the module docstring for the format)."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, "<root>", "a table", data)
    data = dict(data)
    paths = []
    for name in PATH_TABLES:
        if name in data:
            table = data.pop(name)
            if not isinstance(table, Mapping):
                raise ConfigError(source, name, "a table ([sensor_path] / [command_path])", table)
            paths.append((name, dict(table)))
    for forbidden in ("source", "path_tables"):
        if forbidden in data:
            raise ConfigError(source, forbidden, "not set in a fault file (filled in by the loader)")
    if paths:
        try:
            from plant_hil.nodes.link_faults import link_faults_from_mapping
        except ImportError:  # the runner says what is missing when the plan is used
            pass
        else:
            link_faults_from_mapping(dict(paths), source=source)  # ConfigError names [sensor_path].field
    _precheck_corrupt(data.get("corrupt"), source)
    plan = from_mapping(FaultPlan, data, source=source)
    return dataclasses.replace(plan, source=source, path_tables=tuple(paths))


def load_fault_plan(path: str | Path) -> FaultPlan:
    """Read and validate a fault TOML file or packaged fault file name (ConfigError on any problem)."""
    from plant_hil import data

    path = data.locate("faults", path)
    if not path.is_file():
        raise ConfigError(str(path), "<file>", data.expected("faults"))
    return plan_from_mapping(load_toml(path), source=str(path))


def in_window(t_s: float, start_s: float, stop_s: float | None) -> bool:
    """``start_s <= t_s < stop_s`` (stop None: open-ended); NaN time (clock not known yet) is outside."""
    if math.isnan(t_s):
        return False
    return t_s >= start_s and (stop_s is None or t_s < stop_s)
