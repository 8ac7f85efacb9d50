"""Road-surface scenarios from TOML: peak friction as piecewise-constant segments in time or distance.

A scenario file::

    name = "paper"
    [run]                     # RunParams overrides (initial_speed_mps, window_s, ...)
    [road]
    by = "time"               # "time" (s since braking started) or "distance" (m travelled)
    [[road.segments]]
    start = 0.0
    mu_peak = 0.9             # D of the Magic Formula; defaults to the surface's own D
    surface = "dry"           # B, C, E from plant_hil.vehicle.config.SURFACES
    # or the segment's own Magic Formula (a measured tyre): b, c, e together, with mu_peak as D; surface is then
    # only a label. The curve must peak at a slip in (0, 1].
    # b = 8.0
    # c = 1.6
    # e = 0.9
    [vehicle] [actuator] [sensor] [driver] [controller]   # optional overrides

Every error names the file, the field and what was expected.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ecu.config import ControllerConfig
from ecu.typed_config import ConfigError, from_mapping, load_toml, param
from plant_hil.vehicle.config import (
    SURFACES,
    ActuatorParams,
    DriverParams,
    RunParams,
    SensorParams,
    SurfaceShape,
    VehicleParams,
    run_table,
)
from plant_hil.vehicle.tyre import mf_peak_slip


@dataclasses.dataclass(frozen=True)
class RoadSegment:
    """From ``start`` (s or m) on, the road has peak friction ``mu_peak`` with the shape of ``surface``, or with
    the segment's own Magic Formula ``b``, ``c``, ``e`` (all three, and ``mu_peak`` as D; ``surface`` is then a
    label)."""

    start: float = param(0.0, ge=0)
    mu_peak: float | None = param(None, gt=0, le=1.5)
    surface: str = param("dry")
    b: float | None = param(None, gt=0, le=100, source="Magic Formula stiffness factor B of this segment's tyre")
    c: float | None = param(None, gt=0, le=10, source="Magic Formula shape factor C of this segment's tyre")
    e: float | None = param(None, ge=-10, le=1, source="Magic Formula curvature factor E of this segment's tyre")

    def __post_init__(self) -> None:
        given = [n for n in ("b", "c", "e") if getattr(self, n) is not None]
        if given and len(given) < 3:
            missing = [n for n in ("b", "c", "e") if n not in given][0]
            raise ValueError(f"{missing}: given with {' and '.join(given)} (a segment's own Magic Formula needs "
                             "b, c and e)")
        if given:
            if self.mu_peak is None:
                raise ValueError("mu_peak: required with b, c, e (D of the segment's own Magic Formula)")
            assert self.b is not None and self.c is not None and self.e is not None
            where = mf_peak_slip(self.b, self.c, self.e)
            if where is None:
                field = "c" if self.c <= 1.0 else "b"
                raise ValueError(f"{field}: a Magic Formula (b, c, e) = ({self.b}, {self.c}, {self.e}) whose peak lies "
                                 "at a slip in (0, 1]; this one still rises at slip 1")
        elif self.surface not in SURFACES:
            raise ValueError(f"surface: one of {sorted(SURFACES)} (or give b, c, e), got {self.surface!r}")

    @property
    def shape(self) -> SurfaceShape:
        """Magic Formula coefficients with D = mu_peak."""
        if self.b is not None and self.c is not None and self.e is not None and self.mu_peak is not None:
            return SurfaceShape(b=self.b, c=self.c, d=self.mu_peak, e=self.e)
        s = SURFACES[self.surface]
        return SurfaceShape(b=s.b, c=s.c, d=self.mu_peak if self.mu_peak is not None else s.d, e=s.e)


@dataclasses.dataclass(frozen=True)
class RoadProfile:
    """Segments ordered by strictly increasing start; the first starts at 0."""

    by: str = param("time")
    segments: tuple[RoadSegment, ...] = param((RoadSegment(0.0, 0.9, "dry"),))

    def __post_init__(self) -> None:
        if self.by not in ("time", "distance"):
            raise ValueError(f"by: 'time' or 'distance', got {self.by!r}")
        if not self.segments:
            raise ValueError("segments: at least one segment")
        if self.segments[0].start != 0.0:
            raise ValueError(f"segments[0].start: 0 (the road must be defined from the start), got {self.segments[0].start}")
        for i in range(1, len(self.segments)):
            if self.segments[i].start <= self.segments[i - 1].start:
                raise ValueError(f"segments[{i}].start: greater than segments[{i - 1}].start "
                                 f"({self.segments[i - 1].start}); segments must be in order, got {self.segments[i].start}")

    def index_at(self, time_s: float, distance_m: float, hint: int = 0) -> int:
        """Index of the segment in force; ``hint`` (last index) makes the monotone search O(1)."""
        pos = time_s if self.by == "time" else distance_m
        segs = self.segments
        i = hint if 0 <= hint < len(segs) and segs[hint].start <= pos else 0
        while i + 1 < len(segs) and segs[i + 1].start <= pos:
            i += 1
        return i


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Everything one braking run needs."""

    name: str = param("scenario")
    description: str = param("")
    run: RunParams = dataclasses.field(default_factory=RunParams)
    road: RoadProfile = dataclasses.field(default_factory=RoadProfile)
    vehicle: VehicleParams = dataclasses.field(default_factory=VehicleParams)
    actuator: ActuatorParams = dataclasses.field(default_factory=ActuatorParams)
    sensor: SensorParams = dataclasses.field(default_factory=SensorParams)
    driver: DriverParams = dataclasses.field(default_factory=DriverParams)
    controller: ControllerConfig = dataclasses.field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        if abs(self.controller.period_s - self.run.control_period_s) > 1e-15:
            raise ValueError(f"controller.period_s: equal to run.control_period_s ({self.run.control_period_s} s)")


def scenario_from_mapping(data: Mapping[str, Any], *, source: str) -> Scenario:
    """Validate a parsed scenario table; the controller period follows run.control_period_s unless given."""
    data = dict(data)
    if "run" in data:
        data["run"] = run_table(data["run"], source=source)
    run = data.get("run", {})
    ctrl = data.get("controller", {})
    if isinstance(run, Mapping) and isinstance(ctrl, Mapping) and "control_period_s" in run and "period_s" not in ctrl:
        data["controller"] = {**ctrl, "period_s": run["control_period_s"]}
    return from_mapping(Scenario, data, source=source)


#: the folder holding the ``ecu`` and ``plant_hil`` packages (the checkout, or site-packages once installed)
REPO_ROOT = Path(__file__).resolve().parents[2]


def resolve_scenario_path(path: str | Path) -> Path:
    """``path`` as given if it exists, else the packaged scenario of that name (``paper``, ``paper.toml``,
    ``scenarios/paper.toml``: ``plant_hil/data/scenarios/``), so `abs-hil` works from any folder once installed;
    else ``path`` unchanged (loading it then says which packaged names exist)."""
    from plant_hil import data

    return data.locate("scenario", path)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file or packaged scenario name (ConfigError on any problem)."""
    from plant_hil import data

    path = resolve_scenario_path(path)
    if not path.is_file():
        raise ConfigError(str(path), "<file>", data.expected("scenario"))
    data_ = load_toml(path)
    if "name" not in data_:
        data_["name"] = path.stem
    return scenario_from_mapping(data_, source=str(path))


__all__ = ["ConfigError", "RoadProfile", "RoadSegment", "Scenario", "load_scenario", "scenario_from_mapping"]
