"""`abs-hil jitter`'s engine: the ECU loop against the vehicle in real time, measured like cyclictest measures.

One run = ``plant_hil.runs.runner.run`` in real time on a copy of the scenario with the asked rate and length
(``derive_scenario``), then ``analyse_run`` on what the processes recorded in their preallocated arrays
(ECU: ``ecu/ecu_loop.npz`` per cycle; vehicle: ``vehicle/latency.npz`` per sensor frame), then cyclictest with the
same period and policy (``plant_hil.jitter.cyclictest``), run after the HIL run, never beside it: on 2 cores
the two would disturb each other. Histograms and statistics are built after the run, never in the loop.

``jitter.json`` (written to the run folder): options, machine context (kernel, virtualisation, CPUs, load,
policy granted), ECU loop ``timing_report`` (lateness against the absolute deadline, execution time, actual
period, misses over the threshold, overruns, skipped cycles, CPU fraction), end-to-end latency
(``plant_hil.jitter.latency``), cyclictest's summary and our/their percentile ratios.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from plant_hil.jitter.hot_cycle import hot_cycle_ns, hot_ratios
from plant_hil.jitter.latency import latency_report
from plant_hil.jitter.stats import histogram_png, timing_report
from plant_hil.nodes import vehicle_files as files
from plant_hil.nodes.vehicle_files import vehicle_file
from plant_hil.sweep import toml_writer

__all__ = ["JitterOptions", "derive_scenario", "dump_toml", "analyse_run", "percentile_ratios", "run_jitter",
           "format_report", "RATIO_KEYS"]

RATIO_KEYS = ("p50_ns", "p99_ns", "p99_9_ns", "p99_99_ns", "max_ns")
MAX_RATE_HZ = 5000.0  # precise mode holds 5 kHz here (docs/sources.md); beyond, the remote bus is the limit


@dataclasses.dataclass(frozen=True)
class JitterOptions:
    """What `abs-hil jitter` was asked for (SI units; see the CLI help)."""

    scenario_path: Path
    out: Path
    rate_hz: float = 1000.0  # requirement: the ECU's 1 kHz control rate
    seconds: float = 10.0  # simulated = wall seconds of braking measured (bounded by the vehicle stopping)
    policy: str = "other"  # "fifo": the ECU asks for SCHED_FIFO + affinity + mlockall + gc freeze (--rt)
    loop: str = "sleep"  # or "precise": sleep to deadline - margin, then spin
    sync: str = "sensor"  # the ECU's schedule (ecu.rt.sensor_sync): "sensor" (phase-locked, frame-released) or "free"
    precise_margin_us: float = 100.0  # docs/sources.md: 100 us margin gives p99 ~4 us at ~9 % CPU
    miss_threshold_us: float | None = None  # default: 10 % of the period
    controller: str = "acm"
    bus: str = "remote"
    cyclictest: bool = True
    priority: int = 80
    cpu: int | None = None  # default: the ECU's (the last CPU)
    cpu_latency_us: int = 0  # with fifo: PM QoS request of ECU and vehicle (and cyclictest's --latency); < 0: none
    link_faults: Path | None = None
    record: bool = False  # bus log off by default: the recorder doubles the remote server's work per frame
    figures: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"rate_hz: in (0, {MAX_RATE_HZ:g}] Hz (got {self.rate_hz})")
        if not 0 < self.seconds <= 600:
            raise ValueError(f"seconds: in (0, 600] (got {self.seconds})")
        if self.policy not in ("other", "fifo"):
            raise ValueError(f"policy: 'other' or 'fifo' (got {self.policy!r})")
        if self.sync not in ("sensor", "free"):
            raise ValueError(f"sync: 'sensor' or 'free' (got {self.sync!r})")
        if self.loop not in ("sleep", "precise"):
            raise ValueError(f"loop: 'sleep' or 'precise' (got {self.loop!r})")
        if self.loop == "precise" and not 0 <= self.precise_margin_us < 1e6 / self.rate_hz:
            raise ValueError(f"precise_margin_us: >= 0 and below the period {1e6 / self.rate_hz:g} us "
                             f"(got {self.precise_margin_us})")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def threshold_us(self) -> float:
        return self.miss_threshold_us if self.miss_threshold_us is not None else 0.1 * self.period_s * 1e6


# ------------------------------------------------------------------------------------------ scenario copy
def dump_toml(data: Mapping[str, Any]) -> str:
    """TOML text for a scenario-shaped mapping (scalars, arrays, tables, arrays of tables); NaN refused."""
    return toml_writer.dumps(dict(data), finite=True)


def derive_scenario(src: Path, dst: Path, *, rate_hz: float, seconds: float) -> Path:
    """Copy of scenario ``src`` at ``dst`` with ``run.control_period_s = 1/rate_hz`` (the ECU's period follows;
    a four-wheel scenario's ``[abs] period_s`` too) and ``run.max_time_s = seconds``; validated by loading it
    back with the loader of its vehicle kind."""
    from ecu.typed_config import load_toml
    from plant_hil.vehicle.scenario import load_scenario, resolve_scenario_path
    from plant_hil.vehicle.scenario4w import is_four_wheel_file, load_scenario4w

    src = resolve_scenario_path(src)
    four_wheel = is_four_wheel_file(src)
    data = load_toml(src)
    data.setdefault("name", src.stem)
    run = dict(data.get("run", {}))
    run["control_period_s"] = 1.0 / rate_hz
    run["max_time_s"] = float(seconds)
    data["run"] = run
    ctrl = dict(data.get("controller", {}))
    ctrl.pop("period_s", None)  # follows run.control_period_s
    if ctrl:
        data["controller"] = ctrl
    else:
        data.pop("controller", None)
    if four_wheel:  # the four-channel ECU runs at the control period (abs-ecu checks the two agree)
        data["abs"] = {**dict(data.get("abs", {})), "period_s": 1.0 / rate_hz}
    data["description"] = f"{data.get('description', '')} [jitter copy: {rate_hz:g} Hz, {seconds:g} s]".strip()
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(f"# Written by abs-hil jitter from {src}\n" + dump_toml(data))
    (load_scenario4w if four_wheel else load_scenario)(dst)  # ConfigError naming dst if the copy is not valid
    return dst


# ------------------------------------------------------------------------------------------ analysis
def percentile_ratios(ours: Mapping[str, Any] | None, theirs: Mapping[str, Any] | None) -> dict | None:
    """ours / theirs for each of RATIO_KEYS (None where either side is missing or theirs is 0)."""
    if not ours or not theirs:
        return None
    out = {}
    for k in RATIO_KEYS:
        a, b = ours.get(k), theirs.get(k)
        out[k.replace("_ns", "")] = (a / b) if (a is not None and b) else None
    return out


def _loop_record(npz: Path, loop: Mapping[str, Any]) -> SimpleNamespace:
    d = np.load(npz)
    return SimpleNamespace(lateness_ns=d["lateness_ns"], execution_ns=d["execution_ns"],
                           actual_period_ns=d["period_ns"], cycles=loop["cycles"], overruns=loop["overruns"],
                           skipped_cycles=loop["skipped_cycles"], mode=loop["mode"],
                           cpu_fraction=loop["cpu_fraction"], stopped_by=loop["stopped_by"],
                           deadline_lateness_ns=d["deadline_lateness_ns"] if "deadline_lateness_ns" in d else None)


def analyse_run(run_dir: Path, period_ns: int, miss_threshold_ns: int) -> dict:
    """Statistics of a finished real-time run folder (``ecu/``, ``vehicle/`` as the runner leaves them)."""
    ecu_report = json.loads((run_dir / "ecu" / "ecu_report.json").read_text())
    vehicle_report = json.loads(vehicle_file(run_dir, files.REPORT).read_text())
    doc: dict = {"period_ns": int(period_ns), "miss_threshold_ns": int(miss_threshold_ns)}
    loop = ecu_report.get("loop")
    npz = run_dir / "ecu" / "ecu_loop.npz"
    doc["ecu"] = timing_report(_loop_record(npz, loop), period_ns, miss_threshold_ns) if loop and npz.exists() else None
    doc["ecu_rt_options"] = ecu_report.get("rt_options")
    doc["ecu_loop_config"] = ecu_report.get("loop_config")
    doc["ecu_sync"] = (loop or {}).get("sync")
    doc["ecu_rejected_by_cause"] = (ecu_report.get("counters") or {}).get("rejected_by_cause")
    doc["vehicle_stalls"] = {k: vehicle_report.get(k) for k in ("stalls", "longest_stall_periods", "caught_up_periods",
                                                               "held_command_periods")}
    lat = vehicle_file(run_dir, files.LATENCY)
    if lat.exists():
        doc["end_to_end"] = latency_report(dict(np.load(lat)), period_ns, period_ns)
    else:
        doc["end_to_end"] = None
    ploop = vehicle_report.get("loop")
    pnpz = vehicle_file(run_dir, files.LOOP)
    doc["vehicle_loop"] = timing_report(_loop_record(pnpz, ploop), period_ns, miss_threshold_ns) if ploop and pnpz.exists() else None
    doc["vehicle"] = vehicle_report.get("vehicle")
    doc["vehicle_frames"] = vehicle_report.get("frames")
    doc["link_faults"] = vehicle_report.get("link_faults")
    doc["caught_up_periods"] = vehicle_report.get("caught_up_periods")
    return doc


def _granted(rt: Mapping[str, Any] | None, name: str) -> bool:
    try:
        return bool(rt["options"][name]["granted"])
    except (TypeError, KeyError):
        return False


def run_jitter(opts: JitterOptions) -> dict:
    """Run, analyse, compare with cyclictest; writes jitter.json (+ PNGs) into ``opts.out``; returns the doc."""
    from plant_hil.jitter import cyclictest as ct
    from plant_hil.jitter.machine import machine_context
    from plant_hil.runs.runner import RunOptions, run

    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    scen = derive_scenario(opts.scenario_path, out / "scenario.toml", rate_hz=opts.rate_hz, seconds=opts.seconds)
    period_ns = round(opts.period_s * 1e9)
    thr_ns = round(opts.threshold_us * 1e3)
    ecu_args = ["--sync", opts.sync, "--priority", str(opts.priority)] + (["--cpu", str(opts.cpu)] if opts.cpu is not None else [])
    vehicle_args = ["--link-faults", str(opts.link_faults)] if opts.link_faults is not None else []
    load_before = _loadavg()
    summary = run(RunOptions(scenario_path=scen, out=out, controller=opts.controller, bus=opts.bus,
                             mode="realtime", record=opts.record, rt=(opts.policy == "fifo"), loop=opts.loop,
                             precise_margin_us=opts.precise_margin_us, miss_threshold_us=opts.threshold_us,
                             figures=False, extra_ecu_args=ecu_args, extra_vehicle_args=vehicle_args,
                             cpu_latency_us=opts.cpu_latency_us,
                             progress=opts.progress))
    doc = analyse_run(out, period_ns, thr_ns)
    rt = doc.get("ecu_rt_options")
    fifo = opts.policy == "fifo" and _granted(rt, "sched_fifo")
    machine = machine_context(SimpleNamespace(to_dict=lambda: rt) if rt else None)
    machine["loadavg_before_run"] = load_before
    cyc = None
    if opts.cyclictest:
        cpu = (rt.get("cpus") or [None])[0] if (rt and _granted(rt, "affinity")) else None
        loops = max(1, int((doc["ecu"] or {}).get("cycles") or round(opts.seconds * opts.rate_hz)))
        # cyclictest under the same CPU latency request as our loop had (its own --latency), or none.
        held = opts.cpu_latency_us if (opts.policy == "fifo" and _granted(rt, "cpu_dma_latency")) else None
        cyc = ct.run_cyclictest(opts.period_s, loops, policy="fifo" if fifo else "other", priority=opts.priority,
                                cpu=cpu, lock_memory=fifo and _granted(rt, "mlockall"), miss_threshold_ns=thr_ns,
                                cpu_latency_us=held)
    lat = (doc["ecu"] or {}).get("lateness")
    # the floor of the execution time: the same scenario's cycle run hot in one process, right after the run
    hot = hot_ratios((doc["ecu"] or {}).get("execution"), hot_cycle_ns(scen, opts.controller))
    doc = {
        "tool": "abs-hil jitter",
        "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(opts).items()},
        "scenario_copy": str(scen),
        "policy_requested": opts.policy,
        "policy_granted": (rt or {}).get("policy", "SCHED_OTHER") if opts.policy == "fifo" else "SCHED_OTHER",
        "machine": machine,
        "run_summary": {k: summary.get(k) for k in ("scenario", "vehicle", "controller", "iae",
                                                     "reference_speed_error_rms", "stop_time_s", "stop_distance_m",
                                                     "simulated_s", "fallback_periods", "real_time_factor")},
        **doc,
        # a timed bus (--bus 'unixdgram:?bitrate=N'): each frame's wire time and queueing, its measured worst
        # response and the schedulability analysis' bound (plant_hil.runs.report.wire_summary)
        "bus_wire": summary.get("bus_wire"),
        "cyclictest": cyc.to_dict() if cyc is not None else None,
        "ratio_to_cyclictest": percentile_ratios(lat, cyc.summary if cyc is not None else None),
        "execution_to_hot_cycle": hot,
        "files": {"ecu_per_cycle": "ecu/ecu_loop.npz (lateness_ns, execution_ns, period_ns, deadline_index)",
                  "per_sensor_frame": "vehicle/latency.npz (produced/wire/arrival/applied _ns, k_produced, k_applied)"},
    }
    if opts.figures:
        doc["figures"] = _figures(out, doc, cyc)
    (out / "jitter.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def _loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def _figures(out: Path, doc: dict, cyc) -> list[str]:
    """Log-y histograms, 1 us bins: ECU lateness / execution / period, end-to-end latency, cyclictest."""
    from plant_hil.jitter.latency import end_to_end_ns

    paths = []
    rate = 1e9 / doc["period_ns"]
    d = np.load(out / "ecu" / "ecu_loop.npz")
    tag = f"{rate:g} Hz {doc['options']['loop']}, {doc['policy_granted']}"
    for key, title in (("lateness_ns", "ECU wake lateness (wake - deadline)"),
                       ("execution_ns", "ECU execution time (read-update-write)"),
                       ("period_ns", "ECU actual period (wake to wake)")):
        vals = d[key][1:] if key == "period_ns" else d[key]
        paths.append(histogram_png(vals, out / f"jitter_{key[:-3]}.png", f"{title}, {tag}"))
    lat = vehicle_file(out, files.LATENCY)
    if lat.exists():
        e2e = end_to_end_ns(dict(np.load(lat)), "arrival")
        paths.append(histogram_png(e2e, out / "jitter_end_to_end.png",
                                   f"End-to-end latency (sensor send -> command at the vehicle), {tag}", max_bins=5000))
    if cyc is not None and cyc.values_ns is not None:
        paths.append(histogram_png(cyc.values_ns, out / "jitter_cyclictest.png",
                                   f"cyclictest latency ({cyc.policy}), {rate:g} Hz"))
    return [str(Path(p).name) for p in paths]


# ------------------------------------------------------------------------------------------ printing
def _us(v) -> str:
    return "      -" if v is None else f"{v / 1000:7.1f}"


def _r(v) -> str:
    return "    -" if v is None else f"{v:5.2f}"


def _latency_text(doc: dict) -> str:
    """The ECU's PM QoS CPU latency request as the report line says it: held (N us), refused (why) or none."""
    out = (((doc.get("ecu_rt_options") or {}).get("options") or {}).get("cpu_dma_latency")) or {}
    if not out.get("requested"):
        return "none"
    return f"{out.get('value')} us held" if out.get("granted") else f"refused ({out.get('error')})"


#: The real-time ECU cycle's execution time as a multiple of the same cycle's hot in-process cost (its p50): the
#: targets of the node loops (what waking up, the socket calls and the machine may add to the interpreter's work).
EXEC_P50_TARGET = 2.0
EXEC_P99_TARGET = 4.0


def format_report(doc: dict) -> str:
    """The human summary `abs-hil jitter` prints."""
    m = doc["machine"]
    o = doc["options"]
    lines = [f"machine: {m['kernel']['release']} ({m['kernel']['preempt']}), {m['cpu_count']} CPU, "
             f"virt={m['virtualisation']['systemd_detect_virt']}, load {m.get('loadavg_before_run')} before, "
             f"{m['loadavg_1_5_15']} after",
             f"ECU loop: {1e9 / doc['period_ns']:g} Hz {o['loop']}"
             + (f" (margin {o['precise_margin_us']:g} us)" if o["loop"] == "precise" else "")
             + f", policy asked {o['policy']}, granted {doc['policy_granted']}, CPU latency request "
             + _latency_text(doc) + "; miss = wake > "
             f"{doc['miss_threshold_ns'] / 1000:g} us late or a skipped deadline"]
    e = doc.get("ecu")
    if e:
        lines.append(f"  {'':<22}{'min':>8}{'mean':>8}{'sd':>8}{'p50':>8}{'p99':>8}{'p99.9':>8}{'p99.99':>8}{'max':>8}  (us)")
        for key, label in (("lateness", "wake lateness"), ("execution", "execution time"), ("period", "actual period")):
            s = e[key]
            lines.append(f"  {label:<22}{_us(s['min_ns'])} {_us(s['mean_ns'])} {_us(s['stddev_ns'])}"
                         f"{_us(s['p50_ns'])} {_us(s['p99_ns'])} {_us(s['p99_9_ns'])} {_us(s['p99_99_ns'])} {_us(s['max_ns'])}")
        ee = (doc.get("end_to_end") or {})
        for key, label in (("end_to_end_arrival", "end-to-end (arrival)"), ("end_to_end_applied", "end-to-end (applied)")):
            s = ee.get(key)
            if s and s["count"]:
                lines.append(f"  {label:<22}{_us(s['min_ns'])} {_us(s['mean_ns'])} {_us(s['stddev_ns'])}"
                             f"{_us(s['p50_ns'])} {_us(s['p99_ns'])} {_us(s['p99_9_ns'])} {_us(s['p99_99_ns'])} {_us(s['max_ns'])}")
        lines.append(f"  cycles {e['cycles']}, deadlines {e['deadlines']}, late {e['late_cycles']}, overruns "
                     f"{e['overruns']}, skipped {e['skipped_cycles']}, miss rate {100 * (e['miss_rate'] or 0):.3f} %, "
                     f"ECU CPU {100 * (e['cpu_fraction'] or 0):.1f} % of a core")
        if ee:
            lines.append(f"  sensor frames {ee['frames_produced']}, answered {ee['frames_answered']}, unanswered "
                         f"{ee['unanswered']}; answer in vehicle periods p50 {ee['periods']['p50_ns']} "
                         f"max {ee['periods']['max_ns']}")
        d = e.get("deadline_lateness")
        if d:
            lines.append(f"  {'wake - own deadline':<22}{_us(d['min_ns'])} {_us(d['mean_ns'])} {_us(d['stddev_ns'])}"
                         f"{_us(d['p50_ns'])} {_us(d['p99_ns'])} {_us(d['p99_9_ns'])} {_us(d['p99_99_ns'])} "
                         f"{_us(d['max_ns'])}  (misses measured on this row)")
    sync = doc.get("ecu_sync") or {}
    if sync.get("mode") == "sensor":
        lines.append(f"  schedule: phase-locked to the sensor frame; released by the frame {sync['released_by_frame']}, "
                     f"at the own deadline {sync['timed_out']}, cycles with 2+ sensor frames "
                     f"{sync.get('cycles_with_two_or_more_sensor_frames')}; phase error (2nd half) p50 "
                     f"{(sync['phase_error_second_half_p50_ns'] or 0) / 1e3:.1f} us")
    elif sync:
        lines.append("  schedule: free-running (--sync free)")
    if ee and ee.get("unanswered"):
        vs = doc.get("vehicle_stalls") or {}
        lines.append(f"  unanswered {ee['unanswered']}: ECU rejected {doc.get('ecu_rejected_by_cause') or {}} (a vehicle "
                     f"stall that skips n >= 2 deadlines jumps the alive counter by n + 1 > the E2E max delta 2: the "
                     f"next 2 frames are refused, then resynced); vehicle stalls {vs.get('stalls')}, longest {vs.get('longest_stall_periods')} periods")
    pl = doc.get("vehicle_loop")
    if pl:
        lines.append(f"  vehicle loop: cycles {pl['cycles']}, late {pl['late_cycles']}, skipped {pl['skipped_cycles']}, "
                     f"miss rate {100 * (pl['miss_rate'] or 0):.3f} %, lateness p50 {_us(pl['lateness']['p50_ns'])} "
                     f"p99 {_us(pl['lateness']['p99_ns'])} us, CPU {100 * (pl['cpu_fraction'] or 0):.1f} % of a core")
    lines += bus_wire_lines(doc.get("bus_wire"))
    c = doc.get("cyclictest")
    if c is not None:
        if c["summary"] is None:
            lines.append(f"cyclictest: not run ({c['reason']})")
        else:
            s = c["summary"]
            lines.append(f"cyclictest ({c['policy']}, same period, after our run): p50 {_us(s['p50_ns'])}  p99 "
                         f"{_us(s['p99_ns'])}  p99.9 {_us(s['p99_9_ns'])}  max {_us(s['max_ns'])} us")
            r = doc.get("ratio_to_cyclictest") or {}
            lines.append(f"ours / cyclictest lateness: p50 {_r(r.get('p50'))}  p99 {_r(r.get('p99'))}  "
                         f"p99.9 {_r(r.get('p99_9'))}  max {_r(r.get('max'))}")
    h = doc.get("execution_to_hot_cycle")
    if h:
        lines.append(f"ECU cycle execution / the same cycle hot in-process (p50 {h['hot_p50_ns'] / 1e3:.1f} us over "
                     f"{h['hot_cycles']} cycles, this run): p50 {_r(h['p50'])} (target <= {EXEC_P50_TARGET:g}), "
                     f"p99 {_r(h['p99'])} (target <= {EXEC_P99_TARGET:g})")
    e2e = doc.get("end_to_end") or {}
    if e2e:
        lines.append(f"unanswered sensor frames: {e2e['unanswered']} of {e2e['frames_produced']} (target 0 on a "
                     f"quiet machine)")
    rs = doc.get("run_summary") or {}
    if rs.get("simulated_s") is not None:
        quality = (f"IAE {rs['iae']:.4f}" if rs.get("iae") is not None else  # the four-wheel run: its reference
                   f"reference speed error RMS {100 * (rs.get('reference_speed_error_rms') or 0):.2f} %")
        lines.append(f"braking: {rs['scenario']} {str(rs['controller']).upper()}, {rs['simulated_s']:.2f} s simulated, "
                     f"{quality}, fallback periods {rs['fallback_periods']}")
    return "\n".join(lines)


def bus_wire_lines(wire: dict | None) -> list[str]:
    """The timed bus's part of the report: per frame, its time on the wire, its queueing behind other frames,
    its worst response (send call to end of frame) and the CAN schedulability analysis' bound for it."""
    if not wire:
        return []
    data = f" (data phase {wire['data_bitrate_bps'] / 1000:g} kbit/s)" if wire.get("data_bitrate_bps") else ""
    lines = [f"bus: {wire['bitrate_bps'] / 1000:g} kbit/s{data}, measured load {100 * (wire['load'] or 0):.1f} % "
             f"(DBC worst case {100 * wire['dbc_worst_case_load']:.1f} %); per frame (us):",
             f"  {'id':>5}{'frames':>8}{'wire mean':>11}{'wire max':>10}{'queue mean':>12}{'queue max':>11}"
             f"{'response max':>14}{'bound':>8}"]
    for fid, r in wire["by_id"].items():
        n = max(1, r["frames"])
        bound = r.get("rta_bound_ns")
        lines.append(f"  {fid:>5}{r['frames']:>8}{r['wire_ns'] / n / 1e3:>11.1f}{r['max_wire_ns'] / 1e3:>10.1f}"
                     f"{r['queue_ns'] / n / 1e3:>12.1f}{r['max_queue_ns'] / 1e3:>11.1f}"
                     f"{r['max_response_ns'] / 1e3:>14.1f}{'-' if bound is None else f'{bound / 1e3:.0f}':>8}")
    if wire.get("over_rta_bound"):
        lines.append(f"  over the analysis' bound: {', '.join(wire['over_rta_bound'])} (frames queued more often "
                     f"than their DBC cycle, e.g. a vehicle catching up after a stall, are outside its assumptions)")
    return lines
