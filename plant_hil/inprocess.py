"""Both nodes in one process on python-can's in-memory ``virtual`` bus (lockstep only).

The ECU runs in a thread, the vehicle in the caller's: the same code as the two-process run, without a server,
for quick checks and tests on a single machine.  Real time needs two processes (the GIL would couple the loops).
"""

from __future__ import annotations

import threading
import time
import uuid

from ecu.__main__ import load_configs, write_ecu_outputs
from ecu.app import EcuApplication
from ecu.comms import dbc
from ecu.comms.bus import open_bus
from ecu.runtime import RunOutcome, run_lockstep
from plant_hil.__main__ import write_plant_outputs
from plant_hil.scenario import Scenario
from plant_hil.vehicle_node import VehicleNode


def run_inprocess(scenario: Scenario, opts) -> dict:
    """Lockstep run of ``scenario`` on a private virtual channel; same outputs as the two-process run."""
    from plant_hil.runner import build_report

    if opts.mode != "lockstep":
        raise ValueError("the virtual bus is in-process only: use --lockstep with it, or --bus remote for real time")
    channel = opts.bus.partition(":")[2] or f"abs-{uuid.uuid4().hex[:8]}"
    spec = f"virtual:{channel}"
    ctrl_cfg, safety = load_configs(opts.scenario_path)
    app = EcuApplication(ctrl_cfg, opts.controller, safety,
                         trace_capacity=int(scenario.run.max_time_s / ctrl_cfg.period_s) + 16)
    ecu_bus = open_bus(spec, can_filters=dbc.can_filters("WheelSpeed"))
    plant_bus = open_bus(spec, can_filters=dbc.can_filters("BrakeCmd"))
    done = threading.Event()
    result: dict[str, RunOutcome] = {}

    def ecu_thread():
        result["ecu"] = run_lockstep(app, ecu_bus, stop=done.is_set, idle_timeout_s=60.0, poll_s=0.01)

    th = threading.Thread(target=ecu_thread, name="ecu", daemon=True)
    t0 = time.monotonic()
    th.start()
    link_faults = None
    args = list(opts.extra_plant_args)
    if "--link-faults" in args:
        from plant_hil.link_faults import load_link_faults

        link_faults = load_link_faults(args[args.index("--link-faults") + 1])
    node = VehicleNode(scenario, plant_bus, link_faults=link_faults)
    try:
        outcome = node.run_lockstep(lambda: False)
    finally:
        done.set()
        th.join(10.0)
        ecu_bus.shutdown()
        plant_bus.shutdown()
    wall = time.monotonic() - t0
    write_ecu_outputs(opts.out / "ecu", app, result.get("ecu", RunOutcome("stopped")), mode="lockstep", bus=spec,
                      wall_s=wall)
    write_plant_outputs(opts.out / "plant", node, outcome, mode="lockstep", wall_s=wall)
    return build_report(scenario, opts, opts.out, wall)
