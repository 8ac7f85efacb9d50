"""What the rig knows about the ECU after a run, from what survives ``kill -9`` of it.

Three sources, best first; the run's summary names the one it used (``summary["ecu_record"]["source"]``):

* ``ecu_report`` -- ``ecu/ecu_report.json`` + ``ecu_trace.csv``, written by the ECU at a clean exit only;
* ``ecu_trace_stream`` -- ``ecu/ecu_trace.stream``, the trace the ECU maps to a file as it records it
  (``ecu.measurement``), complete up to its last cycle after a kill. Its switches are cut to those the bus log
  shows went out as EcuSwitchEvent (with a bus log): the summary then says what the vehicle side could see;
* ``bus_log`` -- the EcuSwitchEvent frames of ``bus.log`` (switch times rebuilt from the log: see
  ``switch_events_from_bus_log``), e.g. after a restart, when the second ECU's files replace the first's.
"""

from __future__ import annotations

import math
from pathlib import Path

from ecu.comms import codec, dbc
from ecu.rx_guard import GuardedReceiver
from plant_hil.can_logs import log_reader

_CYCLE_MOD = 1 << 13  # EcuSwitchEvent.CycleCount / EcuTiming.CycleCount: 13 bits


def switch_events_from_bus_log(bus_log: Path, period_s: float) -> list[dict]:
    """The EcuSwitchEvent frames of a bus log as ``EcuTrace.switch_events`` dicts, in order, plus
    ``switch_count`` and ``cycle_count`` as sent.

    ``time_s`` is simulated time rebuilt from the log: the newest VehicleTruth.SimTime_s plus one period per
    WheelSpeed frame the ECU's receive check would accept (an injector's copies are not counted), minus the
    cycles between the switch (its CycleCount) and the cycle that sent the frame (the last EcuTiming's
    CycleCount plus the BrakeCmds since: the ECU sends one per cycle). To a period in lockstep; in real time the ECU's
    cycles and the sensor's periods drift apart by a few, so it is good to a few ms.
    """
    ids = {n: dbc.frame_id(n) for n in ("VehicleTruth", "WheelSpeed", "BrakeCmd", "EcuTiming", "EcuSwitchEvent")}
    wheel_rx, cmd_rx = GuardedReceiver(["WheelSpeed"]), GuardedReceiver(["BrakeCmd"])
    sim = math.nan
    timing_cycle: int | None = None
    cmds_since_timing = 0
    out: list[dict] = []
    for msg in log_reader(bus_log):
        fid = msg.arbitration_id
        if fid == ids["VehicleTruth"]:
            res = codec.decode_plant_truth(msg)
            if type(res) is codec.VehicleTruth:
                sim = res.sim_time_s
        elif fid == ids["WheelSpeed"]:
            if type(wheel_rx.decode(msg)) is codec.WheelSpeed:
                sim += period_s
        elif fid == ids["BrakeCmd"]:
            if type(cmd_rx.decode(msg)) is codec.BrakeCmd:
                cmds_since_timing += 1
        elif fid == ids["EcuTiming"]:
            res = codec.decode_ecu_timing(msg)
            if type(res) is codec.EcuTiming:
                timing_cycle, cmds_since_timing = res.cycle_count, 0
        elif fid == ids["EcuSwitchEvent"]:
            ev = codec.decode_ecu_switch_event(msg)
            if type(ev) is not codec.EcuSwitchEvent:
                continue
            lag = 0
            if timing_cycle is not None:
                # Cycle k sends BrakeCmd, ..., EcuSwitchEvent, ..., EcuTiming (if due) in that order.
                emit = timing_cycle + cmds_since_timing
                lag = (emit - ev.cycle_count) % _CYCLE_MOD
                if lag > 1000:  # not plausible (a restart reset the counts): no correction
                    lag = 0
            t = sim - lag * period_s if not math.isnan(sim) else math.nan
            out.append({"time_s": t, "from": ev.from_model, "to": ev.to_model, "delta_v": ev.delta_v,
                        "switch_count": ev.switch_count, "cycle_count": ev.cycle_count})
    return out


def ecu_record(ecu_dir: Path, bus_log: Path | None, period_s: float, *, restarted: bool) -> dict:
    """The ECU's trace columns, switch events and counters from the best surviving source (module docstring).

    Returns ``{"source", "report", "trace", "switch_events", "note", ...}``; ``trace`` is None without one.
    """
    import json

    from ecu.measurement import read_stream
    from plant_hil.runs.results import read_trace

    report_path = ecu_dir / "ecu_report.json"
    bus_events = (switch_events_from_bus_log(bus_log, period_s)
                  if bus_log is not None and bus_log.exists() else None)
    rec: dict = {"bus_log_switch_events": None if bus_events is None else len(bus_events)}
    if restarted:
        # Every ECU instance wrote to the same folder: its files are the last instance's only.
        rec.update(source="bus_log" if bus_events is not None else "none", trace=None,
                   switch_events=bus_events or [], report=None,
                   note="ECU restarted: its files are the last instance's; switches of every instance from the "
                        "bus log" if bus_events is not None else "ECU restarted and no bus log: no switches")
        if report_path.exists():
            rec["report"] = json.loads(report_path.read_text())
        return rec
    if report_path.exists():
        report = json.loads(report_path.read_text())
        has_csv = (ecu_dir / "ecu_trace.csv").exists()
        rec.update(source="ecu_report", report=report, switch_events=report["switch_events"],
                   trace=read_trace(ecu_dir, "ecu_trace.csv") if has_csv else None, note="the ECU exited cleanly")
        return rec
    stream = ecu_dir / "ecu_trace.stream"
    if stream.exists():
        cols, events = read_stream(stream)
        rec.update(source="ecu_trace_stream", report=None, trace=cols, trace_rows=int(len(cols["time_s"])),
                   last_sample_s=float(cols["time_s"][-1]) if len(cols["time_s"]) else None,
                   stream_switch_events=len(events))
        if bus_events is not None:
            n = len(bus_events)
            same = [(e["from"], e["to"]) for e in events[:n]] == [(e["from"], e["to"]) for e in bus_events]
            rec["stream_agrees_with_bus_log"] = same
            if same:
                rec["source"] = "ecu_trace_stream+bus_log"
                rec["switch_events"] = events[:n]
                rec["note"] = (f"ECU killed: trace from its stream ({rec['trace_rows']} samples); switches that "
                               f"reached the bus ({n} of {len(events)} recorded)")
            else:
                rec["source"] = "bus_log"
                rec["switch_events"] = bus_events
                rec["note"] = "ECU killed: its stream and the bus log disagree on the switches; the bus log's used"
        else:
            rec["switch_events"] = events
            rec["note"] = f"ECU killed: trace and switches from its stream ({rec['trace_rows']} samples), no bus log"
        return rec
    rec.update(source="bus_log" if bus_events is not None else "none", report=None, trace=None,
               switch_events=bus_events or [],
               note="ECU killed before it wrote anything: switches from the bus log" if bus_events is not None
               else "ECU killed, no stream and no bus log: nothing known about it")
    return rec
