"""Typed parameters of the test rig: the true vehicle, tyre surfaces, actuator, sensor, driver and run.

Defaults carry their sources (docs/sources.md); a scenario TOML may override any of them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from ecu.typed_config import ConfigError, param


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """True quarter car (eqs. 50-51)."""

    mass_kg: float = param(273.0, gt=0, unit="kg", source="CommonRoad vehicle 2 (BMW 320i) 1093 kg / 4")
    wheel_inertia_kgm2: float = param(1.7, gt=0, unit="kg m^2", source="CommonRoad vehicle 2")
    wheel_radius_m: float = param(0.344, gt=0, unit="m", source="CommonRoad vehicle 2")
    gravity_mps2: float = param(9.81, gt=0, unit="m/s^2", source="standard gravity")
    slip_speed_floor_mps: float = param(0.1, gt=0, unit="m/s", source="keeps slip defined at standstill")
    stop_speed_mps: float = param(0.05, gt=0, unit="m/s", source="a vehicle this slow has stopped")

    @property
    def normal_load_n(self) -> float:
        """F_z = m g (paper's quarter-car form)."""
        return self.mass_kg * self.gravity_mps2


@dataclasses.dataclass(frozen=True)
class SurfaceShape:
    """Magic Formula B, C, E of one surface and its nominal peak D (MathWorks table, docs/sources.md)."""

    b: float = param(10.0, gt=0)
    c: float = param(1.9, gt=0)
    d: float = param(1.0, gt=0, le=1.5)
    e: float = param(0.97, le=1.0)


# MathWorks "Tire-Road Interaction (Magic Formula)": peak slip 0.18 / 0.09 / 0.31 / 0.39.
SURFACES: dict[str, SurfaceShape] = {
    "dry": SurfaceShape(b=10.0, c=1.9, d=1.0, e=0.97),
    "wet": SurfaceShape(b=12.0, c=2.3, d=0.82, e=1.0),
    "snow": SurfaceShape(b=5.0, c=2.0, d=0.3, e=1.0),
    "ice": SurfaceShape(b=4.0, c=2.0, d=0.1, e=1.0),
}


@dataclasses.dataclass(frozen=True)
class ActuatorParams:
    """Brake actuator: first-order lag, rate limit and torque limits."""

    tau_s: float = param(0.01, ge=0, unit="s", source="MathWorks sldemo_absbrake hydraulic lag TB = 0.01 s")
    rate_limit_nmps: float = param(2.0e5, gt=0, unit="N m/s",
                                   source="assumption: binds only on full-scale steps, so the 10 ms lag dominates")
    torque_max_nm: float = param(2000.0, gt=0, unit="N m", source="MathWorks PBmax*Kf ~ 2034 N m")
    gain: float = param(1.0, gt=0, le=4, source="torque per unit of command: 1 is the ECU's calibration; "
                                                 "pad friction and pressure gain vary +-25 % in service")


@dataclasses.dataclass(frozen=True)
class SensorParams:
    """Wheel-speed sensing: ideal, or a tone ring timed edge to edge, plus optional noise."""

    kind: str = param("ideal", source="requirement: ideal by default")
    teeth: int = param(48, ge=1, source="Toyota service manual: 48-tooth tone ring")
    edge_timeout_s: float = param(0.05, gt=0, unit="s", source="assumption: no edge for 50 ms reads as 0 rad/s")
    noise_std_radps: float = param(0.0, ge=0, unit="rad/s", source="off by default")
    speed_noise_std_mps: float = param(0.0, ge=0, unit="m/s", source="off by default")
    seed: int = param(1, source="noise is seeded so runs are repeatable")

    def __post_init__(self) -> None:
        if self.kind not in ("ideal", "tone_ring"):
            raise ValueError(f"kind: 'ideal' or 'tone_ring', got {self.kind!r}")


@dataclasses.dataclass(frozen=True)
class DriverParams:
    """Driver brake demand: a step to a constant torque when braking starts (panic stop)."""

    brake_demand_nm: float = param(2000.0, ge=0, le=4000, unit="N m", source="panic stop: full actuator torque")


@dataclasses.dataclass(frozen=True)
class RunParams:
    """How the run is set up and measured (``run_table`` takes a scenario's ``[run]`` with its former keys)."""

    initial_speed_mps: float = param(40.0, gt=0, le=70, unit="m/s",
                                     source="docs/sources.md: stops near the paper's 6.85 s window")
    window_s: float = param(6.85, gt=0, unit="s", source="paper Table 1: t in [0, 6.85]")
    max_time_s: float = param(20.0, gt=0, le=600, unit="s", source="bound on any run")
    control_period_s: float = param(1e-3, gt=0, le=0.05, unit="s", source="requirement: 1 ms control period")
    vehicle_substeps: int = param(4, ge=1, le=1000, source="convergence checked in tests (4 vs 64 substeps)")


#: former keys of a scenario's [run] table -> their names now (a scenario written for an earlier release loads)
RUN_KEY_ALIASES = {"plant_substeps": "vehicle_substeps"}


def run_table(run: Any, *, source: str) -> Any:
    """A scenario's ``[run]`` table with its former keys renamed (``RUN_KEY_ALIASES``); both names at once is a
    ConfigError naming the two."""
    if not isinstance(run, Mapping):
        return run
    out = dict(run)
    for old, new in RUN_KEY_ALIASES.items():
        if old in out:
            if new in out:
                raise ConfigError(source, f"run.{old}", f"only one of run.{old} and run.{new} (the same setting, "
                                                         f"{old} its former name)")
            out[new] = out.pop(old)
    return out
