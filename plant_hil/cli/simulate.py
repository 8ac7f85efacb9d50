"""`abs-hil simulate SCENARIO.toml --controller acs|acm --out DIR`: offline run, no bus."""

from __future__ import annotations

import sys
from pathlib import Path

from plant_hil.cli.run_output import check_out_dir, stop_text
from plant_hil.runs.offline import CONTROLLERS, simulate
from plant_hil.runs.options import TRACE_FORMATS
from plant_hil.runs.results import write_summary, write_traces
from plant_hil.vehicle.scenario import load_scenario


def register(sub) -> None:
    p = sub.add_parser("simulate", help="offline run of one controller on a scenario (no bus)")
    p.add_argument("scenario", type=Path, help="scenario TOML file or packaged scenario name (paper, dry, ...)")
    p.add_argument("--controller", choices=CONTROLLERS, default="acm", help="acs: single model; acm: multiple models")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scenario>-<controller>)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--trace-format", choices=TRACE_FORMATS, default="csv",
                   help="csv (DIR/trace.csv, default), mf4 (DIR/trace.mf4: named channels with units) or both")
    p.set_defaults(func=run)


def _comment(args) -> str:
    return f"abs-hil simulate {args.scenario} --controller {args.controller}: offline run, one row per control period"


def write_run(out: Path, result, figures: bool = True, trace_format: str = "csv", comment: str = "") -> None:
    """summary.json, trace.csv (and/or trace.mf4: ``trace_format``, ``comment`` its source) and the figures of
    one run into ``out``."""
    write_summary(out, result.summary)
    write_traces(out, result.trace, trace_format, comment)
    if figures:
        from plant_hil.runs.figures import run_figures  # matplotlib: ~0.3 s to import, only here

        run_figures(out, result.trace, result.summary)


def run_four_wheel(args) -> int:
    """A four-wheel scenario: the four-channel ECU with ``args.controller`` on every wheel."""
    from plant_hil.runs.offline4w import simulate_4w
    from plant_hil.vehicle.scenario4w import load_scenario4w

    scenario = load_scenario4w(args.scenario)
    out = args.out or Path("runs") / f"{scenario.name}-{args.controller}"
    problem = check_out_dir(out)
    if problem:
        print(f"abs-hil simulate: error: {problem}", file=sys.stderr)
        return 2
    result = simulate_4w(scenario, args.controller)
    write_summary(out, result.summary)
    write_traces(out, result.trace, args.trace_format, _comment(args))  # `abs-hil view DIR` shows it
    s = result.summary

    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{100 * x:.2f} %"

    rtf = f", {s['real_time_factor']:.0f}x real time" if s["real_time_factor"] is not None else ""
    print(f"{scenario.name} four-wheel {args.controller.upper()}: {stop_text(s)}; reference speed error RMS "
          f"{pct(s['reference_speed_error_rms'])}, max {pct(s['reference_speed_error_max'])}; wheel lock "
          f"{s['lock_time_s']:.3f} s; peak yaw rate {s['peak_yaw_rate_radps']:.4f} rad/s{rtf} -> {out}")
    return 0


def run(args) -> int:
    from plant_hil.vehicle.scenario4w import is_four_wheel_file

    if is_four_wheel_file(args.scenario):
        return run_four_wheel(args)
    scenario = load_scenario(args.scenario)
    out = args.out or Path("runs") / f"{scenario.name}-{args.controller}"
    problem = check_out_dir(out)
    if problem:
        print(f"abs-hil simulate: error: {problem}", file=sys.stderr)
        return 2
    result = simulate(scenario, args.controller)
    write_run(out, result, figures=not args.no_figures, trace_format=args.trace_format, comment=_comment(args))
    s = result.summary
    rtf = f"{s['real_time_factor']:.0f}x real time" if s["real_time_factor"] is not None else ""
    print(f"{scenario.name} {args.controller.upper()}: IAE {s['iae']:.4f} over {s['iae_window_s']}, {stop_text(s)}, "
          f"{len(s['switches'])} switches, {rtf} -> {out}", file=sys.stdout)
    return 0
