"""A four-wheel bus run's report: the vehicle's and the ECU's measurements merged into summary.json, trace.csv and
timing.json, with the offline run's summary (``plant_hil.runs.offline4w.summarize4w``) and columns.

The trace: the vehicle's rows (vehicle_trace.csv, one per period) beside the ECU's cycles (ecu_trace.csv). In
lockstep ECU cycle k answers vehicle period k (row k = cycle k), so the bus run's trace and summary equal
``simulate_4w(..., link=DbcLink4W())``'s (tests/test_bus4w.py). In real time each vehicle period takes the
ECU's first cycle that used the sensor frames measured at that period's start (or later ones, where they were
lost): the vehicle sends its period index as WheelSpeedRear.RigPeriod, the ECU records the one it used. What the summary says of the core
(switches, anchors, latched faults, learnt offset and radii) comes from the ECU's report.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from ecu.config4w import load_four_channel_config
from plant_hil.nodes import vehicle_files as files
from plant_hil.nodes.vehicle_files import vehicle_dir, vehicle_file
from plant_hil.runs.offline4w import ecu_columns4w, summarize4w
from plant_hil.runs.options import RunOptions
from plant_hil.runs.processes import RunError
from plant_hil.runs.report import bus_accounting, stalls_summary, timing_json, wire_summary
from plant_hil.runs.results import read_trace, write_summary, write_traces
from plant_hil.vehicle.scenario4w import FourWheelScenario

_RIG_PERIOD_MOD = 1 << 16  # WheelSpeedRear.RigPeriod rolls over


def merge_traces4w(plant: dict[str, np.ndarray], ecu: dict[str, np.ndarray], *,
                   by_rig_period: bool) -> dict[str, np.ndarray]:
    """The vehicle's columns, then the ECU's (``ecu_columns4w`` order, NaN where no ECU cycle applies)."""
    n = len(plant["time_s"])
    m = len(ecu.get("ecu_time_s", ()))
    if by_rig_period and m:
        p = np.asarray(ecu["ecu_rig_period"], dtype=np.float64)
        seen = p >= 0
        unwrapped = p.copy()
        if seen.any():  # undo the 16-bit roll-over (periods only grow)
            q = p[seen]
            unwrapped[seen] = q + _RIG_PERIOD_MOD * np.cumsum(np.concatenate(([0], (np.diff(q) < 0).astype(int))))
        unwrapped[~seen] = -1.0
        # Row j is the state at the start of vehicle period j, measured into frames with RigPeriod j. The first
        # cycle that used them (or, where they were lost, later ones), not the last cycle that still held them
        # (after the vehicle stopped the ECU cycles on without frames); past the ECU's last cycle, its last one.
        want = np.arange(n)
        idx = np.minimum(np.searchsorted(np.maximum.accumulate(unwrapped), want, side="left"), m - 1)
        valid = np.ones(n, dtype=bool)
    else:
        k = min(n, m)
        idx = np.minimum(np.arange(n), max(k - 1, 0))
        valid = np.arange(n) < k
    out = dict(plant)
    for name in ecu_columns4w():
        if m and name in ecu:
            out[name] = np.where(valid, ecu[name][idx], np.nan)
        else:
            out[name] = np.full(n, np.nan)
    return out


def _core_view(scenario: FourWheelScenario, ecu_report: dict[str, Any]) -> SimpleNamespace:
    """What ``summarize4w`` reads of the ECU's core, from the ECU's report (the core ran in another process)."""
    counters = ecu_report.get("counters") or {}
    core = counters.get("four_channel")
    if core is None:
        raise RunError("the ECU's report has no four-channel state (was it started with --vehicle four_wheel?)")
    config = load_four_channel_config(dict(scenario.abs), source=f"{scenario.source or scenario.name}: [abs]")
    return SimpleNamespace(switches=core["switches"], switch_events=[tuple(e) for e in core["switch_events"]],
                           reference=SimpleNamespace(anchors=core["anchors"]), sensor_fault=core["sensor_fault"],
                           inertial_fault=core["inertial_fault"], accel_offset_mps2=core["accel_offset_mps2"],
                           radius_scale=core["radius_scale"], config=config)


def _unknown_core(scenario: FourWheelScenario) -> SimpleNamespace:
    """``_core_view`` of an ECU that left no report: every value of its core unknown (None)."""
    config = load_four_channel_config(dict(scenario.abs), source=f"{scenario.source or scenario.name}: [abs]")
    none4 = [None] * 4
    return SimpleNamespace(switches=none4, switch_events=[], reference=SimpleNamespace(anchors=None),
                           sensor_fault=none4, inertial_fault=None, accel_offset_mps2=None, radius_scale=none4,
                           config=config)


def build_report4w(scenario: FourWheelScenario, opts: RunOptions, out: Path, wall_s: float, faults: dict | None = None,
                   extra: dict | None = None, pids: dict[int, str] | None = None) -> dict:
    """Merge the nodes' measurements into summary.json, trace.csv and timing.json; returns the summary."""
    vehicle_report = json.loads(vehicle_file(out, files.REPORT).read_text())
    ecu_path = out / "ecu" / "ecu_report.json"
    killed = not ecu_path.exists() and faults is not None  # as the quarter car's build_report
    if not ecu_path.exists() and not killed:
        raise RunError(f"ECU wrote no report ({ecu_path})")
    # a fault plan's kill -9: no report; what the ECU did is unknown here (the vehicle's record and the bus log
    # stand), and the summary says so
    ecu_report = {"outcome": "killed", "counters": {}} if killed else json.loads(ecu_path.read_text())
    vehicle_tr = read_trace(vehicle_dir(out), vehicle_file(out, files.TRACE).name)
    ecu_file = out / "ecu" / "ecu_trace.csv"
    ecu_tr = read_trace(out / "ecu", "ecu_trace.csv") if ecu_file.exists() else {}
    dt = scenario.run.control_period_s
    trace = merge_traces4w(vehicle_tr, ecu_tr, by_rig_period=(opts.mode == "realtime"))
    outcome = dict(vehicle_report["vehicle"], fallback_periods=vehicle_report["fallback_periods"])
    core = _unknown_core(scenario) if killed else _core_view(scenario, ecu_report)
    summary = summarize4w(scenario, opts.controller, trace, outcome, core, wall_s)
    summary["ecu_record"] = {"source": "none: the fault plan killed the ECU, which left no report" if killed
                             else "ecu_report"}
    loop_s = vehicle_report.get("wall_s")
    summary["loop_wall_s"] = loop_s
    summary["loop_real_time_factor"] = summary["simulated_s"] / loop_s if loop_s else None
    summary.update({"run_mode": opts.mode, "bus": opts.bus, "fallback_periods": vehicle_report["fallback_periods"],
                    "first_fallback_s": vehicle_report["first_fallback_s"],
                    "stalls": stalls_summary(vehicle_report, ecu_report),
                    "ecu_outcome": ecu_report["outcome"], "vehicle_outcome": vehicle_report["outcome"],
                    "ecu_rejected_by_cause": (ecu_report.get("counters") or {}).get("rejected_by_cause"),
                    "kernels": {"ecu": ecu_report.get("kernels"), "vehicle": vehicle_report.get("kernels")},
                    # what each sender did not deliver, per receiver by name (the unixdgram bus's counts)
                    "bus_drops": bus_accounting(ecu_report, vehicle_report, pids or {}),
                    "bus_wire": wire_summary(ecu_report, vehicle_report, opts.mode, dt, "FourWheel",
                                             scenario.can.fd),
                    **(extra or {})})
    write_summary(out, summary)
    write_traces(out, trace, opts.trace_format, opts.source_comment())
    thr = opts.miss_threshold_us if opts.miss_threshold_us is not None else 0.5 * dt * 1e6
    timing = timing_json(out, dt, thr, ecu_report, vehicle_report)
    timing["bus_drops"] = summary["bus_drops"]
    timing["bus_wire"] = summary["bus_wire"]
    write_summary(out, timing, name="timing.json")
    return summary
