"""`abs-hil soak --minutes N`: a bounded real-time soak with faults injected at a steady rate.

One fault injector and one ECU live for the whole soak, on the default bus (``--bus``: a private unixdgram
bus here; ``--bus remote`` adds a python-can-remote server, whose RSS is reported too); vehicles are started
one after another (a panic stop each, ~7 s on the paper road), so the ECU also goes through FAILSAFE between
stops and recovers at the next one. Printed (and written to DIR/soak_report.json): RSS of the long-lived
processes at start and end, frames sent / received / rejected by cause on both sides, and the drift of every
counter that should balance (frames sent vs frames the ECU saw plus the drops its bus counted, ECU loop cycles
vs wall clock, fail-safe entries vs stops).

Bounded: the soak ends after N minutes (the stop in progress is completed, at most one vehicle timeout
later); every child is stopped in a ``finally``.  Exit codes: 0 done and every count balanced, 1 a process
failed or a count did not balance, 2 bad arguments or files.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path

from ecu.typed_config import ConfigError
from plant_hil.faults.config import load_fault_plan
from plant_hil.nodes.bus_server import BusServer
from plant_hil.nodes.vehicle_files import REPORT, VEHICLE_DIR, process_file
from plant_hil.runs.processes import ProcessSet, RunError, tail
from plant_hil.vehicle.scenario import load_scenario

DEFAULT_FAULTS = Path("soak")  # the packaged fault file plant_hil/data/faults/soak.toml
MAX_MINUTES = 24 * 60.0


def register(sub) -> None:
    p = sub.add_parser("soak", help="bounded real-time soak: ECU + fault injector + one vehicle stop after another")
    p.add_argument("--minutes", type=float, default=10.0, help="soak length (default 10)")
    p.add_argument("--scenario", type=Path, default=Path("paper"))
    p.add_argument("--faults", type=Path, default=DEFAULT_FAULTS, help="fault file or packaged name (default soak)")
    p.add_argument("--controller", choices=("acs", "acm"), default="acm")
    p.add_argument("--out", type=Path, default=Path("runs/soak"))
    p.add_argument("--rt", action="store_true", help="ECU: try SCHED_FIFO, affinity, mlockall, gc freeze")
    p.add_argument("--record", action="store_true", help="also record the bus log (large: ~1.5k frames/s)")
    p.add_argument("--bus", default=None,
                   help="unixdgram (default without vcan0: the soak's own bus) | remote (a python-can-remote server "
                        "started here, its RSS reported) | socketcan:vcan0 | any python-can interface:channel")
    p.set_defaults(func=run)


def rss_kib(pid: int) -> dict[str, int | None]:
    """VmRSS and VmHWM (peak) of ``pid`` in KiB, and VmRSS split into anonymous memory (heap: a leak shows here)
    and file pages (RssFile + RssShmem: e.g. the ECU's memory-mapped trace stream, data bounded by the run's
    length), from /proc (None if the process is gone)."""
    out: dict[str, int | None] = {"rss_kib": None, "hwm_kib": None, "anon_kib": None, "file_kib": None}
    keys = {"VmRSS:": "rss_kib", "VmHWM:": "hwm_kib", "RssAnon:": "anon_kib"}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key = keys.get(line.split(":", 1)[0] + ":")
            if key is not None:
                out[key] = int(line.split()[1])
            elif line.startswith(("RssFile:", "RssShmem:")):
                out["file_kib"] = (out["file_kib"] or 0) + int(line.split()[1])
    except (OSError, ValueError):
        pass
    return out


def _resolve(path: Path, kind: str = "scenario") -> Path:
    """An existing path, else the packaged file of that name (plant_hil/data)."""
    from plant_hil import data

    return data.locate(kind, path)


def _add(into: dict, counts: dict) -> None:
    for k, v in counts.items():
        into[k] = into.get(k, 0) + v


def run(args) -> int:
    if not (math.isfinite(args.minutes) and 0 < args.minutes <= MAX_MINUTES):
        print(f"abs-hil soak: error: --minutes: expected a number in (0, {MAX_MINUTES:g}], got {args.minutes}",
              file=sys.stderr)
        return 2
    scenario_path, faults_path = _resolve(args.scenario), _resolve(args.faults, "faults")
    scenario = load_scenario(scenario_path)  # ConfigError -> exit 2 in cli.main
    plan = load_fault_plan(faults_path)
    if plan.events:
        raise ConfigError(str(faults_path), "events", "no scheduled events in a soak fault file (use abs-hil run)")
    if plan.path_tables:
        raise ConfigError(str(faults_path), plan.path_tables[0][0], "no path faults in a soak fault file yet")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    soak_s = args.minutes * 60.0
    vehicle_timeout_s = 30.0 + 3.0 * scenario.run.max_time_s
    node_duration_s = soak_s + vehicle_timeout_s + 120.0
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    from ecu.comms.bus import listener_spec, private_run_spec, release_run_spec
    from plant_hil.cli.run import default_bus

    bus = getattr(args, "bus", None) or default_bus()
    if bus.startswith("virtual"):
        print("abs-hil soak: error: --bus virtual is in-process only; a soak runs separate processes",
              file=sys.stderr)
        return 2
    procs = ProcessSet(out)
    server = None
    if bus == "remote":
        server = BusServer(log_path=out / "bus_server.log").start()
        spec = f"remote:{server.url}"
    else:
        spec = private_run_spec(bus)  # "unixdgram": the soak's own bus directory, removed at the end
    failures: list[str] = []
    stops: list[dict] = []
    vehicle_frames: dict[str, int] = {}
    vehicle_rejects: dict[str, int] = {}
    fallback_periods = caught_up = 0
    rss: dict[str, dict] = {}
    t0 = time.monotonic()
    try:
        if args.record:
            procs.start("recorder", ["-m", "plant_hil.nodes.bus_recorder", "--bus", listener_spec(spec), "--out", str(out),
                                     "--duration-s", str(node_duration_s)])
        inj = None
        if plan.injects:
            inj = procs.start("injector", ["-m", "plant_hil.faults.injector", "--bus", spec, "--faults",
                                           str(faults_path), "--out", str(out / "injector"),
                                           "--duration-s", str(node_duration_s)])
        ecu_args = ["-m", "ecu", "--bus", spec, "--mode", "realtime", "--controller", args.controller,
                    "--config", str(scenario_path), "--out", str(out / "ecu"), "--duration-s", str(node_duration_s)]
        ecu = procs.start("ecu", ecu_args + (["--rt"] if args.rt else []))
        long_lived = {"ecu": ecu.proc.pid}
        if server is not None:
            long_lived["bus_server"] = server.pid
        if inj is not None:
            long_lived["injector"] = inj.proc.pid
        say(f"soak: {args.minutes:g} min on {server.url if server is not None else spec}: ECU pid {ecu.proc.pid}, "
            f"faults {faults_path} "
            f"({len(plan.corrupt)} corrupt, {len(plan.babble)} babble tables), scenario {scenario.name}")
        t_start = time.monotonic()
        deadline = t_start + soak_s
        next_progress = t_start + 60.0
        i = 0
        while time.monotonic() < deadline:
            pdir = out / VEHICLE_DIR
            vehicle = procs.start(f"vehicle_{i:03d}", ["-m", "plant_hil", str(scenario_path), "--bus", spec, "--mode",
                                                   "realtime", "--out", str(pdir)])
            vdl = time.monotonic() + vehicle_timeout_s
            while vehicle.proc.poll() is None:
                if time.monotonic() > vdl:
                    raise RunError(f"vehicle {i} did not finish within {vehicle_timeout_s:.0f} s")
                for c in procs.children:
                    if c.name in ("ecu", "injector", "recorder") and c.proc.poll() is not None:
                        raise RunError(f"{c.name} exited with {c.proc.returncode} mid-soak: {tail(c.stderr_path)}")
                if i == 0 and "start" not in rss and time.monotonic() - t_start > 3.0:
                    rss["start"] = {n: rss_kib(p) for n, p in long_lived.items()}
                time.sleep(0.05)
            procs.children.remove(vehicle)
            if vehicle.proc.returncode != 0:
                failures.append(f"vehicle {i} exited with {vehicle.proc.returncode}: {tail(vehicle.stderr_path)}")
                break
            rep = json.loads(process_file(pdir, REPORT).read_text())
            fr = rep["frames"]
            _add(vehicle_frames, {k: v for k, v in fr.items() if isinstance(v, int)})
            _add(vehicle_rejects, fr.get("command_rejected_by_cause", {}))
            fallback_periods += rep["fallback_periods"]
            caught_up += rep.get("caught_up_periods", 0)
            v = rep["vehicle"]
            stops.append({"i": i, "stop_time_s": v["stop_time_s"], "stop_distance_m": v["stop_distance_m"],
                          "fallback_periods": rep["fallback_periods"]})
            vehicle.stderr_path.unlink(missing_ok=True)
            i += 1
            if time.monotonic() >= next_progress:
                next_progress += 60.0
                now = {n: rss_kib(p)["rss_kib"] for n, p in long_lived.items()}
                say(f"soak: {(time.monotonic() - t_start) / 60:.1f} min, {i} stops, RSS KiB {now}")
        rss.setdefault("start", {n: rss_kib(p) for n, p in long_lived.items()})
        rss["end"] = {n: rss_kib(p) for n, p in long_lived.items()}
        soak_wall_s = time.monotonic() - t_start
        time.sleep(0.5)  # let the last frames reach the ECU before its counters are written
        for name in ("injector", "ecu", "recorder"):
            for c in [c for c in procs.children if c.name == name]:
                code = procs.stop(c, 120.0)  # the ECU writes a ~10-minute trace on stop
                if code not in (0, -signal.SIGTERM):
                    failures.append(f"{name} exited with {code}: {tail(c.stderr_path)}")
    except RunError as exc:
        failures.append(str(exc))
        soak_wall_s = time.monotonic() - t0
    finally:
        procs.stop_all()
        if server is not None:
            server.stop()
        release_run_spec(spec)
    args.bus = spec
    report = _report(out, args, plan, stops, vehicle_frames, vehicle_rejects, fallback_periods, caught_up, rss,
                     soak_wall_s, failures)
    (out / "soak_report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(format_report(report))
    return 0 if not report["failures"] and report["balanced"] else 1


def _report(out: Path, args, plan, stops, vehicle_frames, vehicle_rejects, fallback_periods, caught_up, rss, wall_s,
            failures) -> dict:
    ecu_path, inj_path = out / "ecu" / "ecu_report.json", out / "injector" / "injector_report.json"
    ecu = json.loads(ecu_path.read_text()) if ecu_path.exists() else {}
    inj = json.loads(inj_path.read_text()) if inj_path.exists() else {"sent": [], "sent_total": 0}
    ec = ecu.get("counters", {})
    loop = ecu.get("loop") or {}
    # Frames on the WheelSpeed ID that reached the ECU's filter: the vehicles' and the injector's copies.
    to_ecu_injected = sum(s["sent"] for s in inj["sent"] if s.get("frame") == "WheelSpeed")
    to_vehicle_injected = sum(s["sent"] for s in inj["sent"] if s.get("frame") == "BrakeCmd")
    ws_sent = vehicle_frames.get("wheel_speed_sent", 0)
    ecu_seen = ec.get("accepted_frames", 0) + ec.get("rejected_frames", 0)
    expected_by_cause = {}
    for s in inj["sent"]:
        if s.get("frame") != "WheelSpeed":
            continue
        cause = {"bad_crc": "BAD_CRC", "wrong_dlc": "BAD_DLC", "bit_flip": "BAD_CRC"}.get(s["kind"])
        if cause:
            expected_by_cause[cause] = expected_by_cause.get(cause, 0) + s["sent"]
    period_s = 1e-3
    expected_cycles = int(loop.get("cycles", 0) + loop.get("skipped_cycles", 0))
    bus_st = ecu.get("bus_stats") or {}
    # Frames the bus itself dropped before the ECU read them (unixdgram: the receive queue was full), counted by
    # sequence gaps over every sender and frame (an upper bound for the WheelSpeed frames among them); the
    # remote bus never drops (unbounded until this server's per-client bound, whose drops its log reports).
    ecu_bus_dropped = int(bus_st.get("rx_dropped", 0) or 0)
    drift = {
        "wheel_speed_frames_unaccounted": (ws_sent + to_ecu_injected) - ecu_seen,
        "ecu_bus_dropped": ecu_bus_dropped,
        "ecu_bus": {k: bus_st.get(k) for k in ("rx_frames", "rx_dropped", "tx_frames", "tx_dropped", "peers_removed")}
        if bus_st else None,
        "ecu_rejects_minus_injected_by_cause": {c: ec.get("rejected_by_cause", {}).get(c, 0) - n
                                                for c, n in expected_by_cause.items()},
        "ecu_cycles_vs_wall": {"cycles": ec.get("cycles"), "deadlines": expected_cycles,
                               "skipped_deadlines": loop.get("skipped_cycles"), "overruns": ec.get("overruns"),
                               "wall_s": ecu.get("wall_s"),
                               "cycles_minus_wall_over_period": (ec.get("cycles", 0) - round(ecu.get("wall_s", 0) / period_s))
                               if ecu else None},
        "failsafe_entered_minus_stops": ec.get("failsafe_entered", 0) - len(stops),
        "failsafe_recovered_minus_stops_after_first": ec.get("failsafe_recovered", 0) - max(len(stops) - 1, 0),
        "alive_counter": ec.get("counter_tracker", {}),
    }
    # Balanced: nothing lost between the nodes but what the bus counted as dropped, every CRC/DLC fault rejected
    # (random babble passes the CRC 1 time in 256, so BAD_CRC may fall short by that much), and every fail-safe
    # entry but the last (after the last stop) recovered. Entries beyond one per gap between stops are sensor
    # gaps > sensor_timeout_cycles from machine stalls: reported, not a failure.
    babble_ws = sum(s["sent"] for s in inj["sent"] if s["kind"] == "babble" and s.get("frame") == "WheelSpeed")
    bal = (0 <= drift["wheel_speed_frames_unaccounted"] <= ecu_bus_dropped
           and -ecu_bus_dropped <= drift["ecu_rejects_minus_injected_by_cause"].get("BAD_DLC", 0) <= 0
           and (-babble_ws - ecu_bus_dropped <= drift["ecu_rejects_minus_injected_by_cause"].get("BAD_CRC", 0)
                <= babble_ws)
           and ec.get("failsafe_entered", 0) - ec.get("failsafe_recovered", 0) in (0, 1)) if ecu else False
    dist = [s["stop_distance_m"] for s in stops if s["stop_distance_m"] is not None]
    return {"minutes": args.minutes, "wall_s": wall_s, "faults": plan.source, "scenario": str(args.scenario),
            "bus": getattr(args, "bus", None),
            "stops": len(stops), "stop_distance_m": [min(dist), max(dist)] if dist else None,
            "not_stopped": sum(1 for s in stops if s["stop_distance_m"] is None),
            "rss": rss,
            "frames": {"vehicle": vehicle_frames, "vehicle_cmd_rejected_by_cause": vehicle_rejects,
                       "vehicle_fallback_periods": fallback_periods, "vehicle_caught_up_periods": caught_up,
                       "injector_sent": {s["table"] + " " + s["kind"] + (f" {s['frame']}" if s.get("frame") else ""):
                                         s["sent"] for s in inj["sent"]},
                       "injector_sent_to_ecu": to_ecu_injected, "injector_sent_to_vehicle": to_vehicle_injected,
                       "ecu": {k: ec.get(k) for k in ("cycles", "samples_used", "accepted_frames", "rejected_frames",
                                                      "rejected_by_cause", "dropped_in_burst", "failsafe_entered",
                                                      "failsafe_recovered", "overruns")}},
            "drift": drift, "balanced": bal, "failures": failures}


def format_report(r: dict) -> str:
    lines = [f"soak: {r['minutes']:g} min ({r['wall_s']:.0f} s wall) on {r.get('bus')}, {r['stops']} stops "
             f"(distance {r['stop_distance_m']} m, {r['not_stopped']} not stopped), faults {r['faults']}"]
    s, e = r["rss"].get("start", {}), r["rss"].get("end", {})
    for name in e:
        a, b = s.get(name, {}).get("rss_kib"), e[name].get("rss_kib")
        delta = f"{b - a:+d}" if a is not None and b is not None else "?"
        split = ""
        if e[name].get("anon_kib") is not None and s.get(name, {}).get("anon_kib") is not None:
            split = (f"; anonymous {e[name]['anon_kib'] - s[name]['anon_kib']:+d} KiB, file pages "
                     f"{e[name]['file_kib'] - s[name]['file_kib']:+d} KiB")
        lines.append(f"  RSS {name:<11} start {a} KiB, end {b} KiB ({delta} KiB{split}), peak "
                     f"{e[name].get('hwm_kib')} KiB")
    f = r["frames"]
    lines.append(f"  vehicle: WheelSpeed sent {f['vehicle'].get('wheel_speed_sent')}, BrakeCmd accepted "
                 f"{f['vehicle'].get('command_rx_accepted')}, rejected {f['vehicle'].get('command_rx_rejected')} "
                 f"{f['vehicle_cmd_rejected_by_cause']}, fallback periods {f['vehicle_fallback_periods']}, "
                 f"caught-up periods {f['vehicle_caught_up_periods']}")
    lines.append(f"  injector: {f['injector_sent_to_ecu']} frames to the ECU, {f['injector_sent_to_vehicle']} to the "
                 f"vehicle; by table {f['injector_sent']}")
    ec = f["ecu"]
    lines.append(f"  ECU: cycles {ec['cycles']}, samples used {ec['samples_used']}, accepted {ec['accepted_frames']}, "
                 f"rejected {ec['rejected_frames']} {ec['rejected_by_cause']}, fail-safe entered "
                 f"{ec['failsafe_entered']} / recovered {ec['failsafe_recovered']}, overruns {ec['overruns']}, "
                 f"burst-dropped {ec['dropped_in_burst']}")
    d = r["drift"]
    lines.append(f"  drift: WheelSpeed frames unaccounted {d['wheel_speed_frames_unaccounted']} (bus-counted drops "
                 f"at the ECU {d.get('ecu_bus_dropped', 0)}, all frames); ECU rejects - "
                 f"injected by cause {d['ecu_rejects_minus_injected_by_cause']}; fail-safe entries - stops "
                 f"{d['failsafe_entered_minus_stops']}; recoveries - (stops - 1) "
                 f"{d['failsafe_recovered_minus_stops_after_first']}")
    lines.append(f"  ECU loop: {d['ecu_cycles_vs_wall']}; alive counter {d['alive_counter']}")
    lines.append("  balanced" if r["balanced"] else "  NOT balanced")
    for msg in r["failures"]:
        lines.append(f"  failure: {msg}")
    return "\n".join(lines)

