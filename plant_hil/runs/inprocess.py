"""Both nodes in one process and one thread (lockstep only): no bus, no thread hand-offs.

The vehicle's ``run_lockstep`` drives; its bus is a ``LockstepBus`` that hands each frame straight to the ECU
application (``on_frame``, and one ``cycle`` per ``LockstepTick``, as ``ecu.runtime.run_lockstep`` does) and
queues the ECU's answers for the vehicle's next ``recv``. Frames are still encoded and decoded by the same codec
(``ecu.comms.codec``) and pass the same receive filters as on a bus, so the run is bit-identical to the
two-process lockstep run and to ``simulate(..., link=DbcLink())`` (tests/test_bus_run.py). Timestamps are set
when a frame is handed over (python-can's wall clock, as a bus stamps it); the LockstepTick, which runs the
ECU's cycle at once and is read by nobody, gets none.

Real time needs two processes (the GIL would couple the loops).
"""

from __future__ import annotations

import collections
import functools
import time

import can

from ecu.app import EcuApplication, overrides_cycle_only
from ecu.comms import dbc
from ecu.process_files import load_configs, write_ecu_outputs
from ecu.runtime import RunOutcome
from plant_hil.nodes.vehicle_files import VEHICLE_DIR
from plant_hil.nodes.vehicle_node import VehicleNode
from plant_hil.nodes.vehicle_outputs import write_vehicle_outputs
from plant_hil.nodes.vehicle_runtime import run_lockstep
from plant_hil.vehicle.scenario import Scenario

_wall = time.time


@functools.cache
def _status_ids() -> frozenset[int]:
    """What EcuApplication.status_frames switches off (read from the DBC when first needed, not at import: a
    missing or bad DBC is then the command's one-line error, not an import traceback)."""
    return frozenset(dbc.frame_id(n) for n in ("EcuStatus", "EcuModelDebug", "EcuTiming", "EcuRxDiag",
                                               "EcuSwitchEvent"))


def _ids(filters: list[dict]) -> frozenset[int]:
    return frozenset(f["can_id"] for f in filters)


class LockstepBus(can.BusABC):
    """The vehicle's side of a synchronous in-thread link to an ``EcuApplication`` (see module doc)."""

    def __init__(self, app: EcuApplication, ecu_filters: list[dict], vehicle_filters: list[dict],
                 channel: str = "lockstep") -> None:
        self.app = app
        self._to_ecu = _ids(ecu_filters)
        self._to_vehicle_ids = _ids(vehicle_filters)
        self._tick_id = dbc.frame_id("LockstepTick")
        self._inbox: collections.deque = collections.deque()
        self.channel_info = f"in-process lockstep link ({channel})"
        self.frames_to_ecu = self.frames_to_vehicle = self.ecu_cycles = 0
        # a build that overrides cycle() alone: its cycle's list, sent when it returns (ecu.app.overrides_cycle_only)
        self._list_cycle = overrides_cycle_only(type(app))
        self._deliver = self._to_vehicle  # bound once: run_cycle's send, every cycle
        # Nobody but the vehicle is on this link: the ECU's status frames would be built to be dropped here.
        if not self._to_vehicle_ids & _status_ids():
            app.status_frames = False
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        fid = msg.arbitration_id
        if fid not in self._to_ecu or msg.is_extended_id:
            return  # the ECU's receive filter
        self.frames_to_ecu += 1
        if fid != self._tick_id:
            msg.timestamp = _wall()
            self.app.on_frame(msg)
        else:  # the tick releases the cycle here and is read by nobody: no receive timestamp
            self.ecu_cycles += 1
            if self._list_cycle:
                for out in self.app.cycle():
                    self._to_vehicle(out)
            else:
                self.app.run_cycle(self._deliver)  # the command first, as ecu.runtime sends it

    def _to_vehicle(self, out: can.Message) -> None:
        """An ECU frame onto the link: queued for the vehicle if its receive filter lets it through."""
        if out.arbitration_id in self._to_vehicle_ids and not out.is_extended_id:
            out.timestamp = _wall()
            self._inbox.append(out)

    def _recv_internal(self, timeout: float | None):
        if self._inbox:
            self.frames_to_vehicle += 1
            return self._inbox.popleft(), True
        return None, True  # nothing can arrive while this thread waits: the ECU answered already or never will

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._inbox:
            self.frames_to_vehicle += 1
            return self._inbox.popleft()
        return None


def _link_faults(opts):
    """The vehicle's ``--link-faults FILE`` among the run's vehicle options (None without one)."""
    args = list(opts.extra_vehicle_args)
    if "--link-faults" not in args:
        return None
    from plant_hil.nodes.link_faults import load_link_faults

    return load_link_faults(args[args.index("--link-faults") + 1])


def run_inprocess(scenario: Scenario, opts, build_report) -> dict:
    """Lockstep run of ``scenario`` in this thread; same outputs as the two-process run.

    ``build_report(scenario, opts, out, wall_s)``: the runner's report builder (passed in, so that this module
    does not import the runner, which imports it).
    """
    if opts.mode != "lockstep":
        raise ValueError("the in-process bus is lockstep only: use --lockstep with it, or --bus unixdgram for "
                         "real time")
    ctrl_cfg, safety = load_configs(opts.scenario_path)
    app = EcuApplication(ctrl_cfg, opts.controller, safety,
                         trace_capacity=int(scenario.run.max_time_s / ctrl_cfg.period_s) + 16)
    bus = LockstepBus(app, dbc.can_filters("WheelSpeed", "LockstepTick"), dbc.can_filters("BrakeCmd"),
                      channel=opts.bus)
    t0 = time.monotonic()
    node = VehicleNode(scenario, bus, link_faults=_link_faults(opts))
    try:
        outcome = run_lockstep(node, lambda: False)
    finally:
        bus.shutdown()
    wall = time.monotonic() - t0
    write_ecu_outputs(opts.out / "ecu", app, RunOutcome("stopped"), mode="lockstep", bus=opts.bus,
                      wall_s=wall)
    write_vehicle_outputs(opts.out / VEHICLE_DIR, node, outcome, mode="lockstep", wall_s=wall)
    return build_report(scenario, opts, opts.out, wall)


def run_inprocess4w(scenario, opts, build_report4w) -> dict:
    """Lockstep run of a four-wheel ``scenario`` in this thread: the four-channel ECU (ecu.app4w) and the
    four-wheel vehicle node on the same link; the same outputs as the two-process run."""
    from ecu.app4w import FourWheelEcuApplication
    from ecu.build4w import build_four_wheel_ecu, load_four_wheel_ecu_config
    from plant_hil.nodes.vehicle4w_node import VehicleNode4W

    if opts.mode != "lockstep":
        raise ValueError("the in-process bus is lockstep only: use --lockstep with it, or --bus unixdgram for "
                         "real time")
    ecu_cfg = load_four_wheel_ecu_config(opts.scenario_path)
    node_periods = int((scenario.run.max_time_s + 60.0) / ecu_cfg.controller.period_s) + 16
    app = build_four_wheel_ecu(ecu_cfg, opts.controller, trace_capacity=node_periods)
    bus = LockstepBus(app, dbc.can_filters(*FourWheelEcuApplication.rx_frames, "LockstepTick"),
                      dbc.can_filters("BrakePressureCmd"), channel=opts.bus)
    app.status_frames = False  # nobody but the vehicle on this link
    t0 = time.monotonic()
    faults = None
    if opts.sensor_faults is not None:
        from plant_hil.faults.wheel_sensor import load_sensor_faults

        faults = load_sensor_faults(opts.sensor_faults, scenario.run.control_period_s)
    node = VehicleNode4W(scenario, bus, sensor_faults=faults, link_faults=_link_faults(opts))
    try:
        outcome = run_lockstep(node, lambda: False)
    finally:
        bus.shutdown()
    wall = time.monotonic() - t0
    write_ecu_outputs(opts.out / "ecu", app, RunOutcome("stopped"), mode="lockstep", bus=opts.bus, wall_s=wall)
    write_vehicle_outputs(opts.out / VEHICLE_DIR, node, outcome, mode="lockstep", wall_s=wall)
    return build_report4w(scenario, opts, opts.out, wall)
