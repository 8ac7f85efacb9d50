"""What the vehicle process writes into its folder: vehicle_trace.csv, vehicle_report.json, latency.npz,
vehicle_loop.npz (their names in ``plant_hil.nodes.vehicle_files``).

Shared by the vehicle process (``plant_hil.__main__``) and the in-process runs (``plant_hil.runs.inprocess``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ecu.comms.codec import RejectReason
from ecu.kernels import kernels
from ecu.measurement import write_columns_csv
from plant_hil.jitter.latency import latency_report
from plant_hil.nodes import vehicle_files as files
from plant_hil.nodes.vehicle_node import VehicleNode
from plant_hil.vehicle import model


def write_vehicle_outputs(out: Path, node: VehicleNode, outcome: str, *, mode: str, wall_s: float, record=None,
                          preroll_s: float = 0.0, rt_report=None, bus_stats: dict | None = None) -> None:
    """vehicle_trace.csv, vehicle_report.json, latency.npz and (real time) vehicle_loop.npz into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    st = node.stats
    write_columns_csv(out / files.TRACE, node.veh.trace())
    arrays = node.latency_arrays()
    e2e = latency_report(arrays, node.period_ns)
    arr = e2e["end_to_end_arrival"]
    rc = node.receiver.reject_counts
    report = {"scenario": node.scenario.name, "mode": mode, "outcome": outcome, "error": st.error,
              "wall_s": wall_s, "vehicle": node.veh.outcome(),
              "kernels": {**kernels(), "quarter_car": model.KERNEL},  # compiled or Python (the same numbers)
              "frames": {"wheel_speed_produced": st.produced_wheel, "wheel_speed_sent": st.sent_wheel,
                         "truth_sent": st.sent_truth,
                         "commands_used": st.commands_used, "command_rx_accepted": node.receiver.accepted,
                         "command_rx_rejected": node.receiver.rejected,
                         "command_rejected_by_cause": {r.name: rc[r] for r in RejectReason if rc[r]},
                         "answers": st.answers, "echo_repeats": st.echo_repeats, "no_echo": st.no_echo,
                         "echo_unmatched": st.echo_unmatched, "rx_timestamp_missing": st.rx_timestamp_missing},
              "fallback_periods": st.fallback_periods, "caught_up_periods": st.caught_up_periods, "first_fallback_s": st.first_fallback_s,
              "stalls": st.stalls, "longest_stall_periods": st.longest_stall_periods,
              "held_command_periods": st.held_command_periods,
              "command_timeout_s": node.command_timeout_s,
              "rt_options": rt_report.to_dict() if rt_report is not None else None,
              "preroll_s": preroll_s,
              "bus_stats": bus_stats,  # the bus's own frame and drop counts (unixdgram: stats()), else None
              # timing.json's sensor_to_command_latency_us: the echo-matched end-to-end figure.
              "latency_us": {"definition": e2e["definitions"]["end_to_end_arrival"], "count": arr["count"],
                             "p50": arr["p50_ns"] / 1e3 if arr["count"] else None,
                             "p99": arr["p99_ns"] / 1e3 if arr["count"] else None,
                             "max": arr["max_ns"] / 1e3 if arr["count"] else None},
              "end_to_end": e2e,
              "link_faults": node.links.stats() if node.links is not None else (
                  node.link_config.to_dict() if node.link_config is not None else None),
              "loop": record.counts() if record is not None else None}
    (out / files.REPORT).write_text(json.dumps(report, indent=2) + "\n")
    np.savez(out / files.LATENCY, **arrays)
    if record is not None:
        np.savez(out / files.LOOP, lateness_ns=record.lateness_ns, execution_ns=record.execution_ns,
                 period_ns=record.actual_period_ns)


#: The earlier name of :func:`write_vehicle_outputs`.
write_plant_outputs = write_vehicle_outputs
