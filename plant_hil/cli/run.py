"""`abs-hil run SCENARIO.toml [--bus ...] [--realtime|--lockstep] --out DIR`: ECU and vehicle on one CAN bus."""

from __future__ import annotations

import sys
from pathlib import Path

from ecu.cli_errors import UsageError
from plant_hil.cli.run_output import apply_text, check_out_dir
from plant_hil.data import locate
from plant_hil.data import names as packaged_names
from plant_hil.runs.options import BUS_LOG_FORMATS, DEFAULT_BUS_LOG_FORMATS, TRACE_FORMATS, parse_formats
from plant_hil.runs.runner import RunError, RunOptions
from plant_hil.runs.runner import run as run_bus


def default_bus() -> str:
    """python-can's configuration if set, else socketcan:vcan0 where the kernel has it, else a private
    unixdgram bus for the run (ecu.comms.unixbus)."""
    from ecu.comms.bus import resolve_bus_spec

    spec = resolve_bus_spec(None)
    if spec.interface == "remote":
        return "remote"
    if spec.interface == "unixdgram" and spec.source.startswith("default"):
        return "unixdgram"  # the runner gives the run its own bus directory
    return f"{spec.interface}:{spec.channel}" if spec.channel else spec.interface


def _default_bus_for(faults: Path | None) -> str:
    """The default bus, except that a fault file that stops the bus server needs the server's bus (remote)."""
    if faults is not None:
        import tomllib

        try:
            events = tomllib.loads(Path(faults).read_text()).get("events", [])
        except (OSError, ValueError):
            events = []  # the runner reports the bad file
        if any(isinstance(e, dict) and e.get("action") == "stop_bus_server" for e in events):
            return "remote"
    return default_bus()


def register(sub) -> None:
    p = sub.add_parser("run", help="two processes on one CAN bus: the ECU and the vehicle")
    p.add_argument("scenario", type=Path, nargs="?", default=Path("paper_4w"),
                   help="scenario TOML file or packaged scenario name (default paper_4w: the four-wheel car and the "
                        "four-channel ECU on the paper's road; 'paper' is the paper's quarter car, told its speed)")
    p.add_argument("--bus", default=None,
                   help="unixdgram (a private cross-process bus, default without kernel CAN) | socketcan:vcan0 | "
                        "virtual (in-process, lockstep) | remote (python-can-remote server started here) | "
                        "remote:ws://127.0.0.1:PORT/ | any python-can interface:channel (pcan:PCAN_USBBUS1, "
                        "kvaser:0, socketcan:can0); default from CAN_INTERFACE/CAN_CHANNEL or python-can's config")
    p.add_argument("--bitrate", type=int, default=None,
                   help="bit rate for a real adapter (passed to python-can as CAN_BITRATE to every node)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--realtime", dest="mode", action="store_const", const="realtime", help="wall-clock paced (default)")
    g.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep",
                   help="the vehicle waits for each command: deterministic, as fast as the bus allows")
    p.set_defaults(mode="realtime")
    p.add_argument("--controller", choices=("acs", "acm"), default="acm")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scenario>-<mode>)")
    p.add_argument("--rt", dest="rt", action="store_true", default=None,
                   help="default in real time: ECU and vehicle try SCHED_FIFO (80 / 70), both pinned to the last CPU, "
                        "mlockall, gc freeze and a CPU latency request; what is granted is reported (ecu_report.json, "
                        "vehicle_report.json), a refusal only costs jitter")
    p.add_argument("--no-rt", dest="rt", action="store_false",
                   help="SCHED_OTHER for both loops (what an unprivileged user gets anyway)")
    p.add_argument("--cpu-latency-us", type=int, default=0,
                   help="PM QoS CPU latency request held while the loops run, us: by ECU and vehicle with --rt in "
                        "real time, by the runner in lockstep (default 0, as cyclictest: idle CPUs poll instead of "
                        "halting, and spin); negative: leave the system's idle policy alone")
    p.add_argument("--sync", choices=("sensor", "free"), default=None,
                   help="real time, the ECU's schedule: sensor (default) = phase-locked to and released by the "
                        "WheelSpeed frame, with its own deadline; free = a free-running fixed-rate loop")
    p.add_argument("--loop", choices=("sleep", "precise"), default="sleep", help="real-time wait strategy")
    p.add_argument("--precise-margin-us", type=float, default=100.0)
    p.add_argument("--no-record", action="store_true", help="do not record the bus log")
    p.add_argument("--bus-log-format", default=",".join(DEFAULT_BUS_LOG_FORMATS), metavar="FMT[,FMT...]",
                   help=f"the bus log's formats, comma-separated, of {', '.join(BUS_LOG_FORMATS)} (default "
                        f"{','.join(DEFAULT_BUS_LOG_FORMATS)}): DIR/bus.<format> each, by python-can's writers; "
                        "mf4 is ASAM MDF4 (complete once the recorder has stopped, the text logs line by line)")
    p.add_argument("--trace-format", choices=TRACE_FORMATS, default="csv",
                   help="the run's trace: csv (DIR/trace.csv, default), mf4 (DIR/trace.mf4: ASAM MDF4, one named "
                        "channel with its unit per column) or both")
    p.add_argument("--dashboard", action="store_true", help="Rerun dashboard as its own bus participant (DIR/dashboard.rrd)")
    p.add_argument("--viewer", default=None, help="with --dashboard: serve (web viewer on 127.0.0.1) | spawn | URL")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--timeout-s", type=float, default=None, help="bound on the whole run (default from max_time_s)")
    p.add_argument("--faults", type=Path, default=None, metavar="FILE.toml",
                   help="fault file: injector node (babble, corrupted copies), path faults for the vehicle, "
                        "scheduled events (kill/restart the ECU, stop the bus server); or a packaged name: "
                        + ", ".join(packaged_names("faults")))
    p.add_argument("--sensor-faults", type=Path, default=None, metavar="FILE.toml",
                   help="four-wheel scenarios: [[sensor]] faults per wheel-speed sensor (fl fr rl rr) or the inertial "
                        "sensor, kind invalid | zero | frozen, from start_s to stop_s (plant_hil.faults.wheel_sensor)")
    p.set_defaults(func=run)


def run(args) -> int:
    from plant_hil.vehicle.scenario import resolve_scenario_path

    args.scenario = resolve_scenario_path(args.scenario)
    if args.faults is not None:
        args.faults = locate("faults", args.faults)
    bus = args.bus or _default_bus_for(args.faults)
    from ecu.comms.bus import parse_bus_spec

    try:
        parse_bus_spec(bus)  # an unknown interface or a bad remote URL: exit 2 before anything starts
    except ValueError as exc:
        raise UsageError(f"--bus {bus}: {exc}") from None
    if args.bitrate is not None:
        import os

        os.environ["CAN_BITRATE"] = str(args.bitrate)  # python-can's own variable: every node's can.Bus reads it
    try:
        bus_log_formats = parse_formats(args.bus_log_format, BUS_LOG_FORMATS, "--bus-log-format")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = args.out or Path("runs") / f"{args.scenario.stem}-{args.mode}"
    problem = check_out_dir(out)
    if problem:
        raise UsageError(problem)
    if not bus.startswith("virtual"):
        from ecu.comms.codec import check_contract

        check_contract()  # a bad $ABS_DBC: named here, before the nodes start (each would fail on it)
    opts = RunOptions(scenario_path=args.scenario, out=out, controller=args.controller, bus=bus, mode=args.mode,
                      record=not args.no_record, bus_log_formats=bus_log_formats, trace_format=args.trace_format,
                      rt=(args.mode == "realtime") if args.rt is None else args.rt, loop=args.loop, precise_margin_us=args.precise_margin_us,
                      figures=not args.no_figures, timeout_s=args.timeout_s,
                      dashboard=args.dashboard or args.viewer is not None, viewer=args.viewer,
                      faults=args.faults, cpu_latency_us=args.cpu_latency_us, sensor_faults=args.sensor_faults,
                      extra_ecu_args=["--sync", args.sync] if args.sync else [])
    try:
        s = run_bus(opts)
    except RunError as exc:
        print(f"abs-hil run: error: {exc}", file=sys.stderr)
        return 1
    if s.get("vehicle") == "four_wheel":
        print_four_wheel_summary(s, args.controller, bus, args.mode)
    else:
        print_quarter_car_summary(s, args.controller, bus, args.mode)
    st = s.get("stalls")
    if st:
        print(f"timing: ECU {st['ecu_rt'] or 'SCHED_OTHER'}, vehicle {st['vehicle_rt'] or 'SCHED_OTHER'}; vehicle stalls "
              f"{st['vehicle_stalls']} (longest {st['vehicle_longest_stall_periods']} periods, "
              f"{st['vehicle_held_command_periods']} periods on a held command), ECU skipped deadlines "
              f"{st['ecu_skipped_deadlines']}, ECU cycles without a sensor frame {st['ecu_cycles_without_sensor_frame']} while the vehicle "
              f"sent ({st['ecu_cycles_without_sensor_frame_total']} with the start-up and run-down)")
    for line in bus_drop_lines(s.get("bus_drops")):
        print(line)
    w = s.get("bus_wire")
    if w:  # a timed bus (?bitrate=): what was on the wire (per frame: summary.json bus_wire, abs-hil jitter)
        print(f"bus: {w['bitrate_bps'] / 1000:g} kbit/s ({'counted' if w['wire'] == 'count' else 'timed'}), "
              f"measured load {100 * (w['load'] or 0):.1f} % (DBC worst case {100 * w['dbc_worst_case_load']:.1f} "
              f"%), frames over the schedulability bound: {', '.join(w['over_rta_bound']) or 'none'} (bound for "
              f"{sum(r.get('rta_bound_ns') is not None for r in w['by_id'].values())} of {len(w['by_id'])})"
              + (f", refused {w['rejected']}" if w["rejected"] else ""))
    if "faults" in s:
        print_fault_summary(s["faults"])
    wrote = ["summary.json", *opts.trace_files(), "timing.json"] \
        + ([f"bus.{fmt}" for fmt in opts.bus_log_formats] if opts.record and not bus.startswith("virtual") else []) \
        + (["dashboard.rrd"] if opts.dashboard else []) + (["figures"] if opts.figures else [])
    print(f"-> {out}/ ({', '.join(wrote)})")
    return 0


def _speed(s: dict, mode: str) -> str:
    if mode == "lockstep" and s.get("loop_real_time_factor"):
        return (f"{s['loop_real_time_factor']:.2f}x real time in the loop ({s['real_time_factor']:.2f}x with process "
                f"start-up and stop)")
    if mode == "lockstep":
        return f"{s['real_time_factor']:.2f}x real time"
    return f"wall {s['wall_time_s']:.1f} s with process start-up"


def print_quarter_car_summary(s: dict, controller: str, bus: str, mode: str) -> None:
    stop = (f"stopped in {s['stop_time_s']:.3f} s / {s['stop_distance_m']:.2f} m" if s["stop_time_s"] is not None
            else "did not stop")
    if s.get("limit_stop_distance_m") is not None:  # the physical limit (plant_hil.vehicle.physical_limit)
        ratio = s.get("stop_distance_ratio_to_limit")
        stop += (f" = {ratio:.4f} x the physical limit {s['limit_stop_distance_m']:.2f} m" if ratio is not None
                 else f" (physical limit {s['limit_stop_distance_m']:.2f} m)")
    print(f"{s['scenario']} {controller.upper()} on {bus} ({mode}): IAE {s['iae']:.4f} over "
          f"{s['iae_window_s']}, {stop}, {len(s['switches'])} switches, fallback periods {s['fallback_periods']}, "
          + _speed(s, mode))


def print_four_wheel_summary(s: dict, controller: str, bus: str, mode: str) -> None:
    """A four-wheel run: the stop against the four-wheel limit, the error of the reference speed the ECU
    estimated (summary.json reference_speed_error_rms / _max), yaw and steering."""
    stop = (f"stopped in {s['stop_time_s']:.3f} s / {s['stop_distance_m']:.2f} m" if s["stop_time_s"] is not None
            else "did not stop")
    if s.get("physical_limit_stop_m") is not None and s.get("ratio_to_limit") is not None:
        stop += (f" = {s['ratio_to_limit']:.4f} x the four-wheel limit {s['physical_limit_stop_m']:.2f} m"
                 + apply_text(s))
    print(f"{s['scenario']} four-wheel {controller.upper()} on {bus} ({mode}): {stop}, fallback periods "
          f"{s['fallback_periods']}, {_speed(s, mode)}")
    rms, mx = s.get("reference_speed_error_rms"), s.get("reference_speed_error_max")
    print("reference speed (the ECU's estimate) while ABS regulates above 5 m/s: "
          + (f"error RMS {100 * rms:.2f} %, max {100 * mx:.2f} % over {s['reference_speed_error_periods']} periods"
             if rms is not None else "ABS never regulated above 5 m/s"))
    print(f"peak yaw rate {s['peak_yaw_rate_radps']:.4f} rad/s, max steering {s['max_steering_rad']:.4f} rad, "
          f"wheel lock {s['lock_time_s']:.3f} s, switches per wheel {s['switches_per_wheel']}, degraded mode max "
          f"{s['degraded_max']}")


def print_fault_summary(f: dict) -> None:
    """One line per event and per side's rejects (the details are in summary.json's "faults")."""
    print(f"faults from {f['file']}:")
    for ev in f.get("events") or []:
        sim = f"sim {ev['sim_s']:.3f} s" if ev.get("sim_s") is not None else "sim ?"
        print(f"  {ev['action']} planned at {ev['at_s']} s, fired at {ev['fired_s']:.3f} s ({sim})")
    for k in f.get("ecu_kills") or []:
        if k.get("fallback_after_last_command_s") is not None:
            print(f"  vehicle: conventional braking from {k['first_fallback_s']:.3f} s, "
                  f"{k['fallback_after_last_command_s'] * 1e3:.1f} ms after the last ECU command in force")
    if f.get("bus_stop"):
        for name, e in f["bus_stop"]["nodes"].items():
            print(f"  bus stop: {name} exit {e['exit_code']} after "
                  f"{e['exit_after_s'] if e['exit_after_s'] is None else round(e['exit_after_s'], 3)} s")
    for ev in f.get("not_fired") or []:
        print(f"  warning: {ev['action']} at {ev['at_s']} s never fired (the run ended first)")
    if f.get("injector_sent"):
        print(f"  injector sent {f['injector_sent']}")
    print(f"  ECU rejected {f.get('ecu_rejected_by_cause')}; vehicle rejected {f.get('vehicle_rejected_by_cause')}")


def bus_drop_lines(drops: dict | None) -> list[str]:
    """One line per sender that did not deliver every frame to every receiver (nothing when all got all)."""
    lines = []
    for sender, d in (drops or {}).items():
        if not d.get("tx_dropped"):
            continue
        per = ", ".join(f"{n} to {peer}" + (" (stopped reading: dropped from the run)" if peer in d["stalled"] else "")
                        for peer, n in sorted(d["tx_dropped_by_peer"].items()))
        lines.append(f"bus: {sender} could not deliver {d['tx_dropped']} of {d['tx_frames']} frames: {per}")
    return lines
