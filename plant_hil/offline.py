"""Offline run: the ECU core and the vehicle coupled in one process, no bus, as fast as Python goes.

Per control period k (time t_k = k dt): the sensor reads the vehicle, the ECU computes the command from that
reading, the vehicle integrates one period holding the command.  Bus runs (lockstep) follow the same sequence,
so their results can be checked against this one.  A ``link`` may stand between the two (e.g. the DBC's
quantisation) to reproduce what a bus does to the numbers.
"""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass, field
from math import isfinite
from typing import Callable, Protocol

import numpy as np

from ecu.config import ControllerConfig
from ecu.core.controller import AbsController, EcuMode
from ecu.typed_config import to_dict
from plant_hil.scenario import Scenario
from plant_hil.vehicle import QuarterCar, WheelSpeedSensor


class Link(Protocol):
    """What stands between vehicle and ECU (identity when None): e.g. the DBC's encode/decode."""

    def to_ecu(self, wheel_speed_radps: float, vehicle_speed_mps: float, brake_demand_nm: float) -> tuple[float, float, float]: ...

    def to_plant(self, torque_cmd_nm: float) -> float: ...


CONTROLLERS = ("acs", "acm")


def make_controller(kind: str, config: ControllerConfig) -> AbsController:
    """'acs' (one adaptive model) or 'acm' (multiple models); ValueError otherwise."""
    if kind not in CONTROLLERS:
        raise ValueError(f"controller: expected one of {CONTROLLERS}, got {kind!r}")
    return AbsController(config, multiple_models=(kind == "acm"))


def trace_columns(n_models: int) -> list[str]:
    """Column names of trace.csv, in order (the dashboard reads the same names)."""
    return (["time_s", "slip", "slip_target", "slip_ecu", "mu_hat", "mu_true", "theta_ls", "V_adaptive"]
            + [f"V_model_{i}" for i in range(1, n_models + 1)]
            + ["active_model", "torque_cmd_nm", "torque_applied_nm", "u_a_nm", "u_s_nm", "wheel_speed_radps",
               "wheel_linear_speed_mps", "vehicle_speed_mps", "distance_m", "abs_active", "ecu_mode"])


@dataclass
class RunResult:
    """A finished run: per-period trace columns and the summary (as written to summary.json)."""

    trace: dict[str, np.ndarray]
    summary: dict
    switch_events: list[dict] = field(default_factory=list)


def integrate_iae(time_s: np.ndarray, slip: np.ndarray, target: float, active: np.ndarray, window_s: float,
                  period_s: float) -> float:
    """IAE = integral of |lambda_d - lambda| dt over [0, window] while the ABS regulates (Table 1)."""
    mask = (time_s < window_s - 1e-12) & (active > 0.5)
    return float(np.sum(np.abs(target - slip[mask])) * period_s)


def summarize(scenario: Scenario, kind: str, trace: dict[str, np.ndarray], car: QuarterCar,
              switch_events: list[dict], wall_s: float) -> dict:
    """The summary.json content of a run (same for offline and bus runs)."""
    cfg = scenario.controller
    dt = scenario.run.control_period_s
    iae = integrate_iae(trace["time_s"], trace["slip"], cfg.target_slip, trace["abs_active"], scenario.run.window_s, dt)
    sim_s = float(trace["time_s"][-1] + dt) if len(trace["time_s"]) else 0.0
    active = np.nonzero(trace["abs_active"] > 0.5)[0]
    return {
        "scenario": scenario.name,
        "controller": kind,
        "iae": iae,
        "iae_window_s": [0.0, scenario.run.window_s],
        "stop_time_s": car.stop_time_s if isfinite(car.stop_time_s) else None,
        "stop_distance_m": car.distance_m if car.stopped else None,
        "final_speed_mps": car.speed_mps,
        "abs_last_active_s": float(trace["time_s"][active[-1]]) if len(active) else None,
        "switches": [[ev["time_s"], ev["to"]] for ev in switch_events],
        "switch_events": switch_events,
        "model_bank_mu": list(cfg.models),
        "control_period_s": dt,
        "plant_substeps": scenario.run.plant_substeps,
        "steps": int(len(trace["time_s"])),
        "simulated_s": sim_s,
        "gains": to_dict(cfg),
        "vehicle": to_dict(scenario.vehicle),
        "actuator": to_dict(scenario.actuator),
        "sensor": to_dict(scenario.sensor),
        "wall_time_s": wall_s,
        "real_time_factor": sim_s / wall_s if wall_s > 0 else None,
    }


def simulate(scenario: Scenario, kind: str = "acm", *, link: Link | None = None,
             progress: Callable[[float], None] | None = None) -> RunResult:
    """Run ``scenario`` with controller ``kind`` ('acs'/'acm') until the vehicle stops or max_time_s."""
    run = scenario.run
    cfg = scenario.controller
    dt = run.control_period_s
    ctrl = make_controller(kind, cfg)
    car = QuarterCar(scenario.vehicle, scenario.actuator, dt, run.plant_substeps, run.initial_speed_mps)
    sensor = WheelSpeedSensor(scenario.sensor)
    road = scenario.road
    shapes = [seg.shape for seg in road.segments]
    demand = scenario.driver.brake_demand_nm
    n_max = int(round(run.max_time_s / dt)) + 1
    names = trace_columns(len(cfg.models))
    cols = {n: array("d", bytes(8 * n_max)) for n in names}
    c_t, c_slip, c_tgt, c_slip_ecu = cols["time_s"], cols["slip"], cols["slip_target"], cols["slip_ecu"]
    c_muh, c_mut, c_tls = cols["mu_hat"], cols["mu_true"], cols["theta_ls"]
    c_v = [cols["V_adaptive"]] + [cols[f"V_model_{i}"] for i in range(1, len(cfg.models) + 1)]
    c_am, c_tc, c_ta = cols["active_model"], cols["torque_cmd_nm"], cols["torque_applied_nm"]
    c_ua, c_us, c_w, c_wl = cols["u_a_nm"], cols["u_s_nm"], cols["wheel_speed_radps"], cols["wheel_linear_speed_mps"]
    c_vv, c_x, c_act, c_mode = cols["vehicle_speed_mps"], cols["distance_m"], cols["abs_active"], cols["ecu_mode"]
    r = scenario.vehicle.wheel_radius_m
    target = cfg.target_slip
    seg_i = 0
    switch_events: list[dict] = []
    n_models = len(c_v)
    active_mode = EcuMode.ACTIVE
    t0 = time.perf_counter()
    k = 0
    progress_every = max(1, int(1.0 / dt))
    while k < n_max and not car.stopped:
        t = k * dt
        seg_i = road.index_at(t, car.distance_m, seg_i)
        sh = shapes[seg_i]
        w_meas, v_meas = sensor.measure(car)
        if link is None:
            torque = ctrl.update(w_meas, v_meas, demand)
            applied_cmd = torque
        else:
            w_l, v_l, d_l = link.to_ecu(w_meas, v_meas, demand)
            torque = ctrl.update(w_l, v_l, d_l)
            applied_cmd = link.to_plant(torque)
        if ctrl.switched_to:
            switch_events.append({"time_s": t, "from": _prev_model(switch_events),
                                  "to": ctrl.switched_to, "delta_v": ctrl.switch_delta_v})
        c_t[k] = t
        c_slip[k] = car.slip_now()
        c_tgt[k] = target
        c_slip_ecu[k] = ctrl.slip
        c_muh[k] = ctrl.mu_hat
        c_mut[k] = sh.d
        c_tls[k] = ctrl.theta_ls
        ve = ctrl.v_est
        for i in range(n_models):
            c_v[i][k] = ve[i]
        c_am[k] = ctrl.active_model
        c_tc[k] = torque
        c_ta[k] = car.actuator.torque_nm
        c_ua[k] = ctrl.u_a
        c_us[k] = ctrl.u_s
        c_w[k] = car.wheel_speed_radps
        c_wl[k] = car.wheel_speed_radps * r
        c_vv[k] = car.speed_mps
        c_x[k] = car.distance_m
        c_act[k] = 1.0 if ctrl.mode == active_mode else 0.0
        c_mode[k] = float(ctrl.mode)
        car.advance(applied_cmd, sh.b, sh.c, sh.d, sh.e)
        k += 1
        if progress is not None and k % progress_every == 0:
            progress(k * dt)
    wall = time.perf_counter() - t0
    trace = {n: np.frombuffer(cols[n], dtype=np.float64, count=k).copy() for n in names}
    summary = summarize(scenario, kind, trace, car, switch_events, wall)
    return RunResult(trace=trace, summary=summary, switch_events=switch_events)


def _prev_model(events: list[dict]) -> int:
    return events[-1]["to"] if events else 0
