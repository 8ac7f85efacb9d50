"""What a bus run is asked for (``abs-hil run``'s options): ``RunOptions``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

#: The bus log's formats (``bus.<format>``, each through python-can's writer for it: ``plant_hil.nodes.bus_recorder``)
#: in the order the run's report prefers one to read back: the line-based text logs first (readable after a crash).
BUS_LOG_FORMATS: tuple[str, ...] = ("log", "asc", "blf", "mf4")
DEFAULT_BUS_LOG_FORMATS: tuple[str, ...] = ("asc", "log")
#: The run's trace (``trace.<format>``): the CSV of the data contract, an MF4 of named channels with units, or both.
TRACE_FORMATS: tuple[str, ...] = ("csv", "mf4", "both")


def parse_formats(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    """``"asc,mf4"`` -> ("asc", "mf4") (each once, in the given order); ValueError naming what is not allowed."""
    names = tuple(dict.fromkeys(n.strip().lower() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise ValueError(f"{what}: {', '.join(bad) or 'nothing given'}: expected one or more of "
                         f"{', '.join(allowed)}, comma-separated")
    return names


@dataclass
class RunOptions:
    """What `abs-hil run` was asked for."""

    scenario_path: Path
    out: Path
    controller: str = "acm"
    bus: str = "unixdgram"  # broker-less Unix datagram bus, a private one per run (ecu.comms.unixbus)
    mode: str = "realtime"  # or "lockstep"
    record: bool = True
    bus_log_formats: tuple[str, ...] = DEFAULT_BUS_LOG_FORMATS  # of BUS_LOG_FORMATS: bus.asc, bus.log, ...
    trace_format: str = "csv"  # of TRACE_FORMATS: trace.csv, trace.mf4 or both
    rt: bool = False
    loop: str = "sleep"
    precise_margin_us: float = 100.0
    miss_threshold_us: float | None = None  # default: half a period
    figures: bool = True
    timeout_s: float | None = None
    ready_timeout_s: float = 20.0  # per child, to open the bus; a TCG guest under load needs minutes
    dashboard: bool = False
    viewer: str | None = None  # None | "serve" | "spawn" | a viewer URL
    extra_nodes: list[tuple[str, list[str]]] = field(default_factory=list)  # (name, argv after python)
    extra_ecu_args: list[str] = field(default_factory=list)
    extra_vehicle_args: list[str] = field(default_factory=list)  # the vehicle process's (abs-vehicle) own options
    progress: bool = True
    faults: Path | None = None  # fault file (plant_hil.faults.config): injector node, path faults, events
    # lockstep: ECU and vehicle share one CPU, the listeners get the others (plant_hil.runs.lockstep_affinity)
    pin_lockstep: bool = True
    # PM QoS CPU latency request, us (ecu.rt.rt_options): held by ECU and vehicle with rt in real time, by the
    # runner for a lockstep run; 0 = idle CPUs poll (cyclictest's default); < 0: none
    cpu_latency_us: int = 0
    # four-wheel scenarios: per-sensor faults for the vehicle (plant_hil.faults.wheel_sensor)
    sensor_faults: Path | None = None
    # the earlier name of extra_vehicle_args: still taken, added to it (and None afterwards)
    extra_plant_args: list[str] | None = None

    def __post_init__(self) -> None:
        if self.extra_plant_args:
            self.extra_vehicle_args = [*self.extra_vehicle_args, *self.extra_plant_args]
        self.extra_plant_args = None

    def check_formats(self) -> None:
        """ValueError naming a bus-log format or a trace format this run cannot write."""
        parse_formats(",".join(self.bus_log_formats), BUS_LOG_FORMATS, "bus_log_formats")
        if self.trace_format not in TRACE_FORMATS:
            raise ValueError(f"trace_format: {self.trace_format!r}: expected one of {', '.join(TRACE_FORMATS)}")

    def bus_log(self) -> Path | None:
        """The recorded bus log the report reads back (EcuSwitchEvents, accepted commands): the first of
        ``BUS_LOG_FORMATS`` that is recorded; None without a recording."""
        if not self.record:
            return None
        fmt = next(f for f in BUS_LOG_FORMATS if f in self.bus_log_formats)
        return self.out / f"bus.{fmt}"

    def trace_files(self) -> list[str]:
        """The trace files the report writes: trace.csv, trace.mf4 or both."""
        return {"csv": ["trace.csv"], "mf4": ["trace.mf4"], "both": ["trace.csv", "trace.mf4"]}[self.trace_format]

    def source_comment(self) -> str:
        """What wrote the run's files from what (an MF4 trace's comment)."""
        return (f"abs-hil run {self.scenario_path} --controller {self.controller} --{self.mode} --bus {self.bus}: "
                f"the vehicle's and the ECU's trace, one row per control period")
