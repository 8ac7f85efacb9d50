"""`abs-hil bench`: microseconds per controller step (ACS, ACM) and per vehicle step; offline real-time factor."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from plant_hil.runs.offline import make_controller, simulate
from plant_hil.vehicle.model import QuarterCar
from plant_hil.vehicle.scenario import load_scenario


def register(sub) -> None:
    p = sub.add_parser("bench", help="controller/vehicle step cost and offline real-time factor")
    p.add_argument("scenario", type=Path, nargs="?", default=Path("paper"))
    p.add_argument("--repeat", type=int, default=5, help="repetitions; the median is printed (min in brackets)")
    p.set_defaults(func=run)


def _time_loop(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        n = fn()
        out.append((time.perf_counter_ns() - t0) / 1e3 / n)
    return out


def core_figures(scenario, repeat: int = 5) -> dict:
    """Measured costs (us per step) and real-time factors; the inputs replay a recorded ACM run."""
    ref = simulate(scenario, "acm")
    tr = ref.trace
    r = scenario.vehicle.wheel_radius_m
    inputs = list(zip(tr["wheel_speed_radps"].tolist(), tr["vehicle_speed_mps"].tolist()))
    torques = tr["torque_cmd_nm"].tolist()
    demand = scenario.driver.brake_demand_nm
    shape = scenario.road.segments[0].shape
    res = {}
    for kind in ("acs", "acm"):
        ctrl = make_controller(kind, scenario.controller)

        def ctrl_loop(ctrl=ctrl):
            ctrl.reset()
            upd = ctrl.update
            for w, v in inputs:
                upd(w, v, demand)
            return len(inputs)

        res[f"{kind}_step_us"] = _time_loop(ctrl_loop, repeat)

    def vehicle_loop():
        car = QuarterCar(scenario.vehicle, scenario.actuator, scenario.run.control_period_s,
                         scenario.run.vehicle_substeps, scenario.run.initial_speed_mps)
        adv = car.advance
        b, c, d, e = shape.b, shape.c, shape.d, shape.e
        for tq in torques:
            adv(tq, b, c, d, e)
        return len(torques)

    res["vehicle_step_us"] = _time_loop(vehicle_loop, repeat)
    for kind in ("acs", "acm"):
        res[f"offline_{kind}_rtf"] = [simulate(scenario, kind).summary["real_time_factor"] for _ in range(repeat)]
    res["steps"] = len(inputs)
    res["vehicle_substeps"] = scenario.run.vehicle_substeps
    del r
    return res


def run(args) -> int:
    scenario = load_scenario(args.scenario)
    res = core_figures(scenario, args.repeat)
    print(f"scenario {scenario.name}: {res['steps']} control periods of {scenario.run.control_period_s * 1e3:g} ms, "
          f"vehicle {res['vehicle_substeps']} substeps; median of {args.repeat} (min)")
    for key, label, unit in (("acs_step_us", "ACS controller step", "us"), ("acm_step_us", "ACM controller step", "us"),
                             ("vehicle_step_us", "vehicle step (1 period)", "us"),
                             ("offline_acs_rtf", "offline ACS run", "x real time"),
                             ("offline_acm_rtf", "offline ACM run", "x real time")):
        vals = res[key]
        best = min(vals) if unit == "us" else max(vals)
        print(f"  {label:<24} {statistics.median(vals):8.2f} {unit}  ({best:.2f})")
    return 0
