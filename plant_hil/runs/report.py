"""A bus run's report: the nodes' measurements merged into summary.json, trace.csv, timing.json and the figures.

The results have the offline runner's layout (summary.json, trace.csv, figures) plus timing.json; with a fault
file, ``summary["faults"]`` says what the faults did (``fault_summary``).
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from plant_hil.nodes import vehicle_files as files
from plant_hil.nodes.vehicle_files import vehicle_dir, vehicle_file
from plant_hil.runs.offline import merge_traces, summarize
from plant_hil.runs.options import RunOptions
from plant_hil.runs.processes import RunError
from plant_hil.runs.results import read_trace, write_summary, write_traces
from plant_hil.vehicle.scenario import Scenario


def _loop_record(npz_path: Path, report_loop: dict | None):
    """A LoopRecord-shaped object from a node's npz + report, for jitter.stats.timing_report."""
    if report_loop is None or not npz_path.exists():
        return None
    d = np.load(npz_path)
    return SimpleNamespace(lateness_ns=d["lateness_ns"], execution_ns=d["execution_ns"],
                           actual_period_ns=d["period_ns"], cycles=report_loop["cycles"],
                           overruns=report_loop["overruns"], skipped_cycles=report_loop["skipped_cycles"],
                           mode=report_loop["mode"], cpu_fraction=report_loop["cpu_fraction"],
                           stopped_by=report_loop["stopped_by"],
                           deadline_lateness_ns=d["deadline_lateness_ns"] if "deadline_lateness_ns" in d else None)


def timing_json(out: Path, period_s: float, miss_threshold_us: float, ecu_report: dict, vehicle_report: dict) -> dict:
    """timing.json: ECU loop (lateness/execution/period percentiles, misses, overruns), vehicle loop, latency."""
    from plant_hil.jitter.stats import timing_report

    period_ns = round(period_s * 1e9)
    thr_ns = round(miss_threshold_us * 1e3)
    doc = {"period_s": period_s, "miss_threshold_us": miss_threshold_us,
           "miss_definition": "wake later than the threshold after its absolute deadline, or a deadline skipped "
                              "after an overrun"}
    for name, rep, npz in (("ecu", ecu_report, out / "ecu" / "ecu_loop.npz"),
                           ("vehicle", vehicle_report, vehicle_file(out, files.LOOP))):
        rec = _loop_record(npz, rep.get("loop"))
        doc[name] = timing_report(rec, period_ns, thr_ns) if rec is not None else None
    if ecu_report.get("rt_options"):
        doc["ecu_rt_options"] = ecu_report["rt_options"]
    doc["sensor_to_command_latency_us"] = vehicle_report.get("latency_us")
    doc["ecu_counters"] = ecu_report.get("counters")
    return doc


def stalls_summary(vehicle_report: dict, ecu_report: dict) -> dict | None:
    """Real time: what stalled, never hidden (a stall the loops rode out is still one)."""
    if vehicle_report.get("loop") is None:
        return None
    loop = ecu_report.get("loop") or {}
    sync = loop.get("sync") or {}
    return {"vehicle_stalls": vehicle_report.get("stalls"),
            "vehicle_longest_stall_periods": vehicle_report.get("longest_stall_periods"),
            "vehicle_caught_up_periods": vehicle_report.get("caught_up_periods"),
            "vehicle_held_command_periods": vehicle_report.get("held_command_periods"),
            "vehicle_skipped_deadlines": vehicle_report["loop"].get("skipped_cycles"),
            "ecu_skipped_deadlines": loop.get("skipped_cycles"), "ecu_overruns": loop.get("overruns"),
            # between the vehicle's first and last frame; the total adds the start-up and the run-down
            "ecu_cycles_without_sensor_frame": sync.get("timed_out_in_stream"),
            "ecu_cycles_without_sensor_frame_total": sync.get("timed_out"),
            "vehicle_rt": (vehicle_report.get("rt_options") or {}).get("policy"),
            "ecu_rt": (ecu_report.get("rt_options") or {}).get("policy")}


def _peer_name(sock: str, pids: dict[int, str]) -> str:
    """A unixdgram peer's socket file (``PID-ID.sock``) as the run's participant name, else the pid's owner."""
    try:
        pid = int(sock.split("-", 1)[0])
    except ValueError:
        return sock
    return pids.get(pid) or f"pid {pid} (not started by the run)"


def bus_accounting(ecu_report: dict, vehicle_report: dict, pids: dict[int, str]) -> dict | None:
    """What each sender of the run did not deliver, per receiver by name (``recorder``, ``dashboard``, ``pid N
    (not started by the run)`` for an external logger): from the senders' own counts (``ecu.comms.unixbus``
    ``stats()``), None where the bus keeps none. ``stalled``: receivers dropped from the run after a whole
    ``tx_block_s`` wait (they stopped reading); every frame sent after that is in their count."""
    doc = {}
    for sender, rep in (("ecu", ecu_report), ("vehicle", vehicle_report)):
        st = rep.get("bus_stats")
        if not st:
            continue
        by_peer: dict[str, int] = {}
        for sock, n in (st.get("tx_dropped_by_peer") or {}).items():
            name = _peer_name(sock, pids)
            by_peer[name] = by_peer.get(name, 0) + int(n)
        doc[sender] = {"tx_frames": st.get("tx_frames"), "tx_dropped": st.get("tx_dropped"),
                       "tx_dropped_by_peer": by_peer,
                       "stalled": sorted({_peer_name(p, pids) for p in st.get("peers_stalled") or ()}),
                       "tx_waited": st.get("tx_waited"), "tx_block_s": st.get("tx_block_s"),
                       "rx_dropped": st.get("rx_dropped"), "sender_id": st.get("id")}
    return doc or None


def wire_summary(ecu_report: dict, vehicle_report: dict, mode: str, period_s: float, rig: str,
                 fd: bool = False) -> dict | None:
    """What the run's two senders put on a timed bus (``?bitrate=``; None on any other bus): frames, bits, wire
    time and the measured load, per identifier with its wire time and (real time) its queueing delay.

    Load: the senders' wire time (frames with their intermission, as the DBC's load figure counts them) over the
    time it was measured on: in lockstep the simulated time, i.e. the vehicle's LockstepTick count x the period
    (one tick per period, the tick itself takes no wire time); in real time the span from the first frame's start
    to the last frame's end on the machine's monotonic clock. ``dbc_worst_case_load``: the DBC's figure for the
    rig with worst-case stuffing over the same frames (those with wire time and in the schedule), which the measured load must not
    exceed when every frame keeps its cycle time. ``fd``: the rig sends its CAN FD frames (``[can] fd``), which
    the analysis then schedules in place of the Classical frames they replace."""
    from ecu.comms import dbc

    senders = {name: (rep.get("bus_stats") or {}).get("wire") for name, rep in (("ecu", ecu_report),
                                                                                ("vehicle", vehicle_report))}
    senders = {k: v for k, v in senders.items() if v}
    if not senders:
        return None
    first = next(iter(senders.values()))
    wire_ns = sum(w["wire_ns"] for w in senders.values())
    by_id: dict[str, dict] = {}
    for w in senders.values():
        for fid, row in w["by_id"].items():
            acc = by_id.setdefault(fid, {"frames": 0, "bits": 0, "wire_ns": 0, "max_wire_ns": 0, "queue_ns": 0,
                                         "max_queue_ns": 0, "max_response_ns": 0})
            for k in ("frames", "bits", "wire_ns", "queue_ns"):
                acc[k] += row[k]
            for k in ("max_wire_ns", "max_queue_ns", "max_response_ns"):
                acc[k] = max(acc[k], row[k])
    if mode == "lockstep":
        ticks = int((senders.get("vehicle") or {}).get("untimed_frames", {}).get(f"{dbc.frame_id('LockstepTick'):X}", 0))
        span_ns = round(ticks * period_s * 1e9)
        basis = f"simulated time: {ticks} LockstepTick periods of {period_s * 1e3:g} ms"
    else:
        starts = [w["first_start_ns"] for w in senders.values() if w["frames"]]
        ends = [w["last_end_ns"] for w in senders.values() if w["frames"]]
        span_ns = max(ends) - min(starts) if starts else 0
        basis = "wall time from the first frame's start to the last frame's end"
    untimed = {dbc.frame_id(n) for n in dbc.untimed_frames()}
    # each frame's worst response by the analysis (plant_hil.jitter.can_rta) beside the measured one; the worst-case
    # load is the same frames' (an FD frame's worst-case time in place of the Classical frame it replaces)
    from plant_hil.jitter.can_rta import response_times, rig_frames

    frames = rig_frames(rig, first["bitrate_bps"], untimed, first["data_bitrate_bps"], fd)
    worst_load = sum(f.tx_ns / f.period_ns for f in frames)
    analysed = response_times(frames, 1e9 / first["bitrate_bps"])
    bounds = {f"{f.frame_id:X}": analysed[f.name] for f in frames}
    for fid, acc in by_id.items():
        acc["rta_bound_ns"] = bounds.get(fid)
    return {"bitrate_bps": first["bitrate_bps"], "data_bitrate_bps": first["data_bitrate_bps"],
            "wire": first["mode"], "frames": sum(w["frames"] for w in senders.values()),
            "bits": sum(w["bits"] for w in senders.values()), "wire_ns": wire_ns, "span_ns": span_ns,
            "load_basis": basis, "load": wire_ns / span_ns if span_ns else None,
            "dbc_worst_case_load": worst_load,
            "over_rta_bound": sorted(fid for fid, acc in by_id.items() if acc["rta_bound_ns"] is not None
                                     and acc["max_response_ns"] > acc["rta_bound_ns"]),
            "rejected": {k: w["rejected"] for k, w in senders.items() if w["rejected"]},
            "by_id": dict(sorted(by_id.items(), key=lambda kv: int(kv[0], 16)))}


def build_report(scenario: Scenario, opts: RunOptions, out: Path, wall_s: float, faults: dict | None = None,
                 extra: dict | None = None, pids: dict[int, str] | None = None) -> dict:
    """Merge the nodes' measurements into summary.json, trace.csv, timing.json and the figures.

    What is said about the ECU comes from what survives kill -9 (``plant_hil.runs.ecu_record``): its report at a
    clean exit, else the trace it streamed to disk up to its last cycle (switches cut to those the bus log
    shows), else the bus log's EcuSwitchEvents; ``summary["ecu_record"]["source"]`` names it. After a restart
    the ECU's files are the last instance's: the ECU columns of trace.csv are left empty, switches come from
    the bus log. ``extra``: the runner's own entries for the summary (its CPU latency request).
    """
    from plant_hil.runs.ecu_record import ecu_record

    vehicle_report = json.loads(vehicle_file(out, files.REPORT).read_text())
    restarted = bool(faults and len(faults.get("ecu_instances", [])) > 1)
    cfg = scenario.controller
    # What the ECU did, from what survives kill -9 (plant_hil.runs.ecu_record): its report, else its streamed trace
    # (+ the bus log's switch events), else the bus log.
    rec = ecu_record(out / "ecu", opts.bus_log(), cfg.period_s, restarted=restarted)
    if rec["report"] is not None:
        ecu_report = rec["report"]
    elif faults is not None:
        ecu_report = {"outcome": "killed", "error": "", "switch_events": [], "counters": None, "loop": None}
    else:
        raise RunError(f"ECU wrote no report ({out / 'ecu' / 'ecu_report.json'})")
    vehicle_tr = read_trace(vehicle_dir(out), vehicle_file(out, files.TRACE).name)
    ecu_tr = dict(rec["trace"]) if rec["trace"] is not None else {"time_s": np.empty(0)}
    bus_times = rec["source"] == "bus_log"  # already simulated time since braking began
    preroll = vehicle_report.get("preroll_s", 0.0)
    switch_events = [dict(ev, time_s=ev["time_s"] - (0.0 if bus_times else preroll)) for ev in rec["switch_events"]]
    if len(ecu_tr.get("time_s", [])):
        ecu_tr["time_s"] = ecu_tr["time_s"] - preroll
        keep = ecu_tr["time_s"] > -1e-9
        ecu_tr = {k: v[keep] for k, v in ecu_tr.items()}
    switch_events = [ev for ev in switch_events if ev["time_s"] > -1e-9]
    trace = merge_traces(vehicle_tr, ecu_tr, cfg.target_slip, len(cfg.models), by_time=(opts.mode == "realtime"))
    summary = summarize(scenario, opts.controller, trace, vehicle_report["vehicle"], switch_events, wall_s)
    # wall_time_s counts the processes' start-up and stop; the vehicle's loop alone is what a lockstep run's
    # speed is (vehicle_report.json wall_s: from its first period to its last)
    loop_s = vehicle_report.get("wall_s")
    summary["loop_wall_s"] = loop_s
    summary["loop_real_time_factor"] = summary["simulated_s"] / loop_s if loop_s else None
    summary.update({"run_mode": opts.mode, "bus": opts.bus, "fallback_periods": vehicle_report["fallback_periods"],
                    "first_fallback_s": vehicle_report["first_fallback_s"],
                    "stalls": stalls_summary(vehicle_report, ecu_report),
                    "ecu_outcome": ecu_report["outcome"], "vehicle_outcome": vehicle_report["outcome"],
                    "ecu_record": {k: v for k, v in rec.items() if k not in ("report", "trace", "switch_events")},
                    # what each node ran: compiled kernels or their Python references (the same numbers)
                    "kernels": {"ecu": ecu_report.get("kernels"), "vehicle": vehicle_report.get("kernels")},
                    "bus_drops": bus_accounting(ecu_report, vehicle_report, pids or {}),
                    "bus_wire": wire_summary(ecu_report, vehicle_report, opts.mode, cfg.period_s, "QuarterCar"),
                    **(extra or {})})
    if faults is not None:
        summary["faults"] = fault_summary(faults, vehicle_report, vehicle_tr, ecu_report,
                                           opts.bus_log(), cfg.period_s, vehicle_dir(out))
    write_summary(out, summary)
    write_traces(out, trace, opts.trace_format, opts.source_comment())
    thr = opts.miss_threshold_us if opts.miss_threshold_us is not None else 0.5 * cfg.period_s * 1e6
    timing = timing_json(out, cfg.period_s, thr, ecu_report, vehicle_report)
    timing["bus_drops"] = summary["bus_drops"]
    timing["bus_wire"] = summary["bus_wire"]
    write_summary(out, timing, name="timing.json")
    if opts.figures:
        from plant_hil.runs.figures import run_figures  # matplotlib: ~0.3 s to import, only here

        run_figures(out, trace, summary)
    return summary


def _last_answer_before_gap(k_applied: np.ndarray, k_from: int, gap_periods: int) -> int | None:
    """Period of the last ECU answer at or after ``k_from`` before the first gap of more than ``gap_periods``."""
    ka = np.unique(k_applied[k_applied >= max(k_from, 0)])
    if not len(ka):
        return None
    gaps = np.nonzero(np.diff(ka) > gap_periods)[0]
    return int(ka[gaps[0]] if len(gaps) else ka[-1])


def fault_summary(faults: dict, vehicle_report: dict, vehicle_tr: dict, ecu_report: dict, bus_log: Path | None,
                   period_s: float, vehicle_folder: Path | None = None) -> dict:
    """What the faults did: fallback after each ECU kill (vehicle's own records), bus-stop exits, rejects.

    Fallback after a kill is measured in simulated time from the last period in which an answer of the killed
    ECU took effect in the vehicle (``latency.npz`` k_applied: the first command naming a new sensor frame) to
    the first period of conventional braking after it. The killed ECU's last answer is the last one before
    the first gap of more than 50 periods from (the runner's view of) the kill time on.
    """
    from plant_hil.faults.events import accepted_command_sim_times

    out = {k: faults.get(k) for k in ("file", "events", "ecu_instances", "bus_stop", "not_fired")}
    inj = faults.get("injector")
    out["injector_sent"] = {s["table"]: s["sent"] for s in inj["sent"]} if inj else None
    out["ecu_rejected_by_cause"] = (ecu_report.get("counters") or {}).get("rejected_by_cause")
    out["vehicle_rejected_by_cause"] = vehicle_report["frames"].get("command_rejected_by_cause")
    t, fb = vehicle_tr.get("time_s", np.empty(0)), vehicle_tr.get("fallback_active", np.empty(0))
    kill_events = [ev for ev in faults.get("events", []) if ev["action"] == "kill_ecu"]
    if not kill_events:
        out["ecu_kills"] = []
        return out
    lat_path = vehicle_folder / "latency.npz" if vehicle_folder is not None else None
    k_applied = np.load(lat_path)["k_applied"] if lat_path is not None and lat_path.exists() else None
    cmd_t = np.asarray(accepted_command_sim_times(bus_log, period_s) if bus_log is not None and bus_log.exists()
                       else [], dtype=float)
    kills = []
    for ev in kill_events:
        t_kill = ev["sim_s"] if ev["sim_s"] is not None else 0.0
        k_kill = int(round(t_kill / period_s))
        k = {"kill_sim_s": ev["sim_s"]}
        k_last = _last_answer_before_gap(k_applied, k_kill - 50, 50) if k_applied is not None else None
        if k_last is not None:
            after = np.nonzero((np.arange(len(fb)) > k_last) & (fb > 0.5))[0]
            k["last_answer_s"] = k_last * period_s
            if len(after):
                k["first_fallback_s"] = float(t[after[0]])
                k["fallback_after_last_command_s"] = float(t[after[0]]) - k_last * period_s
        # The same from the bus log (sim time rebuilt from VehicleTruth + WheelSpeed count: early after a
        # stall, so this one is an upper bound).
        if len(cmd_t):
            before = cmd_t[(cmd_t >= t_kill - 0.05)]
            gaps = np.nonzero(np.diff(before) > 0.05)[0] if len(before) else []
            if len(before):
                last = float(before[gaps[0]] if len(gaps) else before[-1])
                after = np.nonzero((t > last + 1e-9) & (fb > 0.5))[0]
                k["last_bus_command_s"] = last
                if len(after):
                    k["fallback_after_last_bus_command_s"] = float(t[after[0]]) - last
        kills.append(k)
    out["ecu_kills"] = kills
    return out
