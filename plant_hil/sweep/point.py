"""One sweep point: a pure function of its resolved config (scenario table, link faults, controller, link).

``run_task`` is what a Dask worker executes; it never raises for a bad point: the row carries the error and the
sweep goes on. Every field of a row but ``wall_time_s`` depends only on the task, so a point gives the same row
on any worker, in any order, serially or on a cluster.
"""

from __future__ import annotations

import dataclasses
import json
import time
import traceback
from typing import Any

import numpy as np

# The metric columns of a row, in order, with their Arrow types (store.py builds the schema from these).
METRICS: tuple[tuple[str, str], ...] = (
    ("iae", "float64"),
    ("iae_window_s", "float64"),
    ("iae_acs_twin", "float64"),
    ("pi_percent", "float64"),
    ("stop_distance_m", "float64"),
    ("stop_time_s", "float64"),
    ("limit_stop_distance_m", "float64"),
    ("stop_distance_ratio_to_limit", "float64"),
    ("final_speed_mps", "float64"),
    ("switch_count", "int64"),
    ("fallback_periods", "int64"),
    ("steps", "int64"),
    ("simulated_s", "float64"),
    # the four-wheel rig's (None on the quarter car, whose ECU is told the vehicle speed)
    ("reference_speed_error_rms", "float64"),
    ("reference_speed_error_max", "float64"),
    ("lock_time_s", "float64"),
    ("peak_yaw_rate_radps", "float64"),
    ("max_steering_wheel_deg", "float64"),
    ("wall_time_s", "float64"),
    ("cpu_time_s", "float64"),
    ("error", "string"),
)
# Columns that describe the point (axis value columns, named by their paths, come after these).
KEYS: tuple[tuple[str, str], ...] = (
    ("point_hash", "string"),
    ("twin_hash", "string"),
    ("index", "int64"),
    ("base", "string"),
    ("road_class", "string"),
    ("controller", "string"),
    ("link", "string"),
    ("is_twin", "bool"),
)
# Not a function of the point (where and how fast it ran): left out of determinism comparisons.
NONDETERMINISTIC = ("wall_time_s", "cpu_time_s")


@dataclasses.dataclass(frozen=True)
class PointTask:
    """Everything a worker needs; ``scenario`` is the fully resolved table (every default explicit)."""

    hash: str
    twin_hash: str | None
    index: int
    base: str
    road_class: str
    controller: str
    link: str  # offline | dbc
    is_twin: bool
    values: tuple[tuple[str, Any], ...]
    scenario: dict
    link_faults: dict | None


def make_link(task: PointTask, scenario) -> Any:
    """None (offline), DbcLink (the bus's quantisation), or FaultyLink (injected delay / jitter / drop)."""
    if task.link_faults is not None:
        from plant_hil.nodes.link_faults import FaultyLink, link_faults_from_mapping

        cfg = link_faults_from_mapping(task.link_faults, source=f"point {task.hash[:12]}")
        return FaultyLink(cfg, scenario.run.control_period_s, fallback_torque_nm=scenario.driver.brake_demand_nm,
                          inner="dbc" if task.link == "dbc" else None)
    if task.link == "dbc":
        from plant_hil.runs.dbc_link import DbcLink

        return DbcLink()
    return None


def _base_row(task: PointTask) -> dict:
    row = {"point_hash": task.hash, "twin_hash": task.twin_hash, "index": task.index, "base": task.base,
           "road_class": task.road_class, "controller": task.controller, "link": task.link, "is_twin": task.is_twin}
    row.update({name: None for name, _ in METRICS})
    for path, value in task.values:
        row[path] = value
    row["config_json"] = config_json(task)
    return row


def config_json(task: PointTask) -> str:
    """The resolved config as canonical JSON (what the hash is taken of, minus the schema number)."""
    return json.dumps({"scenario": task.scenario, "link_faults": task.link_faults, "controller": task.controller,
                       "link": task.link}, sort_keys=True, separators=(",", ":"))


def run_task(task: PointTask) -> dict:
    """Run one point offline and return its row (errors become the row's ``error``)."""
    row = _base_row(task)
    row.update(run_metrics(task))
    return row


def run_metrics(task: PointTask) -> dict:
    """Run one point offline: the metric columns of its row (what a worker sends back; the client, which has
    the task, adds the columns that describe the point)."""
    row = {name: None for name, _ in METRICS}
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        row.update(_metrics4w(task) if task.scenario.get("vehicle") == "four_wheel" else _metrics_quarter_car(task))
    except Exception as exc:  # noqa: BLE001 - a failed point is a row, the sweep goes on
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno}" if tb else ""
        row["error"] = f"{type(exc).__name__}: {exc}{where}"
    row["wall_time_s"] = time.perf_counter() - t0
    row["cpu_time_s"] = time.thread_time() - c0  # this thread's CPU: what the point cost, whatever the load
    return row


def _metrics_quarter_car(task: PointTask) -> dict:
    """A quarter-car point: IAE (its PI comes from the ACS twin), the stop against the physical limit."""
    from plant_hil.runs.offline import simulate
    from plant_hil.vehicle.physical_limit import limit_report
    from plant_hil.vehicle.scenario import scenario_from_mapping

    scenario = scenario_from_mapping(task.scenario, source=f"point {task.hash[:12]}")
    result = simulate(scenario, task.controller, link=make_link(task, scenario))
    s = result.summary
    lim = limit_report(scenario, s["stop_distance_m"])
    return {
        "iae": float(s["iae"]),
        "iae_window_s": float(s["iae_window_s"][1]),
        "stop_distance_m": s["stop_distance_m"],
        "stop_time_s": s["stop_time_s"],
        "limit_stop_distance_m": lim["limit_stop_distance_m"],
        "stop_distance_ratio_to_limit": lim["stop_distance_ratio_to_limit"],
        "final_speed_mps": float(s["final_speed_mps"]),
        "switch_count": len(s["switches"]),
        "fallback_periods": int(np.count_nonzero(result.trace["fallback_active"] > 0.5)),
        "steps": int(s["steps"]),
        "simulated_s": float(s["simulated_s"]),
    }


def _metrics4w(task: PointTask) -> dict:
    """A four-wheel point: the four-channel ECU with the task's controller on every wheel; no IAE (the stop, the
    reference speed's error, lock and yaw are what a four-wheel point is judged by), so no PI either."""
    from plant_hil.runs.offline4w import simulate_4w
    from plant_hil.vehicle.scenario4w import scenario4w_from_mapping

    scenario = scenario4w_from_mapping(task.scenario, source=f"point {task.hash[:12]}")
    link = None
    if task.link_faults is not None:  # a fixed command delay (plant_hil.sweep.spec: all a four-wheel point takes)
        from plant_hil.runs.dbc_link4w import DelayedCommandLink4W

        link = DelayedCommandLink4W(task.link_faults["command_path"]["delay_ms"], scenario.run.control_period_s)
    elif task.link == "dbc":
        from plant_hil.runs.dbc_link4w import DbcLink4W

        link = DbcLink4W(scenario.run.control_period_s)
    result = simulate_4w(scenario, task.controller, link=link)
    s = result.summary
    return {"stop_distance_m": s["stop_distance_m"], "stop_time_s": s["stop_time_s"],
            "limit_stop_distance_m": s["limit_stop_distance_m"],
            "stop_distance_ratio_to_limit": s["stop_distance_ratio_to_limit"],
            "final_speed_mps": float(s["final_speed_mps"]),
            "switch_count": int(sum(s["switches_per_wheel"].values())),
            "fallback_periods": int(s["fallback_periods"]), "steps": int(s["steps"]),
            "simulated_s": float(s["simulated_s"]),
            "reference_speed_error_rms": s["reference_speed_error_rms"],
            "reference_speed_error_max": s["reference_speed_error_max"], "lock_time_s": float(s["lock_time_s"]),
            "peak_yaw_rate_radps": float(s["peak_yaw_rate_radps"]),
            "max_steering_wheel_deg": float(s["max_steering_wheel_deg"])}


def run_batch(tasks: list[PointTask]) -> list[dict]:
    """Several points in one Dask task (fewer, larger tasks when points are short): their metric columns."""
    return [run_metrics(t) for t in tasks]


def full_row(task: PointTask, metrics: dict) -> dict:
    """The row of ``task`` from the metrics a worker returned."""
    row = _base_row(task)
    row.update(metrics)
    return row


def error_row(task: PointTask, error: str) -> dict:
    """The row of a point that never returned (e.g. it killed its worker every time it was tried)."""
    row = _base_row(task)
    row["error"] = error
    return row


def performance_index(iae_acs: float | None, iae_acm: float | None) -> float | None:
    """PI = (IAE_ACS - IAE_ACM) / IAE_ACS * 100 % (paper Table 1); None if either is missing or IAE_ACS is 0."""
    if iae_acs is None or iae_acm is None or not iae_acs > 0:
        return None
    return (iae_acs - iae_acm) / iae_acs * 100.0
