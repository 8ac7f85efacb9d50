"""Starts what a bus run needs (bus server, recorder, ECU, vehicle), waits, stops everything, writes the report.

Every child gets PR_SET_PDEATHSIG and is terminated (then killed) in a ``finally``: a run that completes, fails
or is interrupted leaves no process and no bound port behind.  The results have the offline runner's layout
(summary.json, trace.csv, figures) plus timing.json and the bus log (bus.asc, bus.log).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from plant_hil.bus_server import BusServer
from plant_hil.figures import run_figures
from plant_hil.offline import merge_traces, summarize
from plant_hil.results import read_trace, write_summary, write_trace
from plant_hil.scenario import Scenario, load_scenario


class RunError(RuntimeError):
    """A process of the run failed; the message names it and quotes its last stderr lines."""


@dataclass
class RunOptions:
    """What `abs-hil run` was asked for."""

    scenario_path: Path
    out: Path
    controller: str = "acm"
    bus: str = "remote"
    mode: str = "realtime"  # or "lockstep"
    record: bool = True
    rt: bool = False
    loop: str = "sleep"
    precise_margin_us: float = 100.0
    miss_threshold_us: float | None = None  # default: half a period
    figures: bool = True
    timeout_s: float | None = None
    dashboard: bool = False
    viewer: str | None = None  # None | "serve" | "spawn" | a viewer URL
    extra_nodes: list[tuple[str, list[str]]] = field(default_factory=list)  # (name, argv after python)
    extra_ecu_args: list[str] = field(default_factory=list)
    extra_plant_args: list[str] = field(default_factory=list)
    progress: bool = True


@dataclass
class _Child:
    name: str
    proc: subprocess.Popen
    stderr_path: Path


def _tail(path: Path, n: int = 1200) -> str:
    try:
        return path.read_text(errors="replace")[-n:].strip()
    except OSError:
        return ""


class ProcessSet:
    """The run's children: started in order, stopped in reverse, never left behind."""

    def __init__(self, out: Path):
        self.out = out
        self.children: list[_Child] = []

    def start(self, name: str, argv: list[str], ready_timeout_s: float = 20.0, wait_ready: bool = True) -> _Child:
        ready = self.out / f".{name}.ready"
        ready.unlink(missing_ok=True)
        err = self.out / f"{name}.stderr.log"
        cmd = [sys.executable, *argv] + (["--ready-file", str(ready)] if wait_ready else [])
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=open(err, "wb"), close_fds=True)
        child = _Child(name, proc, err)
        self.children.append(child)
        if wait_ready:
            deadline = time.monotonic() + ready_timeout_s
            while not ready.exists():
                if proc.poll() is not None:
                    raise RunError(f"{name} exited with {proc.returncode} before it was ready: {_tail(err)}")
                if time.monotonic() > deadline:
                    raise RunError(f"{name} not ready after {ready_timeout_s} s: {_tail(err)}")
                time.sleep(0.01)
            ready.unlink(missing_ok=True)
        return child

    def stop(self, child: _Child, timeout_s: float = 5.0) -> int:
        """SIGTERM, wait, SIGKILL; returns the exit code."""
        p = child.proc
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        return p.returncode

    def stop_all(self) -> None:
        for child in reversed(self.children):
            self.stop(child, 3.0)


def _bus_spec_for(opts: RunOptions, server: BusServer | None) -> str:
    if server is not None:
        return f"remote:{server.url}"
    return opts.bus


def _timeout_for(scenario: Scenario, opts: RunOptions) -> float:
    if opts.timeout_s is not None:
        return opts.timeout_s
    sim = scenario.run.max_time_s
    return 30.0 + (sim * 3.0 if opts.mode == "realtime" else sim * 60.0)


def _loop_record(npz_path: Path, report_loop: dict | None):
    """A LoopRecord-shaped object from a node's npz + report, for jitter.stats.timing_report."""
    if report_loop is None or not npz_path.exists():
        return None
    d = np.load(npz_path)
    return SimpleNamespace(lateness_ns=d["lateness_ns"], execution_ns=d["execution_ns"],
                           actual_period_ns=d["period_ns"], cycles=report_loop["cycles"],
                           overruns=report_loop["overruns"], skipped_cycles=report_loop["skipped_cycles"],
                           mode=report_loop["mode"], cpu_fraction=report_loop["cpu_fraction"],
                           stopped_by=report_loop["stopped_by"])


def timing_json(out: Path, period_s: float, miss_threshold_us: float, ecu_report: dict, plant_report: dict) -> dict:
    """timing.json: ECU loop (lateness/execution/period percentiles, misses, overruns), vehicle loop, latency."""
    from plant_hil.jitter.stats import timing_report

    period_ns = round(period_s * 1e9)
    thr_ns = round(miss_threshold_us * 1e3)
    doc = {"period_s": period_s, "miss_threshold_us": miss_threshold_us,
           "miss_definition": "wake later than the threshold after its absolute deadline, or a deadline skipped "
                              "after an overrun"}
    for name, rep, npz in (("ecu", ecu_report, out / "ecu" / "ecu_loop.npz"),
                           ("plant", plant_report, out / "plant" / "plant_loop.npz")):
        rec = _loop_record(npz, rep.get("loop"))
        doc[name] = timing_report(rec, period_ns, thr_ns) if rec is not None else None
    if ecu_report.get("rt_options"):
        doc["ecu_rt_options"] = ecu_report["rt_options"]
    doc["sensor_to_command_latency_us"] = plant_report.get("latency_us")
    doc["ecu_counters"] = ecu_report.get("counters")
    return doc


def run(opts: RunOptions) -> dict:
    """Run the scenario on the bus; returns the summary (also written to opts.out/summary.json)."""
    scenario = load_scenario(opts.scenario_path)
    if opts.mode not in ("realtime", "lockstep"):
        raise ValueError(f"mode: 'realtime' or 'lockstep', got {opts.mode!r}")
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    if opts.bus.startswith("virtual"):
        from plant_hil.inprocess import run_inprocess

        return run_inprocess(scenario, opts)
    procs = ProcessSet(out)
    server = None
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if opts.progress else (lambda m: None)
    t_start = time.monotonic()
    try:
        if opts.bus == "remote":
            server = BusServer(log_path=out / "bus_server.log").start()
            say(f"bus: python-can-remote server on {server.url} (pid {server.pid})")
        spec = _bus_spec_for(opts, server)
        if opts.record:
            procs.start("recorder", ["-m", "plant_hil.bus_recorder", "--bus", spec, "--out", str(out),
                                     "--duration-s", str(_timeout_for(scenario, opts) + 30)])
        if opts.dashboard:
            procs.start("dashboard", ["-m", "plant_hil.dashboard.bus_listener", "--bus", spec,
                                      "--rrd", str(out / "dashboard.rrd"), "--viewer", opts.viewer or "none",
                                      "--recording-id", f"{scenario.name}-{opts.controller}-{opts.mode}",
                                      "--wheel-radius-m", str(scenario.vehicle.wheel_radius_m)], ready_timeout_s=60.0)
            say(f"dashboard: Rerun recording -> {out / 'dashboard.rrd'}" + (f" (viewer: {opts.viewer})" if opts.viewer else ""))
        for name, argv in opts.extra_nodes:
            procs.start(name, [a.replace("{bus}", spec) for a in argv])
        ecu_args = ["-m", "ecu", "--bus", spec, "--mode", opts.mode, "--controller", opts.controller,
                    "--config", str(opts.scenario_path), "--out", str(out / "ecu"),
                    "--duration-s", str(_timeout_for(scenario, opts) + 30), "--loop", opts.loop,
                    "--precise-margin-us", str(opts.precise_margin_us)]
        if opts.rt:
            ecu_args.append("--rt")
        ecu = procs.start("ecu", ecu_args + opts.extra_ecu_args)
        say(f"ecu: {opts.controller.upper()} in {opts.mode} (pid {ecu.proc.pid}); vehicle: {scenario.name}")
        plant = procs.start("plant", ["-m", "plant_hil", str(opts.scenario_path), "--bus", spec, "--mode", opts.mode,
                                      "--out", str(out / "plant"), "--loop", opts.loop] + opts.extra_plant_args)
        deadline = time.monotonic() + _timeout_for(scenario, opts)
        while plant.proc.poll() is None:
            if time.monotonic() > deadline:
                raise RunError(f"vehicle did not finish within {_timeout_for(scenario, opts):.0f} s")
            for c in procs.children:
                if c.name == "recorder" and c.proc.poll() not in (None, 0):
                    raise RunError(f"bus recorder exited with {c.proc.returncode}: {_tail(c.stderr_path)}")
            time.sleep(0.05)
        plant_code = plant.proc.returncode
        ecu_code = procs.stop(ecu)
        for c in procs.children:
            if c.name in ("recorder", "dashboard"):
                procs.stop(c, 20.0)
        if plant_code not in (0,):
            raise RunError(f"vehicle exited with {plant_code}: {_tail(plant.stderr_path)}")
        if ecu_code not in (0, -signal.SIGTERM):
            raise RunError(f"ECU exited with {ecu_code}: {_tail(ecu.stderr_path)}")
    finally:
        procs.stop_all()
        if server is not None:
            server.stop()
    wall = time.monotonic() - t_start
    return build_report(scenario, opts, out, wall)


def build_report(scenario: Scenario, opts: RunOptions, out: Path, wall_s: float) -> dict:
    """Merge the nodes' measurements into summary.json, trace.csv, timing.json and the figures."""
    plant_report = json.loads((out / "plant" / "plant_report.json").read_text())
    ecu_report = json.loads((out / "ecu" / "ecu_report.json").read_text())
    plant_tr = read_trace(out / "plant", "plant_trace.csv")
    ecu_tr = read_trace(out / "ecu", "ecu_trace.csv")
    preroll = plant_report.get("preroll_s", 0.0)
    cfg = scenario.controller
    switch_events = [dict(ev, time_s=ev["time_s"] - preroll) for ev in ecu_report["switch_events"]]
    if len(ecu_tr.get("time_s", [])):
        ecu_tr["time_s"] = ecu_tr["time_s"] - preroll
        keep = ecu_tr["time_s"] > -1e-9
        ecu_tr = {k: v[keep] for k, v in ecu_tr.items()}
    switch_events = [ev for ev in switch_events if ev["time_s"] > -1e-9]
    trace = merge_traces(plant_tr, ecu_tr, cfg.target_slip, len(cfg.models), by_time=(opts.mode == "realtime"))
    summary = summarize(scenario, opts.controller, trace, plant_report["vehicle"], switch_events, wall_s)
    summary.update({"run_mode": opts.mode, "bus": opts.bus, "fallback_periods": plant_report["fallback_periods"],
                    "first_fallback_s": plant_report["first_fallback_s"],
                    "ecu_outcome": ecu_report["outcome"], "plant_outcome": plant_report["outcome"]})
    write_summary(out, summary)
    write_trace(out, trace)
    thr = opts.miss_threshold_us if opts.miss_threshold_us is not None else 0.5 * cfg.period_s * 1e6
    write_summary(out, timing_json(out, cfg.period_s, thr, ecu_report, plant_report), name="timing.json")
    if opts.figures:
        run_figures(out, trace, summary)
    return summary
