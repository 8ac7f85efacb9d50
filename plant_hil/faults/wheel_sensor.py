"""Sensor faults of the four-wheel rig, per wheel-speed sensor and for the inertial sensor, on simulated time.

A file of ``[[sensor]]`` tables (``abs-hil run SCENARIO_4W --sensor-faults FILE``)::

    [[sensor]]
    sensor = "rl"          # fl | fr | rl | rr (a wheel-speed sensor) | inertial
    kind = "invalid"       # invalid: the sensor flags itself faulty (WheelValid / InertialStatus 0)
                           # zero: a wheel-speed sensor reads 0 rad/s, flagged valid (a lost tone-wheel signal)
                           # frozen: a wheel-speed sensor keeps its value of start_s, flagged valid (a stuck
                           # sensor, or a sender repeating its last value)
    start_s = 2.0          # vehicle time since the run started (the unbraked rolling included)
    stop_s = 3.0           # optional: until the end

``SensorFaults`` is the ``fault(k, wheel_speed, wheel_valid, inertial_valid)`` hook of
``plant_hil.runs.offline4w.simulate_4w`` and what the four-wheel vehicle node applies to its measurements before
it encodes them, so an offline run and a lockstep bus run with the same faults stay equal.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ecu.typed_config import ConfigError, from_mapping, load_toml, param

SENSORS = ("fl", "fr", "rl", "rr", "inertial")
KINDS = ("invalid", "zero", "frozen")


@dataclasses.dataclass(frozen=True)
class SensorFault:
    """One sensor's fault over a window of simulated time."""

    sensor: str = param("fl", source="fl fr rl rr: a wheel-speed sensor; inertial: the inertial sensor")
    kind: str = param("invalid", source="invalid: the sensor flags itself faulty; zero: reads 0 rad/s, flagged valid; "
                                        "frozen: keeps its value of start_s, flagged valid")
    start_s: float = param(0.0, ge=0, unit="s", source="vehicle time since the run started")
    stop_s: float | None = param(None, ge=0, unit="s", source="None: until the end")

    def __post_init__(self) -> None:
        if self.sensor not in SENSORS:
            raise ValueError(f"sensor: one of {list(SENSORS)}, got {self.sensor!r}")
        if self.kind not in KINDS:
            raise ValueError(f"kind: one of {list(KINDS)}, got {self.kind!r}")
        if self.kind != "invalid" and self.sensor == "inertial":
            raise ValueError(f"kind: {self.kind!r} is a wheel-speed sensor's fault; the inertial sensor takes 'invalid'")
        if self.stop_s is not None and self.stop_s <= self.start_s:
            raise ValueError(f"stop_s: greater than start_s ({self.start_s}), got {self.stop_s}")


class SensorFaults:
    """The faults of a file, applied period by period (``__call__``: the offline hook's signature)."""

    def __init__(self, faults: Sequence[SensorFault], period_s: float) -> None:
        self.faults = tuple(faults)
        self.period_s = period_s
        # (first period, end period or None, wheel index or -1 for inertial, kind)
        self._windows = [(round(f.start_s / period_s), None if f.stop_s is None else round(f.stop_s / period_s),
                          -1 if f.sensor == "inertial" else SENSORS.index(f.sensor), f.kind) for f in self.faults]
        self.applied_periods = 0
        self._held: dict[int, float] = {}  # window -> the value a frozen sensor keeps

    def __call__(self, k: int, wheel_speed: list[float], wheel_valid: list[bool], inertial_valid: list[bool]) -> None:
        """Alter period ``k``'s sensor values in place."""
        hit = False
        for n, (first, end, i, kind) in enumerate(self._windows):
            if k < first or (end is not None and k >= end):
                continue
            hit = True
            if i < 0:
                inertial_valid[0] = False
            elif kind == "invalid":
                wheel_valid[i] = False
            elif kind == "zero":
                wheel_speed[i] = 0.0
            else:
                wheel_speed[i] = self._held.setdefault(n, wheel_speed[i])
        if hit:
            self.applied_periods += 1


def sensor_faults_from_mapping(data: Mapping[str, Any], *, source: str, period_s: float) -> SensorFaults:
    if not isinstance(data, Mapping):
        raise ConfigError(source, "<root>", "a table", data)
    unknown = sorted(set(data) - {"sensor", "description"})
    if unknown:
        raise ConfigError(source, unknown[0], "[[sensor]] tables (and a description) only (unknown key)")
    tables = data.get("sensor", [])
    if not isinstance(tables, list) or not tables:
        raise ConfigError(source, "sensor", "one or more [[sensor]] tables", tables)
    faults = []
    for n, t in enumerate(tables):
        faults.append(from_mapping(SensorFault, t, source=source, prefix=f"sensor[{n}]."))
    return SensorFaults(faults, period_s)


def load_sensor_faults(path: str | Path, period_s: float) -> SensorFaults:
    """Read a sensor-fault file (ConfigError naming the file, the field and what was expected)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(str(p), "<file>", "a sensor-fault TOML file ([[sensor]] tables)")
    return sensor_faults_from_mapping(load_toml(p), source=str(p), period_s=period_s)
