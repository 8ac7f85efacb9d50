"""The control cost of timing: braking figures against an injected loop latency (``abs-hil sweep-latency``).

For each controller and each latency L (ms), the scenario runs in **lockstep** with ``plant_hil.nodes.link_faults``
delaying the chosen path by L (a fixed delay: exactly round(L / period) periods), so the only thing that changes
between points is the dead time in the loop: no wall clock, no machine noise, the same numbers on any machine.
The result: IAE (paper Table 1 measure) and stopping distance against L, for ACS and ACM, in one figure.

Where the delay goes (``path``): ``command`` (BrakeCmd held by the rig before it takes effect; default),
``sensor`` (WheelSpeed held before it reaches the ECU) or ``split`` (half each, rounded to periods). For a pure
delay the loop sees the same dead time either way; the paths differ at the start (no sensor frame yet vs no
command yet: conventional braking until the first command arrives, as a real car brakes before the ABS acts).

Backends: ``remote`` (two processes on the python-can-remote bus through ``plant_hil.runs.runner.run``; the reference;
not a sweep point: each one starts a bus server and two processes) or ``offline``, a thin wrapper over
``abs-hil sweep`` (``plant_hil.sweep``, link ``dbc``: ``FaultyLink`` through the DBC, seconds instead of minutes,
approximate -- see FaultyLink's docstring; the points are stored in OUT/points/ like any sweep's).

A four-wheel scenario (``vehicle = "four_wheel"``) sweeps the four-wheel rig's paths (the sensor path holds a
period's WheelSpeedFront + WheelSpeedRear + Inertial as one unit, the command path BrakePressureCmd). Its
``offline`` backend takes the command path only: ``simulate_4w`` with ``DelayedCommandLink4W``, equal to the
lockstep rig bit for bit; a sensor-path delay has no offline equal (the bus's ECU runs an empty cycle when no
frame came, the offline run updates its core every period), so ``sensor`` / ``split`` need ``remote``. Its summary
has no slip IAE (four slips); the point's figure of merit beside the stop is ``ratio_to_limit``, the stop over the
four-wheel physical limit.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

__all__ = ["SweepPoint", "split_delay_ms", "faults_mapping", "run_sweep", "sweep_figure", "PATHS"]

PATHS = ("command", "sensor", "split")


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    controller: str
    latency_ms: float
    sensor_delay_ms: float
    command_delay_ms: float
    iae: float | None  # slip IAE (quarter car); None on four wheels
    stop_distance_m: float | None
    stop_time_s: float | None
    fallback_periods: int | None
    measured_periods: dict | None  # lockstep end-to-end in periods (min/p50/max) as the vehicle recorded it
    expected_periods: int
    run_dir: str | None
    ratio_to_limit: float | None = None  # four wheels: stop distance / the four-wheel physical limit


def split_delay_ms(latency_ms: float, path: str, period_s: float) -> tuple[float, float]:
    """(sensor, command) delays in ms for a total ``latency_ms`` on ``path``; split puts the extra period on the
    command side when the total is an odd number of periods."""
    if path == "command":
        return 0.0, latency_ms
    if path == "sensor":
        return latency_ms, 0.0
    if path != "split":
        raise ValueError(f"path: one of {PATHS} (got {path!r})")
    n = _periods(latency_ms, period_s)
    s = n // 2
    return s * period_s * 1e3, (n - s) * period_s * 1e3


def _periods(delay_ms: float, period_s: float) -> int:
    from plant_hil.nodes.link_faults import delay_periods

    return delay_periods(round(delay_ms * 1e6), round(period_s * 1e9))


def faults_mapping(sensor_ms: float, command_ms: float) -> dict:
    """The link-fault TOML tables for fixed delays (empty tables are perfect paths)."""
    return {"sensor_path": {"delay_ms": float(sensor_ms)} if sensor_ms else {},
            "command_path": {"delay_ms": float(command_ms)} if command_ms else {}}


def _write_faults(path: Path, mapping: dict) -> Path:
    lines = ["# abs-hil sweep-latency: fixed delays (plant_hil.nodes.link_faults)"]
    for table, vals in mapping.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {v!r}" for k, v in vals.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_sweep(scenario_path: Path, latencies_ms: Sequence[float], out: Path, *, controllers=("acs", "acm"),
              path: str = "command", backend: str = "remote", progress=None, bus: str = "remote") -> dict:
    """Run every (controller, latency) point; writes sweep.json and latency_sweep.png into ``out``.

    ``bus``: the lockstep backend's bus (``remote`` as the CLI runs it; any ``abs-hil run --bus`` value, e.g.
    ``virtual`` for both nodes in this process: the same nodes and lockstep loop, no processes)."""
    from ecu.typed_config import ConfigError
    from plant_hil.nodes.link_faults import link_faults_from_mapping
    from plant_hil.vehicle.scenario import load_scenario, resolve_scenario_path
    from plant_hil.vehicle.scenario4w import is_four_wheel_file, load_scenario4w

    scenario_path = resolve_scenario_path(scenario_path)
    four_wheel = is_four_wheel_file(scenario_path)
    if four_wheel and backend == "offline" and path != "command":
        raise ConfigError(str(scenario_path), "path", "'command' for an offline four-wheel sweep (a sensor-path "
                          "delay has no offline equal: --backend remote runs it on the bus)", path)
    scenario = load_scenario4w(scenario_path) if four_wheel else load_scenario(scenario_path)
    period_s = scenario.run.control_period_s
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda m: None)
    points: list[SweepPoint] = []
    offline_rows = _offline_rows(scenario_path, latencies_ms, out, controllers, path, period_s) \
        if backend == "offline" and not four_wheel else {}
    for kind in controllers:
        for lat in latencies_ms:
            s_ms, c_ms = split_delay_ms(lat, path, period_s)
            mapping = faults_mapping(s_ms, c_ms)
            cfg = link_faults_from_mapping(mapping, source=f"sweep {lat:g} ms")
            expected = _periods(s_ms, period_s) + _periods(c_ms, period_s)
            run_dir = out / f"{kind}_{lat:g}ms"
            if backend == "offline" and four_wheel:
                summary, measured, rdir = _offline4w(scenario, kind, c_ms), None, None
                fallback = summary["fallback_periods"]
            elif backend == "offline":
                row = offline_rows[(kind, s_ms, c_ms)]
                if row["error"]:
                    raise RuntimeError(f"{kind} {lat:g} ms: {row['error']}")
                summary, measured, rdir = row, None, None
                fallback = None
            elif backend == "remote":
                from plant_hil.nodes.vehicle_files import REPORT, vehicle_file
                from plant_hil.runs.runner import RunOptions, run

                run_dir.mkdir(parents=True, exist_ok=True)
                extra = [] if cfg.is_identity else ["--link-faults", str(_write_faults(run_dir / "link_faults.toml",
                                                                                        mapping))]
                summary = run(RunOptions(scenario_path=scenario_path, out=run_dir, controller=kind, bus=bus,
                                         mode="lockstep", record=False, figures=False, progress=False,
                                         extra_vehicle_args=extra))
                rep = json.loads(vehicle_file(run_dir, REPORT).read_text())
                per = rep["end_to_end"]["periods"]
                measured = {"count": per["count"], "min": per["min_ns"], "p50": per["p50_ns"], "max": per["max_ns"]}
                if per["count"] and not (per["min_ns"] == per["max_ns"] == expected):
                    raise RuntimeError(f"{run_dir}: injected {lat:g} ms should delay every answer by exactly "
                                       f"{expected} periods; the vehicle measured {measured}")
                fallback, rdir = summary.get("fallback_periods"), str(run_dir)
            else:
                raise ValueError(f"backend: 'remote' or 'offline' (got {backend!r}); for the in-process bus: "
                                 "backend 'remote' with bus='virtual'")
            p = SweepPoint(kind, float(lat), s_ms, c_ms, summary.get("iae"), summary["stop_distance_m"],
                           summary["stop_time_s"], fallback, measured, expected, rdir,
                           summary.get("ratio_to_limit"))
            points.append(p)
            merit = (f"IAE {p.iae:.4f}" if p.iae is not None else
                     f"stop/limit {p.ratio_to_limit:.4f}" if p.ratio_to_limit is not None else "stop/limit -")
            say(f"{kind.upper()} {lat:>5g} ms (sensor {s_ms:g} + command {c_ms:g}; {expected} periods"
                + (f", measured {measured['min']}..{measured['max']}" if measured else "")
                + f"): {merit}, stop {p.stop_distance_m if p.stop_distance_m is None else round(p.stop_distance_m, 2)} m")
    doc = {"scenario": scenario.name, "vehicle": "four_wheel" if four_wheel else "quarter_car",
           "scenario_path": str(scenario_path), "period_s": period_s, "path": path,
           "backend": backend, "mode": "lockstep" if backend == "remote" else "offline",
           "latencies_ms": list(map(float, latencies_ms)), "points": [dataclasses.asdict(p) for p in points]}
    (out / "sweep.json").write_text(json.dumps(doc, indent=2) + "\n")
    sweep_figure(doc, out / "latency_sweep.png")
    return doc


def latency_spec(scenario_path: Path, latencies_ms: Sequence[float], controllers, path: str, period_s: float):
    """The sweep spec (``abs-hil sweep``) of an offline latency sweep: a zipped axis of (sensor, command) delays,
    values through the DBC (the packaged sweep spec ``latency`` is the default one as a file)."""
    from plant_hil.sweep.spec import spec_from_mapping

    rows = [list(split_delay_ms(lat, path, period_s)) for lat in latencies_ms]
    rows = [r for i, r in enumerate(rows) if r not in rows[:i]]
    return spec_from_mapping({
        "name": f"{Path(scenario_path).stem}-latency", "controllers": list(controllers), "link": "dbc",
        "base": [{"scenario": str(scenario_path)}],
        "axis": [{"paths": ["link.sensor_path.delay_ms", "link.command_path.delay_ms"], "values": rows}],
        "report": {"worst": 0}}, source=f"sweep-latency {scenario_path}", base_dir=Path(scenario_path).parent)


def _offline_rows(scenario_path, latencies_ms, out: Path, controllers, path: str, period_s: float) -> dict:
    """Run the offline latency points through the sweep engine (serial; stored in out/points/, so a re-run
    resumes); (controller, sensor ms, command ms) -> row."""
    from plant_hil.sweep.engine import run_sweep
    from plant_hil.sweep.store import read_table

    spec = latency_spec(scenario_path, latencies_ms, controllers, path, period_s)
    run_sweep(spec, out, serial=True, progress=False)
    rows = read_table(out).to_pylist()
    return {(r["controller"], r["link.sensor_path.delay_ms"], r["link.command_path.delay_ms"]): r for r in rows}


def _offline4w(scenario, kind: str, command_ms: float) -> dict:
    """An offline four-wheel point: the command path held ``command_ms`` (the lockstep rig's numbers)."""
    from plant_hil.runs.dbc_link4w import DelayedCommandLink4W
    from plant_hil.runs.offline4w import simulate_4w

    return simulate_4w(scenario, kind, link=DelayedCommandLink4W(command_ms, scenario.run.control_period_s)).summary


def sweep_figure(doc: dict, path: Path) -> Path:
    """IAE and stopping distance against injected latency, one line per controller (Agg canvas, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    styles = {"acs": ("tab:orange", "o", "ACS (single adaptive model)"), "acm": ("tab:blue", "s", "ACM (multiple models)")}
    # four wheels: no slip IAE; the left panel is the stop over the four-wheel physical limit
    merit = "iae" if any(p.get("iae") is not None for p in doc["points"]) else "ratio_to_limit"
    for kind in sorted({p["controller"] for p in doc["points"]}):
        pts = sorted((p for p in doc["points"] if p["controller"] == kind), key=lambda p: p["latency_ms"])
        color, marker, label = styles.get(kind, ("k", "x", kind))
        x = [p["latency_ms"] for p in pts]
        ax1.plot(x, [p.get(merit) if p.get(merit) is not None else float("nan") for p in pts], marker=marker,
                 color=color, label=label)
        ax2.plot(x, [p["stop_distance_m"] if p["stop_distance_m"] is not None else float("nan") for p in pts],
                 marker=marker, color=color, label=label)
    ax1.set_xlabel("injected loop latency [ms]")
    if merit == "iae":
        ax1.set_ylabel("IAE of slip [s]")
        ax1.set_title("Slip tracking error (paper Table 1 measure)")
    else:
        ax1.set_ylabel("stop distance / physical limit [-]")
        ax1.set_title("Stop against the four-wheel physical limit")
    ax2.set_xlabel("injected loop latency [ms]")
    ax2.set_ylabel("stopping distance [m]")
    ax2.set_title("Stopping distance")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Control cost of timing: {doc['scenario']}, {doc['mode']}, delay on the {doc['path']} path "
                 f"({doc['period_s'] * 1e3:g} ms period)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
