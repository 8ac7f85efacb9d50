"""What a rig runs (``RigConfig``), what a wait returns (``Hit``), its errors (``RigError``), other ECU builds."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ecu.errors import AbsHilError
from plant_hil.testing.signals import Condition, WindowStats, fmt_value

MODES = ("lockstep", "realtime")


PLANTS = ("vehicle", "stimulus", "none")  # "none": bus and ECU only (log replay drives the ECU)


class RigError(AbsHilError, RuntimeError):
    """The rig could not start, a node failed, or a request cannot be met (the message says which and why)."""


@dataclass
class Hit:
    """A condition seen: rig time, the values of the condition's signals then, time since the wait began."""

    time_s: float
    values: dict[str, float]
    elapsed_s: float = 0.0

    def __str__(self) -> str:
        vals = ", ".join(f"{k} = {fmt_value(v)}" for k, v in self.values.items())
        return f"{vals} at {self.time_s:.3f} s"


@dataclass
class Request:
    start_s: float
    end_s: float
    end_k: int
    cond: Condition | None
    stats: WindowStats | None
    hit: Hit | None = None
    done: bool = False
    cover: Any = None  # plant_hil.testing.watch.Coverage of the condition's frames over the window


@dataclass
class RigConfig:
    """What a rig runs. ``ecu_overrides``: ``{"controller": {...}, "safety": {...}}`` laid over the scenario's
    calibration for the ECU only (the vehicle keeps the scenario's); ``scenario_overrides``: laid over the
    scenario file for both; ``stimulus``: frames the stimulus node sends, ``{frame: {signal: value}}``."""

    scenario: str | Path
    mode: str = "lockstep"
    bus: str | None = None
    controller: str = "acm"
    plant: str = "vehicle"
    scenario_overrides: Mapping[str, Any] = field(default_factory=dict)
    ecu_overrides: Mapping[str, Any] = field(default_factory=dict)
    stimulus: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    ready_timeout_s: float = 240.0  # a bound, not a wait: Python in the TCG vcan guest starts 20-50x slower
    #: lockstep: wall time to wait for the ECU's answer to a period's tick; no answer fails the test (the ECU hung
    #: or fell silent), so a dead ECU fails a test within its window plus this
    answer_timeout_s: float = 0.8
    wall_bound_s: float = 300.0  # any single request that takes longer than this (wall) is an error
    seed: int = 0
    #: another ECU build: "module:Class" or "path/to/file.py:Class", an ``ecu.app.EcuApplication`` subclass
    #: (e.g. a deliberately broken one); runs in-process, so only on the virtual bus
    ecu_build: str | None = None
    #: the rig's own fault-insertion unit on the vehicle's paths (``plant_hil.nodes.link_faults``): ``{"sensor_path":
    #: {...}, "command_path": {...}}`` (delay, jitter, drop; seeded; whole periods in lockstep)
    link_faults: Mapping[str, Any] | None = None
    #: real time: the ECU, the plant and the tap with the real-time options of `abs-hil run --rt` (SCHED_FIFO,
    #: affinity, mlockall, gc freeze, CPU latency request; each where the system grants it)
    rt: bool = True
    #: four-wheel scenarios: the vehicle's wheel-speed / inertial sensor faults (``plant_hil.faults.wheel_sensor``,
    #: the file `abs-hil run --sensor-faults` takes), on simulated time
    sensor_faults: str | Path | None = None


def load_ecu_build(ref: str, base: type | tuple[type, ...] | None = None):
    """The ECU application class named by ``ref`` ("module:Class" or "file.py:Class"): a subclass of ``base``
    (default ``ecu.app.EcuApplication``; the four-wheel rig passes ``ecu.app4w.FourWheelEcuApplication``, the
    plugin's session-wide check either)."""
    import importlib
    import importlib.util

    from ecu.app import EcuApplication

    base = base or EcuApplication

    mod_name, _, cls_name = ref.rpartition(":")
    if not mod_name or not cls_name:
        raise RigError(f"ecu build {ref!r}: expected 'module:Class' or 'path/to/file.py:Class'")
    try:
        if mod_name.endswith(".py"):
            path = Path(mod_name)
            spec = importlib.util.spec_from_file_location(f"abs_ecu_build_{path.stem}", path)
            if spec is None or not path.is_file():
                raise RigError(f"ecu build {ref!r}: no such file {path}")
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except RigError:
        raise
    except Exception as exc:  # noqa: BLE001 - the user's module may raise anything on import: say which build failed
        raise RigError(f"ecu build {ref!r}: cannot load it ({type(exc).__name__}: {exc})") from exc
    cls = getattr(module, cls_name, None)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        names = " or ".join(f"{b.__module__}.{b.__name__}" for b in (base if isinstance(base, tuple) else (base,)))
        raise RigError(f"ecu build {ref!r}: {cls_name} is not an {names} subclass")
    return cls
