"""Four-wheel braking scenarios from TOML: a road per side, the vehicle's parameters, the ECU's tables.

A scenario file::

    name = "paper_4w"
    vehicle = "four_wheel"          # required: marks a four-wheel scenario
    [run]                           # RunParams (initial_speed_mps, max_time_s, vehicle_substeps, ...)
    [road]                          # both sides: by + [[road.segments]] as in a quarter-car scenario
    by = "time"                     # segments count from the braking start (time s, or distance m)
    [[road.segments]]
    start = 0.0
    mu_peak = 0.9
    surface = "dry"
    [road.left] / [road.right]      # or each side on its own (its own by and segments; left = FL, RL)
    [chassis] [brake] [modulator] [tyre] [driver] [sensor]   # four_wheel_config overrides
    [controller]                    # ecu.config.ControllerConfig overrides (the per-wheel MMAC cores)
    [abs]                           # the four-channel ECU's table, validated by its own loader

By distance, a segment's start is where the front wheels are when the car has travelled ``start`` metres since
braking started; the rear wheels reach it a wheelbase later. Every error names the file, the field and what was
expected.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from ecu.comms.can_fd import CanConfig
from ecu.config import ControllerConfig
from ecu.typed_config import ConfigError, from_mapping, load_toml, param
from plant_hil.vehicle.config import RunParams, run_table
from plant_hil.vehicle.four_wheel_config import (
    BrakeParams,
    ChassisParams,
    Driver4WParams,
    ModulatorParams,
    Sensor4WParams,
    TyreParams,
)
from plant_hil.vehicle.scenario import RoadProfile, resolve_scenario_path

#: the value of the top-level ``vehicle`` key that marks a four-wheel scenario
VEHICLE_KIND = "four_wheel"
SIDES = ("left", "right")


@dataclasses.dataclass(frozen=True)
class Road4W:
    """The road under each side: ``left`` under FL and RL, ``right`` under FR and RR."""

    left: RoadProfile = dataclasses.field(default_factory=RoadProfile)
    right: RoadProfile = dataclasses.field(default_factory=RoadProfile)

    def side_of_wheel(self, wheel: int) -> RoadProfile:
        """The profile under wheel ``wheel`` (0 FL, 1 FR, 2 RL, 3 RR)."""
        return self.left if wheel % 2 == 0 else self.right

    @property
    def homogeneous(self) -> bool:
        """Both sides the same single segment."""
        return self.left == self.right and len(self.left.segments) == 1


@dataclasses.dataclass(frozen=True)
class FourWheelScenario:
    """Everything one four-wheel braking run needs."""

    name: str = param("scenario")
    description: str = param("")
    run: RunParams = dataclasses.field(default_factory=RunParams)
    road: Road4W = dataclasses.field(default_factory=Road4W)
    chassis: ChassisParams = dataclasses.field(default_factory=ChassisParams)
    brake: BrakeParams = dataclasses.field(default_factory=BrakeParams)
    modulator: ModulatorParams = dataclasses.field(default_factory=ModulatorParams)
    tyre: TyreParams = dataclasses.field(default_factory=TyreParams)
    driver: Driver4WParams = dataclasses.field(default_factory=Driver4WParams)
    sensor: Sensor4WParams = dataclasses.field(default_factory=Sensor4WParams)
    controller: ControllerConfig = dataclasses.field(default_factory=ControllerConfig)
    #: the frame formats of the rig's bus (``[can] fd``: the DBC's CAN FD frames; ``ecu.comms.can_fd``)
    can: CanConfig = dataclasses.field(default_factory=CanConfig)
    #: the ``[abs]`` table as read (read-only); the four-channel ECU's loader validates it
    abs: Mapping[str, Any] = dataclasses.field(default_factory=lambda: MappingProxyType({}), compare=False)
    #: the file it was read from ("" if built in code), for the ECU loader's messages
    source: str = dataclasses.field(default="", compare=False)

    @property
    def vehicle(self) -> str:
        """The vehicle kind, ``"four_wheel"``."""
        return VEHICLE_KIND


_TOP = ("name", "description", "vehicle", "run", "road", "chassis", "brake", "modulator", "tyre", "driver", "sensor",
        "controller", "abs", "can")
_SECTIONS: dict[str, type] = {"chassis": ChassisParams, "brake": BrakeParams, "modulator": ModulatorParams,
                              "tyre": TyreParams, "driver": Driver4WParams, "sensor": Sensor4WParams}


def _side(table: Any, source: str, path: str) -> RoadProfile:
    if not isinstance(table, Mapping):
        raise ConfigError(source, path, "a table with by and [[segments]]", table)
    if "segments" not in table:
        raise ConfigError(source, path + ".segments", "at least one [[" + path + ".segments]] (the surface under "
                          + ("FL and RL" if path.endswith("left") else "FR and RR" if path.endswith("right")
                             else "every wheel") + ")")
    return from_mapping(RoadProfile, table, source=source, prefix=path + ".")


def road_from_mapping(table: Any, *, source: str) -> Road4W:
    """``[road]``: by + segments for both sides, and/or ``[road.left]`` / ``[road.right]`` per side (a side not
    given takes the both-sides segments; with none, both sides must be given)."""
    if table is None:
        raise ConfigError(source, "road", "a [road] table: by and [[road.segments]] for both sides, "
                          "or [road.left] and [road.right]")
    if not isinstance(table, Mapping):
        raise ConfigError(source, "road", "a table", table)
    for key in table:
        if key not in ("by", "segments", *SIDES):
            raise ConfigError(source, f"road.{key}", "a side 'left' or 'right', or 'by' / 'segments' for both sides "
                              "(unknown key)")
    both = None
    common = {k: table[k] for k in ("by", "segments") if k in table}
    if "segments" in common:
        both = _side(common, source, "road")
    elif "by" in common and not all(s in table for s in SIDES):
        raise ConfigError(source, "road.segments", "at least one [[road.segments]] (the surface under every wheel)")
    sides: dict[str, RoadProfile] = {}
    for s in SIDES:
        if s in table:
            sides[s] = _side(table[s], source, f"road.{s}")
        elif both is not None:
            sides[s] = both
        else:
            other = "FR and RR" if s == "right" else "FL and RL"
            raise ConfigError(source, f"road.{s}", f"a [road.{s}] table with segments (the surface under {other}), "
                              "or [[road.segments]] for both sides")
    return Road4W(left=sides["left"], right=sides["right"])


def scenario4w_from_mapping(data: Mapping[str, Any], *, source: str) -> FourWheelScenario:
    """Validate a parsed four-wheel scenario table (ConfigError naming ``source``, the field and the expectation)."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, "<root>", "a table", data)
    for key in data:
        if key not in _TOP:
            raise ConfigError(source, key, f"one of the known fields {sorted(_TOP)} (unknown key)")
    kind = data.get("vehicle")
    if kind != VEHICLE_KIND:
        raise ConfigError(source, "vehicle", f'"{VEHICLE_KIND}" (this loader reads four-wheel scenarios)', kind)
    kwargs: dict[str, Any] = {}
    for key in ("name", "description"):
        if key in data:
            if not isinstance(data[key], str):
                raise ConfigError(source, key, "a string", data[key])
            kwargs[key] = data[key]
    run = from_mapping(RunParams, run_table(data.get("run", {}), source=source), source=source, prefix="run.")
    kwargs["run"] = run
    kwargs["road"] = road_from_mapping(data.get("road"), source=source)
    for key, cls in _SECTIONS.items():
        if key in data:
            kwargs[key] = from_mapping(cls, data[key], source=source, prefix=key + ".")
    ctrl = data.get("controller", {})
    if not isinstance(ctrl, Mapping):
        raise ConfigError(source, "controller", "a table", ctrl)
    if "period_s" not in ctrl:
        ctrl = {**ctrl, "period_s": run.control_period_s}
    controller = from_mapping(ControllerConfig, ctrl, source=source, prefix="controller.")
    if abs(controller.period_s - run.control_period_s) > 1e-15:
        raise ConfigError(source, "controller.period_s", f"equal to run.control_period_s ({run.control_period_s} s)",
                          controller.period_s)
    kwargs["controller"] = controller
    kwargs["can"] = from_mapping(CanConfig, data.get("can", {}), source=source, prefix="can.")
    table = data.get("abs", {})
    if not isinstance(table, Mapping):
        raise ConfigError(source, "abs", "a table", table)
    kwargs["abs"] = MappingProxyType(dict(table))
    kwargs["source"] = source
    sc = FourWheelScenario(**kwargs)
    _check_tipping(sc, source)
    return sc


def scenario4w_to_dict(sc: FourWheelScenario) -> dict[str, Any]:
    """The scenario as a table :func:`scenario4w_from_mapping` reads back to an equal scenario (every default of
    the vehicle's sections explicit; ``[abs]`` as read, its loader fills its defaults)."""
    d: dict[str, Any] = {}
    for f in dataclasses.fields(sc):
        if f.name in ("abs", "source") or (f.name == "can" and sc.can == CanConfig()):
            continue  # [can] only where it differs from Classical CAN
        v = getattr(sc, f.name)
        d[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    d["vehicle"] = VEHICLE_KIND
    d["abs"] = copy.deepcopy(dict(sc.abs))
    return d


def _check_tipping(sc: FourWheelScenario, source: str) -> None:
    """At the road's highest peak friction the rear axle must keep a load: mu h < a (CoG to front axle)."""
    from plant_hil.vehicle.physical_limit import peak_friction

    mu_max = max(peak_friction(seg.shape)[0] for prof in (sc.road.left, sc.road.right) for seg in prof.segments)
    h_max = sc.chassis.cog_to_front_axle_m / mu_max
    if sc.chassis.cog_height_m >= h_max:
        raise ConfigError(source, "chassis.cog_height_m",
                          f"< {h_max:.3f} m (cog_to_front_axle_m / peak friction {mu_max:.2f}: above it the rear "
                          "axle lifts when braking at the road's peak)", sc.chassis.cog_height_m)


def resolve_scenario4w_path(path: str | Path) -> Path:
    """``path`` as given if it exists, else the packaged scenario of that name (``paper_4w``, ``r13h_split_mu``),
    else ``path`` unchanged (loading it then says which packaged names exist)."""
    return resolve_scenario_path(path)


def is_four_wheel_file(path: str | Path) -> bool:
    """True if ``path`` (a file or packaged scenario name) is a TOML file with ``vehicle = "four_wheel"``.
    A missing or unreadable file is not one (its loader then reports it)."""
    p = resolve_scenario4w_path(path)
    if not p.is_file():
        return False
    try:
        data = load_toml(p)
    except ConfigError:
        return False
    return data.get("vehicle") == VEHICLE_KIND


def load_scenario4w(path: str | Path) -> FourWheelScenario:
    """Read and validate a four-wheel scenario file or packaged name (ConfigError on any problem)."""
    from plant_hil import data

    p = resolve_scenario4w_path(path)
    if not p.is_file():
        raise ConfigError(str(p), "<file>", data.expected("scenario"))
    table = load_toml(p)
    if "name" not in table:
        table["name"] = p.stem
    return scenario4w_from_mapping(table, source=str(p))


__all__ = ["ConfigError", "FourWheelScenario", "Road4W", "VEHICLE_KIND", "is_four_wheel_file", "load_scenario4w",
           "resolve_scenario4w_path", "road_from_mapping", "scenario4w_from_mapping", "scenario4w_to_dict"]
