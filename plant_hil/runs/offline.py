"""Offline run: the ECU core and the vehicle coupled in one process, no bus, as fast as Python goes.

Per control period k (time t_k = k dt): the sensor reads the vehicle, the ECU computes the command from that
reading, the vehicle integrates one period holding the command.  Bus runs (lockstep) follow the same sequence,
so their results can be checked against this one.  A ``link`` may stand between the two (e.g. the DBC's
quantisation) to reproduce what a bus does to the numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ecu.config import ControllerConfig
from ecu.core.controller import AbsController, EcuMode
from ecu.core.loop_margin import phase_margin_deg
from ecu.measurement import EcuTrace
from ecu.typed_config import to_dict
from plant_hil.vehicle.physical_limit import limit_report, peak_friction
from plant_hil.vehicle.rig_vehicle import VehicleSim
from plant_hil.vehicle.scenario import Scenario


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
               "wheel_linear_speed_mps", "vehicle_speed_mps", "distance_m", "abs_active", "ecu_mode",
               "fallback_active", "surface", "ls_trusted", "ls_spread", "ls_bias", "torque_est_nm"])


@dataclass
class RunResult:
    """A finished run: per-period trace columns and the summary (as written to summary.json)."""

    trace: dict[str, np.ndarray]
    summary: dict
    switch_events: list[dict] = field(default_factory=list)


def integrate_iae(time_s: np.ndarray, slip: np.ndarray, target, active: np.ndarray, window_s: float,
                  period_s: float) -> float:
    """IAE = integral of |lambda_d - lambda| dt over [0, window] while the ABS regulates (Table 1).

    ``target`` is the slip target: a number, or per period (``slip_target = "peak"`` moves it)."""
    if not np.isscalar(target):
        target = np.asarray(target)[(time_s < window_s - 1e-12) & (active > 0.5)]
    mask = (time_s < window_s - 1e-12) & (active > 0.5)
    return float(np.sum(np.abs(target - slip[mask])) * period_s)


def merge_traces(plant: dict[str, np.ndarray], ecu: dict[str, np.ndarray], target_slip: float,
                 n_models: int, by_time: bool = False) -> dict[str, np.ndarray]:
    """One trace.csv from the vehicle's rows and the ECU's cycles.

    Lockstep and offline runs have one ECU cycle per vehicle period (row k = cycle k); real-time runs
    (``by_time``) take for each vehicle period the ECU's latest cycle at or before it.
    """
    n = len(plant["time_s"])
    if by_time and len(ecu["time_s"]):
        idx = np.searchsorted(ecu["time_s"], plant["time_s"], side="right") - 1
        valid = idx >= 0
        idx = np.clip(idx, 0, len(ecu["time_s"]) - 1)
    else:
        m = min(n, len(ecu["time_s"]))
        idx = np.minimum(np.arange(n), max(m - 1, 0))
        valid = np.arange(n) < m
    out = {}
    for name in trace_columns(n_models):
        if name == "slip_target":
            if len(ecu["time_s"]) and "slip_target" in ecu:
                # the controller's own target (moves with the identified surface); before its first cycle, the fixed one
                out[name] = np.where(valid, ecu["slip_target"][idx], target_slip)
            else:
                out[name] = np.full(n, target_slip)
        elif name in plant:
            out[name] = plant[name]
        elif name == "slip_ecu":
            out[name] = np.where(valid, ecu["slip_ecu"][idx], np.nan) if len(ecu["time_s"]) else np.full(n, np.nan)
        elif name not in ecu and len(ecu["time_s"]):
            out[name] = np.full(n, np.nan)  # an ECU trace of an older layout
        else:
            src = ecu[name] if len(ecu["time_s"]) else np.full(1, np.nan)
            out[name] = np.where(valid, src[idx] if len(ecu["time_s"]) else np.nan, np.nan)
    return out


def road_summary(scenario: Scenario) -> dict:
    """The road as the figures need it: per segment its start, surface, peak friction and the slip of that peak."""
    segs = []
    for seg in scenario.road.segments:
        mu_max, slip_max = peak_friction(seg.shape)
        segs.append({"start": seg.start, "surface": seg.surface, "mu_peak": mu_max, "peak_slip": slip_max})
    return {"by": scenario.road.by, "segments": segs, "initial_speed_mps": scenario.run.initial_speed_mps,
            "gravity_mps2": scenario.vehicle.gravity_mps2}


def summarize(scenario: Scenario, kind: str, trace: dict[str, np.ndarray], outcome: dict,
              switch_events: list[dict], wall_s: float) -> dict:
    """The summary.json content of a run (same for offline and bus runs)."""
    cfg = scenario.controller
    dt = scenario.run.control_period_s
    iae = integrate_iae(trace["time_s"], trace["slip"], trace.get("slip_target", cfg.target_slip), trace["abs_active"],
                        scenario.run.window_s, dt)
    sim_s = float(trace["time_s"][-1] + dt) if len(trace["time_s"]) else 0.0
    active = np.nonzero(trace["abs_active"] > 0.5)[0]
    return {
        "scenario": scenario.name,
        "controller": kind,
        "iae": iae,
        "iae_window_s": [0.0, scenario.run.window_s],
        "stop_time_s": outcome["stop_time_s"],
        "stop_distance_m": outcome["stop_distance_m"],
        # the physical limit: each segment's peak friction all the way (plant_hil.vehicle.physical_limit)
        **limit_report(scenario, outcome["stop_distance_m"]),
        "final_speed_mps": outcome["final_speed_mps"],
        "abs_last_active_s": float(trace["time_s"][active[-1]]) if len(active) else None,
        "switches": [[ev["time_s"], ev["to"]] for ev in switch_events],
        "road": road_summary(scenario),
        "switch_events": switch_events,
        "model_bank_mu": [m for _, m in cfg.bank] if kind == "acm" else list(cfg.models),
        "model_bank_surface": ([cfg.surfaces[s].name for s, _ in cfg.bank] if cfg.slip_target == "peak" and kind == "acm"
                               else None),
        "slip_target_mode": cfg.slip_target,
        # the slip loop's phase margin with the brake's lag and the command's delay bound in it (ecu.core.loop_margin):
        # as the ECU models its brake, and with the plant's own lag
        "loop_phase_margin_deg": {
            "ecu_model": phase_margin_deg(cfg.lambda_1, cfg.actuator_tau_s, cfg.command_delay_max_s),
            "plant": phase_margin_deg(cfg.lambda_1, scenario.actuator.tau_s, cfg.command_delay_max_s)},
        "control_period_s": dt,
        "vehicle_substeps": scenario.run.vehicle_substeps,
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
    cfg = scenario.controller
    ctrl = make_controller(kind, cfg)
    veh = VehicleSim(scenario)
    n_models = len(ctrl.model_mu)
    ecu_trace = EcuTrace(n_models, veh.max_periods)
    dt = veh.period_s
    active = EcuMode.ACTIVE
    progress_every = max(1, int(1.0 / dt))
    measure, apply, record, update = veh.measure, veh.apply, ecu_trace.record, ctrl.update
    t0 = time.perf_counter()
    while not veh.finished:
        t = veh.time_s
        w, v, demand = measure()
        if link is None:
            torque = update(w, v, demand)
        else:
            torque = link.to_plant(update(*link.to_ecu(w, v, demand)))
        record(t, ctrl)
        mode = ctrl.mode
        # As on the bus: an ECU that is not modulating leaves the driver's demand through to the wheel.
        apply(torque if mode == active else demand, mode == active, mode)
        if progress is not None and veh.k % progress_every == 0:
            progress(veh.time_s)
    wall = time.perf_counter() - t0
    trace = merge_traces(veh.trace(), ecu_trace.columns(), cfg.target_slip, n_models)
    summary = summarize(scenario, kind, trace, veh.outcome(), ecu_trace.switch_events, wall)
    return RunResult(trace=trace, summary=summary, switch_events=ecu_trace.switch_events)


