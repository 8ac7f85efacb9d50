"""The floor of a real-time ECU cycle's execution time: the same cycle run hot, in one process.

The jitter run's scenario (either vehicle kind) is run once more in lockstep on the in-process link (``plant_hil.runs.inprocess``),
the ECU set up as its process sets itself up (trace streamed to a memory-mapped file, UDS server attached,
status frames built), and every period's ECU work is timed: the ``on_frame`` of its frames plus its
``run_cycle``. Nothing sleeps between two cycles, so caches and branch predictors stay warm: what the cycle costs
when nothing else does. The real-time execution time over this floor says what waking up, the socket calls and
the machine add.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ecu.app import EcuApplication
from ecu.comms import dbc
from ecu.diag.node import DiagNode
from ecu.diag.nvm import NvmStore
from ecu.process_files import load_configs
from plant_hil.nodes.vehicle_node import VehicleNode
from plant_hil.nodes.vehicle_runtime import run_lockstep
from plant_hil.runs.inprocess import LockstepBus
from plant_hil.vehicle.scenario import load_scenario
from plant_hil.vehicle.scenario4w import is_four_wheel_file, load_scenario4w


def _applications(scenario_path: Path, controller: str, periods: int, stream: Path):
    """(ECU application as its process builds it, vehicle node class, scenario, frames the ECU reads, its
    command frame) of the scenario's vehicle kind."""
    if is_four_wheel_file(scenario_path):
        from ecu.build4w import four_wheel_ecu
        from plant_hil.nodes.vehicle4w_node import VehicleNode4W

        sc4 = load_scenario4w(scenario_path)
        app4 = four_wheel_ecu(scenario_path, controller, trace_capacity=periods)
        return app4, VehicleNode4W, sc4, app4.rx_frames, "BrakePressureCmd"
    ctrl_cfg, safety = load_configs(scenario_path)
    app = EcuApplication(ctrl_cfg, controller, safety, trace_capacity=periods, trace_stream=stream)
    return app, VehicleNode, load_scenario(scenario_path), ("WheelSpeed",), "BrakeCmd"


def hot_cycle_ns(scenario_path: Path, controller: str) -> np.ndarray:
    """Per-period ECU work (ns) of ``scenario_path`` (either vehicle kind) run in-process: frames in + one
    cycle."""
    ctrl_cfg, _ = load_configs(scenario_path)
    run = (load_scenario4w(scenario_path) if is_four_wheel_file(scenario_path) else load_scenario(scenario_path)).run
    periods = int(run.max_time_s / ctrl_cfg.period_s) + 16
    out = np.zeros(periods, dtype=np.int64)
    n = 0
    with tempfile.TemporaryDirectory() as tmp:
        app, node_cls, sc, rx_frames, command = _applications(scenario_path, controller, periods,
                                                              Path(tmp) / "ecu_trace.stream")
        app.attach_diagnostics(DiagNode(nvm=NvmStore(None), secret=os.urandom(32)))
        assert app.diag is not None
        bus = LockstepBus(app, dbc.can_filters(*rx_frames, "LockstepTick")
                          + [{"can_id": i, "can_mask": 0x7FF} for i in app.diag.rx_ids], dbc.can_filters(command))
        app.status_frames = True  # as in the ECU process
        perf = time.perf_counter_ns
        on_frame, run_cycle = app.on_frame, app.run_cycle
        acc = [0]

        def timed_on_frame(msg) -> None:
            t0 = perf()
            on_frame(msg)
            acc[0] += perf() - t0

        def timed_cycle(*a) -> None:
            nonlocal n
            t0 = perf()
            run_cycle(*a)
            if n < periods:
                out[n] = perf() - t0 + acc[0]
                n += 1
            acc[0] = 0

        app.on_frame, app.run_cycle = timed_on_frame, timed_cycle  # type: ignore[method-assign]
        try:
            run_lockstep(node_cls(sc, bus), lambda: False)
        finally:
            bus.shutdown()
            if app.trace is not None:
                app.trace.close()
    return out[:n]


def hot_ratios(execution: dict | None, hot_ns: np.ndarray) -> dict | None:
    """The real-time execution time's p50 and p99 over the hot cycle's p50 (the floor), with the floor."""
    if not execution or hot_ns.size == 0:
        return None
    floor = float(np.percentile(hot_ns, 50))
    return {"hot_p50_ns": floor, "hot_p99_ns": float(np.percentile(hot_ns, 99)), "hot_cycles": int(hot_ns.size),
            "p50": execution["p50_ns"] / floor if floor else None,
            "p99": execution["p99_ns"] / floor if floor else None}
