"""`abs-hil replay LOG --config SCENARIO.toml [--lockstep|--realtime]`: a recorded log's sensor stream into the
ECU of its kind, its answers against the recorded ones (plant_hil.testing.replay): the quarter car's WheelSpeed
and BrakeCmd, or the four-wheel vehicle's WheelSpeedFront / Rear / Inertial and BrakePressureCmd.

Exit codes: 0 answers within the tolerances, 1 differences (listed frame by frame), 2 bad input.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from plant_hil.testing.replay import ReplayError, Tolerances, replay, write_report
from plant_hil.testing.replay_log import FOUR_WHEEL, read_log


def register(sub) -> None:
    p = sub.add_parser("replay", help="replay a log's sensor frames into the ECU, compare its commands with the log's")
    p.add_argument("log", type=Path, help="bus log python-can reads (.log candump as `abs-hil run` writes, .asc, .blf)")
    p.add_argument("--config", type=Path, default=None,
                   help="scenario / calibration TOML of the ECU build under test (default: the scenario named in the "
                        "log folder's summary.json, else paper or paper_4w, after the log's frames)")
    p.add_argument("--ecu-override", type=Path, default=None,
                   help="TOML with [controller] / [safety] (four wheels: also [abs]) values laid over the calibration "
                        "(a changed ECU build)")
    p.add_argument("--controller", choices=("acs", "acm"), default=None,
                   help="default: the controller in the log folder's summary.json, else acm")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep",
                   help="frame by frame, each answer awaited (default; deterministic)")
    g.add_argument("--realtime", dest="mode", action="store_const", const="realtime", help="at the log's own timing")
    p.add_argument("--bus", default=None, help="bus for the replay (default: the rig's default; virtual = in-process)")
    p.add_argument("--torque-tol-nm", type=float, default=0.0,
                   help="quarter car: allowed |recorded - replayed| BrakeTorqueCmd_Nm (default 0: exact); other "
                        "signals exact")
    p.add_argument("--pressure-tol-bar", type=float, default=0.0,
                   help="four wheels: allowed |recorded - replayed| of each PressureCmd*_bar (default 0: exact)")
    p.add_argument("--report", type=Path, default=None, help="write the comparison as JSON here")
    p.add_argument("--show", type=int, default=20, help="differences printed at most")
    p.set_defaults(func=run, mode="lockstep")


def _from_summary(log: Path) -> dict:
    f = log.parent / "summary.json"
    try:
        return json.loads(f.read_text()) if f.exists() else {}
    except (OSError, ValueError):
        return {}


def run(args) -> int:
    from plant_hil import data

    summary = _from_summary(args.log)
    config = args.config
    if config is not None:
        config = data.scenario_path(config)  # a file or a packaged name; else bad input naming it (exit 2)
    if config is None:
        name = summary.get("scenario")
        # the recorded run's scenario: ./scenarios/NAME.toml if the user keeps one there, else the packaged one
        config = data.locate("scenario", Path("scenarios") / f"{name}.toml") if name else None
        if config is not None and not config.is_file():
            config = None
        # else None: the packaged paper / paper_4w, after the log's kind
    controller = args.controller or summary.get("controller", "acm")
    overrides = None
    if args.ecu_override is not None:
        from ecu.typed_config import load_toml

        overrides = load_toml(args.ecu_override)
    for opt, v in (("--torque-tol-nm", args.torque_tol_nm), ("--pressure-tol-bar", args.pressure_tol_bar)):
        if v < 0:
            print(f"abs-hil replay: error: {opt}: expected >= 0, got {v}", file=sys.stderr)
            return 2
    try:
        log = read_log(args.log, by_echo=(args.mode == "realtime"))
        tol = Tolerances.exact(log.kind, args.pressure_tol_bar if log.kind is FOUR_WHEEL else args.torque_tol_nm)
        result = replay(log, config=config, mode=args.mode, bus=args.bus, controller=controller,
                        ecu_overrides=overrides, tolerances=tol)
    except ReplayError as exc:
        print(f"abs-hil replay: error: {exc}", file=sys.stderr)
        return 2
    print(result.summary(args.show))
    if result.inconclusive:  # real time: the differences follow from the host's timing, not (shown to be) the ECU's
        print(result.inconclusive)
    print(f"(ECU: {controller.upper()}, calibration {config or log.kind.default_config}"
          f"{' + ' + str(args.ecu_override) if args.ecu_override else ''}; {result.wall_s:.1f} s wall)")
    if args.report is not None:
        write_report(result, args.report)
    return 0 if result.ok else 1
