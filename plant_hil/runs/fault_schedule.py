"""A fault file in a bus run: checked against the run, its path faults handed to the vehicle, its events fired.

Path faults (``[sensor_path]`` / ``[command_path]``) go to either vehicle as ``--link-faults``: the quarter car's
paths carry WheelSpeed / BrakeCmd, the four-wheel vehicle's a period's sensor frames as one unit / BrakePressureCmd.

``load_plan`` checks the file against the run (ConfigError -> exit 2); ``Schedule`` executes the plan's events in
the runner's wait loop (kill/restart the ECU, stop the bus server) and records what happened; ``finish_fault_log``
adds the plan and the injector's report for ``plant_hil.runs.report``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path

from ecu.typed_config import ConfigError
from plant_hil.faults.events import EventRecord
from plant_hil.runs.options import RunOptions
from plant_hil.runs.processes import Child, ProcessSet, RunError, tail


def load_plan(opts: RunOptions, vehicle: str = "quarter_car"):
    """The fault file, checked against the run it is used in (ConfigError -> exit 2): ``vehicle`` is the
    scenario's ("quarter_car" / "four_wheel"), whose loop's frames the file must name."""
    from plant_hil.faults.config import load_fault_plan
    from plant_hil.faults.vehicle_frames import VehicleMismatch, check_plan_vehicle, frames_for

    plan = load_fault_plan(opts.faults)
    src = str(opts.faults)
    try:
        check_plan_vehicle(src, plan.frames, vehicle)
    except VehicleMismatch:
        raise ConfigError(src, "frame", f"frames of the loop of {Path(opts.scenario_path).name}, a "
                                        f"{vehicle.replace('_', ' ')} scenario: {', '.join(frames_for(vehicle).e2e)}",
                          sorted(plan.frames)) from None
    if opts.bus.startswith("virtual"):
        raise ConfigError(src, "<file>", "a multi-process bus (--bus remote or socketcan:vcan0) for a fault file: "
                                         "the virtual bus runs both nodes in one process, without injector or events")
    for i, ev in enumerate(plan.events):
        if ev.action == "stop_bus_server" and opts.bus != "remote":
            raise ConfigError(src, f"events[{i}].action", "'stop_bus_server' only with --bus remote (the run "
                                                          f"starts that server); bus here: {opts.bus!r}")
    if plan.path_tables:
        import importlib.util

        if importlib.util.find_spec("plant_hil.nodes.link_faults") is None:
            raise ConfigError(src, plan.path_tables[0][0], "path faults need plant_hil.nodes.link_faults (the "
                                                           "vehicle's --link-faults), which this tree lacks")
    return plan


def check_vehicle_args4w(opts: RunOptions) -> None:
    """A four-wheel run's vehicle options: ``--link-faults FILE`` (its path faults), checked before the run
    (ConfigError naming the file and field -> exit 2); any other option of the quarter car's vehicle: RunError."""
    from plant_hil.nodes.link_faults import load_link_faults

    args = list(opts.extra_vehicle_args)
    for i in range(0, len(args), 2):  # bounded: one option and its value per step
        if args[i] != "--link-faults" or i + 1 >= len(args):
            raise RunError(f"{opts.scenario_path}: vehicle options {' '.join(args)}: a four-wheel scenario's vehicle "
                           f"takes --link-faults FILE (its path faults), per-sensor faults (--sensor-faults FILE) "
                           f"and fault files on its own frames (--faults FILE)")
        load_link_faults(args[i + 1])


def toml_tables(tables: dict, comment: str) -> str:
    """TOML text of ``{table: {key: scalar}}`` (what [sensor_path]/[command_path] hold)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)  # a JSON string is a valid TOML basic string
        raise TypeError(f"path-fault value {v!r}: only numbers, strings and booleans are handed on")
    lines = [f"# {comment}"]
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {val(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


class Schedule:
    """Executes the plan's events in the runner's wait loop (kill/restart the ECU, stop the bus server)."""

    def __init__(self, plan, procs: ProcessSet, ecu: Child, ecu_args: list[str], server, clock, say):
        self.plan = plan
        self.pending = list(plan.events)
        self.procs = procs
        self.ecu = ecu
        self.ecu_args = ecu_args
        self.server = server
        self.clock = clock
        self.say = say
        self.ecu_alive = True
        self.bus_stopped = False
        self.records = []
        self.ecu_instances = [{"name": ecu.name, "pid": ecu.proc.pid}]
        self.bus_stop: dict = {}
        self.pin_cpus: set[int] | None = None  # lockstep: the CPU the ECU shares with the vehicle

    def step(self) -> None:
        t = self.clock.now_s()
        while self.pending and not math.isnan(t) and t >= self.pending[0].at_s:
            self._fire(self.pending.pop(0), t)

    def _record(self, ev, t: float, **detail) -> None:
        sim = self.clock.sim_s
        self.records.append(EventRecord(ev.action, ev.at_s, t, None if math.isnan(sim) else sim,
                                        self.clock.wall_s(), detail))

    def _fire(self, ev, t: float) -> None:
        if ev.action == "kill_ecu":
            p = self.ecu.proc
            alive = p.poll() is None
            if alive:
                p.send_signal(signal.SIGKILL)
                p.wait(5.0)
            self.ecu_alive = False
            self.ecu_instances[-1].update(exit_code=p.returncode, killed=alive)
            self._record(ev, t, pid=p.pid, exit_code=p.returncode, was_alive=alive)
            self.say(f"faults: t={t:.3f} s ({self.plan.clock}): killed the ECU (pid {p.pid}, SIGKILL)")
        elif ev.action == "restart_ecu":
            n = len(self.ecu_instances)
            t0 = time.monotonic()
            self.ecu = self.procs.start(f"ecu_restart{n}", self.ecu_args)
            if self.pin_cpus:
                from plant_hil.runs.lockstep_affinity import set_affinity

                set_affinity(self.ecu.proc.pid, self.pin_cpus)
            self.ecu_alive = True
            self.ecu_instances.append({"name": self.ecu.name, "pid": self.ecu.proc.pid})
            self._record(ev, t, pid=self.ecu.proc.pid, start_wall_s=time.monotonic() - t0)
            self.say(f"faults: t={t:.3f} s ({self.plan.clock}): restarted the ECU (pid {self.ecu.proc.pid})")
        elif ev.action == "stop_bus_server":
            self._stop_bus(ev, t)

    def _stop_bus(self, ev, t: float) -> None:
        srv = self.server
        sig = signal.SIGKILL if ev.signal == "KILL" else signal.SIGTERM
        # The nodes running when the bus stops, listed before the signal: listed after it, a node that saw the
        # loss and exited while this thread was descheduled (CI under load) went missing from the report.
        nodes = [c for c in self.procs.children if c.proc.poll() is None]
        os.kill(srv.pid, sig)
        t0 = time.monotonic()
        self._record(ev, t, pid=srv.pid, signal=ev.signal)
        self.say(f"faults: t={t:.3f} s ({self.plan.clock}): SIG{ev.signal} to the bus server (pid {srv.pid})")
        self.bus_stopped = True
        bound = self.plan.node_exit_timeout_s
        exits: dict = {}
        while time.monotonic() - t0 < bound and len(exits) < len(nodes):
            for c in nodes:
                if c.name not in exits and c.proc.poll() is not None:
                    exits[c.name] = {"exit_code": c.proc.returncode, "exit_after_s": time.monotonic() - t0,
                                     "said": bus_lost_line(c.stderr_path)}
            time.sleep(0.005)
        for c in nodes:
            if c.name not in exits:
                exits[c.name] = {"exit_code": None, "exit_after_s": None, "said": tail(c.stderr_path, 300),
                                 "hung": True}
        srv.stop()  # reaps it (and cleans up its log handle)
        self.bus_stop = {"signal": ev.signal, "bound_s": bound, "nodes": exits}

    def log(self) -> dict:
        return {"events": [r.to_dict() for r in self.records], "ecu_instances": self.ecu_instances,
                "bus_stop": self.bus_stop or None}


def bus_lost_line(path: Path) -> str:
    lines = [ln for ln in tail(path, 4000).splitlines() if "bus lost" in ln or "error" in ln]
    return lines[-1] if lines else ""


def raise_on_bus_stop_failure(log: dict) -> None:
    """After stop_bus_server: every node must have exited non-zero within the bound, saying why."""
    bad = {n: e for n, e in log["bus_stop"]["nodes"].items() if e.get("hung") or e["exit_code"] in (0, None)}
    if bad:
        what = "; ".join(f"{n}: {'still running (hang)' if e.get('hung') else 'exit ' + str(e['exit_code'])}"
                         for n, e in bad.items())
        raise RunError(f"after the bus server stopped, not every node exited non-zero within "
                       f"{log['bus_stop']['bound_s']} s: {what}")


def finish_fault_log(plan, out: Path, log: dict) -> dict:
    inj = out / "injector" / "injector_report.json"
    log = dict(log)
    log["file"] = plan.source
    log["plan"] = plan.to_dict()
    log["injector"] = json.loads(inj.read_text()) if inj.exists() else None
    return log
