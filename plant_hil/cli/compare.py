"""`abs-hil compare SCENARIO.toml`: ACS and ACM on the same scenario, printed as the paper's Table 1."""

from __future__ import annotations

import sys
from pathlib import Path

from plant_hil.cli.run_output import check_out_dir, dist_text, stop_text
from plant_hil.cli.simulate import write_run
from plant_hil.runs.offline import simulate
from plant_hil.runs.results import write_summary
from plant_hil.vehicle.scenario import load_scenario


def register(sub) -> None:
    p = sub.add_parser("compare", help="ACS vs ACM on one scenario: Table 1 (IAE_ACS, IAE_ACM, PI)")
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<scenario>-compare)")
    p.add_argument("--acs-sweep", default="acs_gamma",
                   help="sweep spec whose controller.gamma axis gives ACS's own best gain (default: the shipped "
                        "acs_gamma); 'none' compares at the same gains only")
    p.set_defaults(func=run)


def performance_index(iae_acs: float, iae_acm: float) -> float:
    """PI = (IAE_ACS - IAE_ACM) / IAE_ACS * 100 % (Table 1)."""
    return (iae_acs - iae_acm) / iae_acs * 100.0


def table1(scenario_name: str, window: list[float], iae_acs: float, iae_acm: float) -> str:
    pi = performance_index(iae_acs, iae_acm)
    lines = [f"Table 1 ({scenario_name}): performance comparison between ACS and ACM",
             f"{'Interval':<22}{'IAE_ACS':>10}{'IAE_ACM':>10}{'PI (%)':>10}",
             f"{'t in [{:g}, {:g}]'.format(*window):<22}{iae_acs:>10.4f}{iae_acm:>10.4f}{pi:>10.2f}"]
    return "\n".join(lines)


def four_wheel_table(name: str, summaries: dict[str, dict]) -> str:
    """ACS vs ACM on a four-wheel scenario: the stop against the four-wheel limit, the error of the reference
    speed the ECU estimated while ABS regulated above 5 m/s, yaw and steering."""

    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{100 * x:.2f}"

    lines = [f"{name} (four-wheel): ACS vs ACM per wheel, the reference speed estimated by the ECU",
             f"{'':<6}{'stop m':>9}{'x limit':>9}{'x apply':>9}{'ref err RMS %':>15}{'max %':>8}{'yaw rad/s':>11}"
             f"{'steer rad':>11}{'lock s':>8}"]
    for kind, s in summaries.items():
        ratio, applied = s.get("ratio_to_limit"), s.get("ratio_to_apply_limit")
        lines.append(f"{kind.upper():<6}{dist_text(s['stop_distance_m']):>9}"
                     f"{'n/a' if ratio is None else f'{ratio:.4f}':>9}"
                     f"{'n/a' if applied is None else f'{applied:.4f}':>9}{pct(s['reference_speed_error_rms']):>15}"
                     f"{pct(s['reference_speed_error_max']):>8}{s['peak_yaw_rate_radps']:>11.4f}"
                     f"{s['max_steering_rad']:>11.4f}{s['lock_time_s']:>8.3f}")
    return "\n".join(lines)


#: ECE R13-H Annex 6: epsilon at least 0.75; on split mu the steering correction within 120 deg in the first 2 s
#: and 240 deg in all (at the steering wheel)
R13H_EPSILON_MIN = 0.75
R13H_STEERING_2S_MAX_DEG = 120.0
R13H_STEERING_MAX_DEG = 240.0


def r13h_text(r13h: dict) -> str:
    """The ECE R13-H figures of one four-wheel scenario: epsilon on a homogeneous road, the three front-axle
    strategies on split mu."""
    if "epsilon" in r13h:
        e = r13h
        ok = "meets" if e["epsilon"] >= R13H_EPSILON_MIN else "FAILS"
        return (f"ECE R13-H adhesion utilisation (ACM): epsilon = z_AL / k_M = {e['z_AL']:.4f} / {e['k_M']:.4f} = "
                f"{e['epsilon']:.4f} ({ok} the regulation's {R13H_EPSILON_MIN:g}; k_f {e['k_f']:.4f}, "
                f"k_r {e['k_r']:.4f})")
    lines = ["ECE R13-H split mu (ACM), the same driver; front axle:",
             f"{'':<12}{'stop m':>9}{'x limit':>9}{'yaw rad/s':>11}{'steer deg':>11}{'in 2 s':>8}{'lock s':>8}"]
    for strat, c in r13h["cases"].items():
        lines.append(f"{strat:<12}{dist_text(c['stop_distance_m']):>9}"
                     f"{'n/a' if c['ratio_to_limit'] is None else format(c['ratio_to_limit'], '.4f'):>9}"
                     f"{c['peak_yaw_rate_above_2mps_radps']:>11.4f}{c['max_steering_wheel_deg']:>11.1f}"
                     f"{c['max_steering_wheel_2s_deg']:>8.1f}{c['lock_time_s']:>8.3f}")

    def ratio(key: str) -> str:
        return "n/a" if r13h[key] is None else f"{r13h[key]:.2f}x"

    d = r13h["cases"]["yaw_delay"]
    within = (d["max_steering_wheel_2s_deg"] <= R13H_STEERING_2S_MAX_DEG
              and d["max_steering_wheel_deg"] <= R13H_STEERING_MAX_DEG)
    lines.append(f"  yaw-moment delay against individual control: peak yaw (above 2 m/s) "
                 f"{ratio('yaw_ratio_to_individual')}, steering {ratio('steering_ratio_to_individual')}, stop "
                 f"{ratio('stop_ratio_to_individual')}; shorter than select-low: "
                 f"{'yes' if r13h['shorter_than_select_low'] else 'NO'}")
    lines.append(f"  steering correction {d['max_steering_wheel_2s_deg']:.1f} deg in the first 2 s, "
                 f"{d['max_steering_wheel_deg']:.1f} deg in all: {'within' if within else 'OUTSIDE'} the "
                 f"regulation's {R13H_STEERING_2S_MAX_DEG:g} / {R13H_STEERING_MAX_DEG:g} deg")
    return "\n".join(lines)


def r13h_report(scenario) -> dict | None:
    """ECE R13-H Annex 6 figures where the road is one of its tests: epsilon on a homogeneous road, the strategy
    comparison on a split road (each side one surface, the sides different); None on other roads."""
    from plant_hil.runs.report4w import adhesion_utilisation, split_mu_comparison

    road = scenario.road
    if road.homogeneous:
        return adhesion_utilisation(scenario, "acm")
    if len(road.left.segments) == 1 and len(road.right.segments) == 1 and road.left != road.right:
        return split_mu_comparison(scenario, "acm")
    return None


def run_four_wheel(args) -> int:
    """`abs-hil compare` of a four-wheel scenario (offline, both controllers on every wheel)."""
    from plant_hil.runs.offline4w import simulate_4w
    from plant_hil.runs.results import write_trace
    from plant_hil.vehicle.scenario4w import load_scenario4w

    scenario = load_scenario4w(args.scenario)
    out = args.out or Path("runs") / f"{scenario.name}-compare"
    problem = check_out_dir(out)
    if problem:
        print(f"abs-hil compare: error: {problem}", file=sys.stderr)
        return 2
    summaries = {}
    for kind in ("acs", "acm"):
        res = simulate_4w(scenario, kind)
        write_summary(out / kind, res.summary)
        write_trace(out / kind, res.trace)
        summaries[kind] = res.summary
    r13h = r13h_report(scenario) if all(s["stop_distance_m"] is not None for s in summaries.values()) else None
    write_summary(out, {"scenario": scenario.name, "vehicle": "four_wheel", "r13h": r13h,
                        **{f"{key}": {k: s.get(key) for k, s in summaries.items()} for key in
                           ("stop_distance_m", "stop_time_s", "ratio_to_limit", "ratio_to_apply_limit",
                            "reference_speed_error_rms",
                            "reference_speed_error_max", "peak_yaw_rate_radps", "max_steering_rad", "lock_time_s")},
                        "physical_limit_stop_m": summaries["acm"].get("physical_limit_stop_m"),
                        "apply_limit_stop_m": summaries["acm"].get("apply_limit_stop_m")},
                  name="compare4w.json")
    print(four_wheel_table(scenario.name, summaries))
    for kind, s in summaries.items():
        print(f"  {kind.upper()}: {stop_text(s)}")
    if r13h is not None:
        print(r13h_text(r13h))
    print(f"-> {out}/ (compare4w.json, acs/, acm/)")
    if any(s["stop_distance_m"] is None for s in summaries.values()):
        print(f"abs-hil compare: error: {args.scenario}: run.max_time_s = {scenario.run.max_time_s:g} s: the vehicle "
              f"did not stop within it, so the stops cannot be compared; expected a max_time_s long enough for a "
              f"stop", file=sys.stderr)
        return 2
    return 0


def run(args) -> int:
    from plant_hil.vehicle.scenario4w import is_four_wheel_file

    if is_four_wheel_file(args.scenario):
        return run_four_wheel(args)
    scenario = load_scenario(args.scenario)
    out = args.out or Path("runs") / f"{scenario.name}-compare"
    problem = check_out_dir(out)
    if problem:
        print(f"abs-hil compare: error: {problem}", file=sys.stderr)
        return 2
    gammas: tuple[float, ...] = ()
    if args.acs_sweep != "none":
        from plant_hil.runs.best_gain import gamma_values

        gammas = gamma_values(args.acs_sweep)
    runs = {}
    for kind in ("acs", "acm"):
        res = simulate(scenario, kind)
        write_run(out / kind, res)
        runs[kind] = (res.trace, res.summary)
    acs, acm = runs["acs"][1], runs["acm"][1]
    pi = performance_index(acs["iae"], acm["iae"])
    best: dict = {}
    if gammas:
        from plant_hil.runs.best_gain import best_acs

        g, s = best_acs(scenario, gammas)
        best = {"pi_percent_vs_best_acs": performance_index(s["iae"], acm["iae"]),
                "best_acs": {"sweep": args.acs_sweep, "gamma": g, "gammas": list(gammas), "iae": s["iae"],
                             "stop_distance_m": s["stop_distance_m"]}}
    write_summary(out, {**best, "scenario": scenario.name, "iae_acs": acs["iae"], "iae_acm": acm["iae"], "pi_percent": pi,
                        "iae_window_s": acs["iae_window_s"], "switches_acm": acm["switches"],
                        "stop_distance_m": {"acs": acs["stop_distance_m"], "acm": acm["stop_distance_m"]},
                        "stop_time_s": {"acs": acs["stop_time_s"], "acm": acm["stop_time_s"]},
                        "limit_stop_distance_m": acm["limit_stop_distance_m"],
                        "stop_distance_ratio_to_limit": {"acs": acs["stop_distance_ratio_to_limit"],
                                                         "acm": acm["stop_distance_ratio_to_limit"]},
                        "slip_target_mode": acm["slip_target_mode"],
                        "gains": acm["gains"]}, name="table1.json")
    from plant_hil.runs.figures import compare_figure  # matplotlib: ~0.3 s to import, only here

    compare_figure(out / "compare.png", runs)
    print(table1(scenario.name, acs["iae_window_s"], acs["iae"], acm["iae"]))
    if best:
        b = best["best_acs"]
        print(f"against ACS at its own best Gamma ({b['gamma']:g} of {args.acs_sweep}'s {len(gammas)}; ACM at "
              f"Gamma {scenario.controller.gamma:g}): IAE_ACS {b['iae']:.4f}, PI {best['pi_percent_vs_best_acs']:.2f} %, "
              f"ACS stop {dist_text(b['stop_distance_m'])}")
    print(f"stop distance: ACS {dist_text(acs['stop_distance_m'])}, ACM {dist_text(acm['stop_distance_m'])}, "
          f"physical limit {acm['limit_stop_distance_m']:.2f} m; "
          f"ACM switches (t s, model): {[(round(t, 3), j) for t, j in acm['switches']]}")
    for kind, s in (("ACS", acs), ("ACM", acm)):
        print(f"  {kind}: {stop_text(s)}")
    print(f"-> {out}/ (table1.json, compare.png, acs/, acm/)")
    no_stop = [k.upper() for k, (_, s) in runs.items() if s["stop_distance_m"] is None]
    if no_stop:
        print(f"abs-hil compare: error: {args.scenario}: run.max_time_s = {scenario.run.max_time_s:g} s: the vehicle "
              f"did not stop within it ({', '.join(no_stop)}), so the stops cannot be compared; expected a "
              f"max_time_s long enough for a stop", file=sys.stderr)
        return 2
    return 0
