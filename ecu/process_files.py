"""What the ECU process reads and writes: its configuration from a TOML file, its outputs into a folder.

Shared by the ECU process (``ecu.__main__``) and the in-process runs (``plant_hil.runs.inprocess``, the test rig).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ecu.config import load_controller_config
from ecu.kernels import kernels
from ecu.measurement import write_columns_csv
from ecu.safety import SafetyConfig
from ecu.typed_config import from_mapping, load_toml

if TYPE_CHECKING:
    from ecu.config import ControllerConfig
    from ecu.rt.rt_options import RtReport
    from ecu.runtime import EcuApp, RunOutcome


def load_configs(path: Path | None) -> tuple[ControllerConfig, SafetyConfig]:
    if path is None:
        return load_controller_config(None), SafetyConfig()
    data = load_toml(path)
    ctrl_table = dict(data.get("controller", {}))
    run = data.get("run", {})
    if "control_period_s" in run and "period_s" not in ctrl_table:
        ctrl_table["period_s"] = run["control_period_s"]
    ctrl = load_controller_config(ctrl_table, source=f"{path} [controller]")
    safety = from_mapping(SafetyConfig, data.get("safety", {}), source=f"{path} [safety]")
    return ctrl, safety


def write_ecu_outputs(out: Path, app: EcuApp, outcome: RunOutcome, *, mode: str, bus: str, wall_s: float,
                      rt_report: RtReport | None = None, loop_config: dict[str, Any] | None = None,
                      bus_stats: dict[str, Any] | None = None) -> None:
    """ecu_trace.csv, ecu_report.json and (real time) ecu_loop.npz into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    if app.trace is not None:
        write_columns_csv(out / "ecu_trace.csv", app.trace.columns())
    report = {"diagnostics": app.diag.report() if app.diag is not None else None, "controller": app.kind, "mode": mode, "bus": bus, "outcome": outcome.reason, "error": outcome.error,
              "wall_s": wall_s, "counters": app.counters(),
              "kernels": kernels(),  # compiled or Python (ecu.kernels; the same numbers either way)
              "switch_events": app.trace.switch_events if app.trace is not None else [],
              "rt_options": rt_report.to_dict() if rt_report is not None else None,
              "loop": outcome.record.counts() if outcome.record is not None else None,
              "loop_config": loop_config,
              "bus_stats": bus_stats}  # the bus's own frame and drop counts (unixdgram: stats()), else None
    (out / "ecu_report.json").write_text(json.dumps(report, indent=2) + "\n")
    if outcome.record is not None:
        import numpy as np

        r = outcome.record
        extra: dict[str, Any] = ({"phase_ns": r.phase_ns, "deadline_lateness_ns": r.deadline_lateness_ns}
                                 if r.phase_ns is not None else {})  # sensor-synchronised loop
        np.savez(out / "ecu_loop.npz", lateness_ns=r.lateness_ns, execution_ns=r.execution_ns,
                 period_ns=r.actual_period_ns, deadline_index=r.deadline_index, **extra)
