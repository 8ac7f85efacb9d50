"""Starts what a bus run needs (bus server, recorder, ECU, vehicle), waits, stops everything, writes the report.

Every child gets PR_SET_PDEATHSIG and is terminated (then killed) in a ``finally``: a run that completes, fails
or is interrupted leaves no process and no bound port behind.  The results have the offline runner's layout
(summary.json, trace.csv and/or trace.mf4, figures) plus timing.json and the bus log (bus.asc, bus.log; the
formats of ``RunOptions.bus_log_formats``).

The parts: ``plant_hil.runs.options`` (RunOptions), ``.processes`` (the child process set), ``.fault_schedule``
(a fault file's checks and events), ``.report`` (summary, trace, timing.json, figures).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import subprocess
import time

from ecu.comms.bus import release_run_spec
from ecu.rt.rt_options import release_cpu_latency, request_cpu_latency
from plant_hil.faults.events import RunClock
from plant_hil.nodes.bus_server import BusServer
from plant_hil.nodes.vehicle_files import VEHICLE_DIR
from plant_hil.runs.bus_claim import BusClaim, claim_bus
from plant_hil.runs.bus_report4w import build_report4w
from plant_hil.runs.fault_schedule import (Schedule, check_vehicle_args4w, finish_fault_log, load_plan,
                                          raise_on_bus_stop_failure, toml_tables)
from plant_hil.runs.options import RunOptions
from plant_hil.runs.out_lock import hold_out_dir
from plant_hil.runs.processes import ProcessSet, RunError, tail
from plant_hil.runs.report import build_report, timing_json
from plant_hil.vehicle.scenario import Scenario, load_scenario
from plant_hil.vehicle.scenario4w import FourWheelScenario, is_four_wheel_file, load_scenario4w

__all__ = ["RunError", "RunOptions", "build_report", "run", "timing_json"]  # RunOptions, RunError: the public API here

logger = logging.getLogger(__name__)


def _bus_spec_for(opts: RunOptions, server: BusServer | None) -> str:
    if server is not None:
        return f"remote:{server.url}"
    from ecu.comms.bus import private_run_spec

    return private_run_spec(opts.bus, lockstep=opts.mode == "lockstep")  # "unixdgram" alone: the run's own bus


def _timeout_for(scenario: Scenario | FourWheelScenario, opts: RunOptions) -> float:
    if opts.timeout_s is not None:
        return opts.timeout_s
    sim = scenario.run.max_time_s
    return 30.0 + (sim * 3.0 if opts.mode == "realtime" else sim * 60.0)


def run(opts: RunOptions) -> dict:
    """Run the scenario on the bus; returns the summary (also written to opts.out/summary.json)."""
    from plant_hil.vehicle.scenario import resolve_scenario_path

    # a packaged scenario's name ("paper") becomes its file: the ECU and vehicle processes read it by path
    opts.scenario_path = resolve_scenario_path(opts.scenario_path)
    four_wheel = is_four_wheel_file(opts.scenario_path)
    # A four-wheel scenario (vehicle = "four_wheel") runs the four-channel ECU and the four-wheel vehicle.
    scenario: Scenario | FourWheelScenario = (load_scenario4w(opts.scenario_path) if four_wheel
                                              else load_scenario(opts.scenario_path))
    if opts.mode not in ("realtime", "lockstep"):
        raise ValueError(f"mode: 'realtime' or 'lockstep', got {opts.mode!r}")
    opts.check_formats()  # ValueError before any process
    from ecu.comms.unixbus_timing import check_bus_options

    check_bus_options(opts.bus)  # a channel option the bus would refuse: exit 2 before any process
    if isinstance(scenario, FourWheelScenario) and scenario.can.fd:  # [can] fd on a bus without FD: exit 2
        from ecu.comms.bus import parse_bus_spec
        from ecu.comms.can_fd import fd_open_kwargs

        bus_spec = parse_bus_spec(opts.bus)
        fd_open_kwargs(bus_spec.interface, bus_spec.channel, True)
    if isinstance(scenario, FourWheelScenario):  # the ECU's [abs] calibration: a bad one is exit 2 before any process
        from ecu.config4w import load_four_channel_config

        load_four_channel_config(dict(scenario.abs), source=f"{opts.scenario_path} [abs]")
    if opts.sensor_faults is not None:
        from plant_hil.faults.wheel_sensor import load_sensor_faults

        load_sensor_faults(opts.sensor_faults, scenario.run.control_period_s)  # ConfigError: exit 2 before the run
    if opts.sensor_faults is not None and not four_wheel:
        raise RunError(f"--sensor-faults {opts.sensor_faults}: per-sensor faults of the four-wheel rig; "
                       f"{opts.scenario_path} is a quarter-car scenario (its faults: --faults)")
    if four_wheel and opts.extra_vehicle_args:
        check_vehicle_args4w(opts)  # --link-faults only, its file valid: RunError / ConfigError before the run
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    with hold_out_dir(out, "abs-hil run"):  # a second run into this folder is refused while this one runs
        return _run(opts, scenario, out)


def _run(opts: RunOptions, scenario: Scenario | FourWheelScenario, out) -> dict:
    four_wheel = isinstance(scenario, FourWheelScenario)
    plan = load_plan(opts, "four_wheel" if four_wheel else "quarter_car") if opts.faults is not None else None
    if opts.bus.startswith("virtual"):
        from plant_hil.runs.inprocess import run_inprocess, run_inprocess4w

        if isinstance(scenario, FourWheelScenario):
            return run_inprocess4w(scenario, opts, build_report4w)
        return run_inprocess(scenario, opts, build_report)
    procs = ProcessSet(out)
    server = None
    clock = None
    say = logger.info if opts.progress else (lambda m: None)
    t_start = time.monotonic()
    fault_log: dict = {}
    spec: str | None = None
    claim: BusClaim | None = None
    start_file = out / ".vehicle.start"  # the vehicle's release (see below)
    pm_qos_fd: int | None = None
    extra: dict = {}
    vehicle_args = list(opts.extra_vehicle_args)
    if opts.sensor_faults is not None:
        vehicle_args += ["--sensor-faults", str(opts.sensor_faults)]
    if plan is not None and plan.path_tables:
        link_file = out / "link_faults.toml"
        link_file.write_text(toml_tables(plan.path_faults(), f"path faults from {plan.source}"))
        vehicle_args += ["--link-faults", str(link_file)]
    try:
        if opts.bus == "remote":
            server = BusServer(log_path=out / "bus_server.log").start()
            say(f"bus: python-can-remote server on {server.url} (pid {server.pid})")
        spec = _bus_spec_for(opts, server)
        claim = claim_bus(spec, "run")  # a SocketCAN link: one run or rig at a time (BusInUse names the holder)
        if server is None:
            say(f"bus: {spec}")  # e.g. python -m can.logger -i unixdgram -c NAME joins it
        node_duration = str(_timeout_for(scenario, opts) + 30)
        if opts.record:
            procs.start("recorder", ["-m", "plant_hil.nodes.bus_recorder", "--bus", spec, "--out", str(out),
                                     "--duration-s", node_duration, "--formats", ",".join(opts.bus_log_formats)],
                        ready_timeout_s=opts.ready_timeout_s)
        if opts.dashboard:
            from ecu.comms.bus import listener_spec

            radius_m = (scenario.chassis.wheel_radius_m if isinstance(scenario, FourWheelScenario)
                        else scenario.vehicle.wheel_radius_m)
            procs.start("dashboard", ["-m", "plant_hil.dashboard.bus_listener", "--bus", listener_spec(spec),
                                      "--rrd", str(out / "dashboard.rrd"), "--viewer", opts.viewer or "none",
                                      "--recording-id", f"{scenario.name}-{opts.controller}-{opts.mode}",
                                      "--wheel-radius-m", str(radius_m),
                                      "--vehicle", "four_wheel" if four_wheel else "quarter_car"],
                        ready_timeout_s=max(60.0, opts.ready_timeout_s))
            say(f"dashboard: Rerun recording -> {out / 'dashboard.rrd'}" + (f" (viewer: {opts.viewer})" if opts.viewer else ""))
            url_file = out / "dashboard_url.txt"
            if url_file.exists():
                say(f"dashboard: open {url_file.read_text().strip()}")
        for name, argv in opts.extra_nodes:
            procs.start(name, [a.replace("{bus}", spec) for a in argv], ready_timeout_s=opts.ready_timeout_s)
        if plan is not None and plan.injects and opts.mode == "lockstep":
            # Lockstep: the injector runs in the vehicle's loop on simulated time (plant_hil.nodes.vehicle_node): its
            # copies follow their genuine frame at once, as the file says, and the run is repeatable. A separate
            # node lags under load, and a late copy is a different fault.
            vehicle_args += ["--faults", str(opts.faults), "--injector-out", str(out / "injector")]
            say(f"faults: injector in the vehicle's lockstep loop, from {opts.faults}")
        elif plan is not None and plan.injects:
            inj = procs.start("injector", ["-m", "plant_hil.faults.injector", "--bus", spec, "--faults",
                                           str(opts.faults), "--out", str(out / "injector"),
                                           "--vehicle", "four_wheel" if four_wheel else "quarter_car",
                                           "--duration-s", node_duration], ready_timeout_s=opts.ready_timeout_s)
            say(f"faults: injector node (pid {inj.proc.pid}) from {opts.faults}")
        ecu_args = ["-m", "ecu", "--bus", spec, "--mode", opts.mode, "--controller", opts.controller,
                    "--config", str(opts.scenario_path), "--out", str(out / "ecu"),
                    "--duration-s", node_duration, "--loop", opts.loop,
                    "--precise-margin-us", str(opts.precise_margin_us),
                    "--nvm", str(out / "ecu_nvm")]  # DTC memory + calibration: survive kill -9 / restart_ecu
        if four_wheel:
            ecu_args += ["--vehicle", "four_wheel"]
        if opts.rt:
            ecu_args += ["--rt", "--cpu-latency-us", str(opts.cpu_latency_us)]
        ecu_args += opts.extra_ecu_args
        # The ECU and the vehicle start at once (their imports overlap); the vehicle waits for the start file
        # before its first period, which it gets once both are ready (and pinned, in lockstep).
        ecu = procs.start("ecu", ecu_args, ready_timeout_s=opts.ready_timeout_s, defer_ready=True)
        say(f"ecu: {opts.controller.upper()} in {opts.mode} (pid {ecu.proc.pid}); vehicle: {scenario.name}")
        if plan is not None and plan.events:
            clock = RunClock(plan.clock, spec, truth="VehicleTruth4W" if four_wheel else "VehicleTruth")
        if opts.rt and opts.mode == "realtime":
            # The vehicle's loop too: SCHED_FIFO below the ECU, above everything else. With the sleeping loop on
            # the ECU's CPU, so a stall of that CPU stalls both (the vehicle holds the command through it) instead
            # of starving one; with the spinning loop (precise) on another CPU, else the ECU's spin starves it.
            vehicle_args += ["--rt", "--cpu-latency-us", str(opts.cpu_latency_us)]
            if "--cpu" not in vehicle_args:
                n_cpu = os.cpu_count() or 1
                ea = opts.extra_ecu_args  # the ECU's --cpu, else the last CPU (as python -m ecu --rt)
                cpu = int(ea[ea.index("--cpu") + 1]) if "--cpu" in ea else n_cpu - 1
                vehicle_args += ["--cpu", str((cpu - 1) % n_cpu if opts.loop == "precise" and n_cpu > 1 else cpu)]
        start_file.unlink(missing_ok=True)
        vehicle = procs.start("vehicle", ["-m", "plant_hil", str(opts.scenario_path), "--bus", spec, "--mode", opts.mode,
                                        "--out", str(out / VEHICLE_DIR), "--loop", opts.loop,
                                        "--start-file", str(start_file)] + vehicle_args,
                            ready_timeout_s=opts.ready_timeout_s, defer_ready=True)
        procs.wait_ready(ecu)
        procs.wait_ready(vehicle)
        pin = None
        if opts.mode == "lockstep" and opts.pin_lockstep:
            from plant_hil.runs.lockstep_affinity import pin_lockstep

            pin = pin_lockstep([ecu.proc.pid, vehicle.proc.pid],
                               [c.proc.pid for c in procs.children if c is not ecu and c is not vehicle])
            if pin is not None:
                say(f"lockstep: ECU and vehicle on CPU {pin['pair_cpu'][0]}, listeners on {pin['other_cpus']}")
        if opts.mode == "lockstep" and opts.cpu_latency_us >= 0:
            # No CPU of the hand-over halts between two frames (measured: 114 -> 90 us a period, paper run).
            latency, pm_qos_fd = request_cpu_latency(opts.cpu_latency_us)
            extra["cpu_latency_request"] = dataclasses.asdict(latency)
            say(f"lockstep: CPU latency request {opts.cpu_latency_us} us "
                + ("held" if latency.granted else f"refused ({latency.error})"))
        start_file.write_text(str(time.time()))  # the vehicle's first period
        if clock is not None:
            clock.start_wall()
        sched = Schedule(plan, procs, ecu, ecu_args, server, clock, say) if plan is not None else None
        if sched is not None and pin is not None:
            sched.pin_cpus = set(pin["pair_cpu"])
        deadline = time.monotonic() + _timeout_for(scenario, opts)
        while vehicle.proc.poll() is None:
            if time.monotonic() > deadline:
                raise RunError(f"vehicle did not finish within {_timeout_for(scenario, opts):.0f} s")
            for c in procs.children:
                if c.name in ("recorder", "injector") and c.proc.poll() not in (None, 0):
                    raise RunError(f"{c.name} exited with {c.proc.returncode}: {tail(c.stderr_path)}")
            if sched is not None and sched.pending:
                sched.step()
                if sched.bus_stopped:
                    break
                time.sleep(0.002)
            else:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    vehicle.proc.wait(0.05)  # returns as soon as the vehicle is done
        if sched is not None and sched.bus_stopped:
            fault_log = sched.log()
            server = None  # stopped by the schedule
            raise_on_bus_stop_failure(fault_log)
        else:
            vehicle_code = vehicle.proc.returncode
            ecu = sched.ecu if sched is not None else ecu
            ecu_dead = sched is not None and not sched.ecu_alive
            # SIGTERM to the ECU, the injector and the listeners at once: each writes its outputs meanwhile, and
            # the recorder writes what still arrives until the bus is quiet (plant_hil.nodes.bus_recorder), the
            # last frames of the ECU and of an injector's babble included.
            if not ecu_dead:
                procs.terminate(ecu)
            rest = [c for name in ("injector", "recorder", "dashboard") for c in procs.children if c.name == name]
            for c in rest:
                procs.terminate(c)
            ecu_code = ecu.proc.returncode if ecu_dead else procs.stop(ecu)
            for c in rest:
                procs.stop(c, 20.0)
            if vehicle_code not in (0,):
                raise RunError(f"vehicle exited with {vehicle_code}: {tail(vehicle.stderr_path)}")
            if not ecu_dead and ecu_code not in (0, -signal.SIGTERM):
                raise RunError(f"ECU exited with {ecu_code}: {tail(ecu.stderr_path)}")
            if sched is not None:
                fault_log = sched.log()
                if sched.pending:
                    fault_log["not_fired"] = [dataclasses.asdict(ev) for ev in sched.pending]
    finally:
        start_file.unlink(missing_ok=True)
        release_cpu_latency(pm_qos_fd)
        if clock is not None:
            clock.close()
        procs.stop_all()
        if server is not None:
            server.stop()
        if claim is not None:
            claim.release()
        if spec is not None:
            release_run_spec(spec)  # the run's own unixdgram channel: sockets a killed node left, the directory
    wall = time.monotonic() - t_start
    if plan is not None:
        fault_log = finish_fault_log(plan, out, fault_log)
    pids = {c.proc.pid: c.name for c in procs.children}  # the bus's peers by name in the drop counts
    if isinstance(scenario, FourWheelScenario):
        return build_report4w(scenario, opts, out, wall, fault_log if plan is not None else None, extra=extra,
                              pids=pids)
    return build_report(scenario, opts, out, wall, fault_log if plan is not None else None, extra=extra, pids=pids)

