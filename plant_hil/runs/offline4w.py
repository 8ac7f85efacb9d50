"""Offline four-wheel run: the four-channel ECU and the four-wheel vehicle in one process, no bus.

Per control period: ``veh.measure()``; the link (if any) carries the sensor values to the ECU as the DBC frames
would; ``FourChannelAbs.update``; the link carries the four pressure commands back; ``veh.apply``.  A bus run
(lockstep) follows the same sequence, so its result can be compared with this one bit for bit.  The ECU sees the
sensors only (four wheel speeds, master-cylinder pressure, the inertial sensor), never the vehicle's speed.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from ecu.config4w import FourChannelConfig, load_four_channel_config
from ecu.core.controller import EcuMode
from ecu.core.four_channel import FourChannelAbs
from ecu.typed_config import to_dict
from plant_hil.runs.offline import RunResult
from plant_hil.vehicle.four_wheel import FourWheelVehicle
from plant_hil.vehicle.four_wheel_config import WHEELS
from plant_hil.vehicle.scenario4w import FourWheelScenario

#: speed above which the reference-speed error counts (the issue's measure)
REF_ERROR_MIN_SPEED_MPS = 5.0
#: a wheel above this slip while the car is above LOCK_MIN_SPEED_MPS counts as locking
LOCK_SLIP = 0.5
LOCK_MIN_SPEED_MPS = 2.0


class Link4W(Protocol):
    """What stands between the vehicle and the ECU (identity when None), e.g. the DBC's quantisation."""

    def to_ecu(self, wheel_speed_radps: Sequence[float], wheel_valid: Sequence[bool], pedal_pressure_bar: float,
               accel_x_mps2: float, accel_y_mps2: float, yaw_rate_radps: float, inertial_valid: bool
               ) -> tuple[Sequence[float], Sequence[bool], float, float, float, float, bool]: ...

    def to_plant(self, pressure_cmd_bar: Sequence[float], mode: int) -> Sequence[float] | None: ...


SCALAR_ECU_COLUMNS = ("reference_speed_mps", "reference_accel_mps2", "accel_offset_mps2", "ebd_active", "ecu_mode",
                      "degraded", "abs_warning_lamp", "ebd_warning_lamp", "anchor_wheel", "inertial_fault")
WHEEL_ECU_GROUPS = ("abs_active", "slip_ecu", "mu_hat", "active_model", "radius_scale", "sensor_fault",
                    "ecu_pressure_cmd_bar")


def ecu_columns4w() -> list[str]:
    """The ECU's trace columns (beside the vehicle's), suffixed _fl _fr _rl _rr per wheel."""
    return list(SCALAR_ECU_COLUMNS) + [f"{g}_{w}" for g in WHEEL_ECU_GROUPS for w in WHEELS]


class EcuTrace4W:
    """Per-cycle state of a FourChannelAbs in one preallocated row-major buffer (one struct call per cycle)."""

    def __init__(self, capacity: int) -> None:
        self.names = ecu_columns4w()
        self._ncol = len(self.names)
        self._buf = bytearray(8 * self._ncol * capacity)
        self._pack = struct.Struct(f"={self._ncol}d").pack_into
        self._row = 8 * self._ncol
        self.n = 0

    def record(self, abs4: FourChannelAbs) -> None:
        a, s, m, am, rs, sf, p = (abs4.abs_active, abs4.slip, abs4.mu_hat, abs4.active_model, abs4.radius_scale,
                                  abs4.sensor_fault, abs4.pressure_cmd_bar)
        self._pack(self._buf, self.n * self._row,
                   abs4.reference_speed_mps, abs4.reference_accel_mps2, abs4.accel_offset_mps2, abs4.ebd_active,
                   abs4.mode, abs4.degraded, abs4.abs_warning_lamp, abs4.ebd_warning_lamp, abs4.anchor_wheel,
                   abs4.inertial_fault, a[0], a[1], a[2], a[3], s[0], s[1], s[2], s[3], m[0], m[1], m[2], m[3],
                   am[0], am[1], am[2], am[3], rs[0], rs[1], rs[2], rs[3], sf[0], sf[1], sf[2], sf[3],
                   p[0], p[1], p[2], p[3])
        self.n += 1

    def columns(self) -> dict[str, np.ndarray]:
        rows = np.frombuffer(self._buf, dtype=np.float64, count=self.n * self._ncol).reshape(self.n, self._ncol)
        return {n: rows[:, j].copy() for j, n in enumerate(self.names)}


def make_abs4(scenario: FourWheelScenario, kind: str, config: FourChannelConfig | None = None) -> FourChannelAbs:
    """The ECU of a scenario: its ``[abs]`` table over the defaults, its ``[controller]`` for every core."""
    if config is None:
        config = load_four_channel_config(dict(scenario.abs), source=scenario.source or scenario.name, prefix="abs.")
    return FourChannelAbs(config, scenario.controller, kind)


def _longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in ``mask``."""
    if not mask.any():
        return 0
    m = np.concatenate(([0], mask.astype(np.int8), [0]))
    d = np.diff(m)
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
    return int((ends - starts).max())


def summarize4w(scenario: FourWheelScenario, kind: str, trace: dict[str, np.ndarray], outcome: dict[str, Any],
                abs4: FourChannelAbs, wall_s: float) -> dict[str, Any]:
    """The summary.json content of a four-wheel run (the same for offline and bus runs)."""
    dt = scenario.run.control_period_s
    v = trace["vehicle_speed_mps"]
    ref = trace["reference_speed_mps"]
    regulating = np.zeros(len(v), dtype=bool)
    for w in WHEELS:
        regulating |= trace[f"abs_active_{w}"] > 0.5
    mask = regulating & (v > REF_ERROR_MIN_SPEED_MPS)
    err = (ref[mask] - v[mask]) / v[mask]
    lock_any = np.zeros(len(v), dtype=bool)
    lock_runs = {}
    for w in WHEELS:
        lw = (trace[f"slip_true_{w}"] > LOCK_SLIP) & (v > LOCK_MIN_SPEED_MPS)
        lock_runs[w] = _longest_run(lw) * dt
        lock_any |= lw
    limit: dict[str, Any]
    try:
        from plant_hil.vehicle.limit4w import limit_report4w
    except ImportError:  # the limit of the four-wheel model is the vehicle's module
        limit = {"physical_limit_stop_m": None, "ratio_to_limit": None}
    else:
        from plant_hil.vehicle.apply_limit4w import apply_limit_report4w

        limit = dict(limit_report4w(scenario, outcome["stop_distance_m"]))
        limit.update(apply_limit_report4w(scenario, outcome["stop_distance_m"], limit["physical_limit_stop_m"]))
    sim_s = float(len(v) * dt)
    brk_fast = (trace["braking"] > 0.5) & (v > LOCK_MIN_SPEED_MPS)
    regulating_idx = np.nonzero(regulating)[0]
    return {
        "scenario": scenario.name,
        "vehicle": "four_wheel",
        "controller": kind,
        "stop_time_s": outcome["stop_time_s"],
        "stop_distance_m": outcome["stop_distance_m"],
        **limit,
        "final_speed_mps": outcome["final_speed_mps"],
        "reference_speed_error_rms": float(np.sqrt(np.mean(err * err))) if err.size else None,
        "reference_speed_error_max": float(np.max(np.abs(err))) if err.size else None,
        "reference_speed_error_periods": int(err.size),
        "lock_slip": LOCK_SLIP,
        "lock_time_s": float(lock_any.sum() * dt),
        "lock_longest_s": lock_runs,
        "peak_yaw_rate_radps": outcome["peak_yaw_rate_radps"],
        # while the car is above the lock criterion's 2 m/s: the hand-back to the driver near standstill (all wheels
        # at the pedal's pressure, the wheels still steered) yaws a car that has nearly stopped
        "peak_yaw_rate_above_2mps_radps": float(np.max(np.abs(trace["yaw_rate_true_radps"][brk_fast])))
        if brk_fast.any() else 0.0,
        "max_steering_rad": outcome["max_steering_rad"],
        "max_steering_above_2mps_rad": float(np.max(np.abs(trace["steering_angle_rad"][brk_fast])))
        if brk_fast.any() else 0.0,
        "max_steering_wheel_deg": outcome.get("max_steering_wheel_deg"),
        "max_steering_wheel_2s_deg": outcome.get("max_steering_wheel_2s_deg"),
        "max_lateral_offset_m": outcome.get("max_lateral_offset_m"),
        "switches_per_wheel": dict(zip(WHEELS, abs4.switches)),
        "switch_events": [{"time_s": cyc * dt - dt, "wheel": WHEELS[i], "to": j} for cyc, i, j in abs4.switch_events],
        "abs_first_active_s": float(trace["time_s"][regulating_idx[0]]) if regulating_idx.size else None,
        "abs_last_active_s": float(trace["time_s"][regulating_idx[-1]]) if regulating_idx.size else None,
        "anchors": abs4.reference.anchors,
        # NaN where the ECU left no record of a period (killed by a fault plan): the periods it did record
        "degraded_max": (int(np.nanmax(trace["degraded"])) if np.isfinite(trace["degraded"]).any()
                         else None if len(v) else 0),
        "sensor_fault": dict(zip(WHEELS, abs4.sensor_fault)),
        "inertial_fault": abs4.inertial_fault,
        "fallback_periods": outcome.get("fallback_periods"),
        "accel_offset_learnt_mps2": abs4.accel_offset_mps2,
        "radius_scale_learnt": dict(zip(WHEELS, abs4.radius_scale)),
        "braking_started_s": outcome.get("braking_started_s"),
        "control_period_s": dt,
        "steps": int(len(v)),
        "simulated_s": sim_s,
        "abs4w": to_dict(abs4.config),
        "gains": to_dict(scenario.controller),
        "wall_time_s": wall_s,
        "real_time_factor": sim_s / wall_s if wall_s > 0 else None,
    }


def simulate_4w(scenario: FourWheelScenario, kind: str = "acm", *, link: Link4W | None = None,
                progress: Callable[[float], None] | None = None, config: FourChannelConfig | None = None,
                fault: Callable[[int, list[float], list[bool], list[bool]], None] | None = None) -> RunResult:
    """Run ``scenario`` with per-wheel controllers ``kind`` ('acs'/'acm') until the car stops or max_time_s.

    ``config`` replaces the scenario's ``[abs]`` table; ``fault(k, wheel_speed, wheel_valid, inertial_valid)``
    may alter the sensor values of period ``k`` in place before the ECU reads them (sensor fault injection).
    """
    abs4 = make_abs4(scenario, kind, config)
    veh = FourWheelVehicle(scenario)
    rec = EcuTrace4W(veh.max_periods)
    dt = veh.period_s
    failsafe = EcuMode.FAILSAFE
    progress_every = max(1, int(1.0 / dt))
    w = [0.0] * 4
    valid = [True] * 4
    ivalid = [True]
    update, measure, apply, record = abs4.update, veh.measure, veh.apply, rec.record
    ws = veh.wheel_speed_radps
    t0 = time.perf_counter()
    while not veh.finished:
        measure()
        w[0], w[1], w[2], w[3] = ws
        valid[0] = valid[1] = valid[2] = valid[3] = True
        ivalid[0] = True
        if fault is not None:
            fault(veh.k, w, valid, ivalid)
        if link is None:
            cmd: Sequence[float] | None = update(w, valid, veh.pedal_pressure_bar, veh.accel_x_mps2, veh.accel_y_mps2,
                                                 veh.yaw_rate_radps, ivalid[0])
            if abs4.mode == failsafe:
                cmd = None
        else:
            p = update(*link.to_ecu(w, valid, veh.pedal_pressure_bar, veh.accel_x_mps2, veh.accel_y_mps2,
                                    veh.yaw_rate_radps, ivalid[0]))
            cmd = link.to_plant(p, int(abs4.mode))
        record(abs4)
        apply(cmd)
        if progress is not None and veh.k % progress_every == 0:
            progress(veh.time_s)
    wall = time.perf_counter() - t0
    trace = veh.trace()
    trace.update(rec.columns())
    summary = summarize4w(scenario, kind, trace, veh.outcome(), abs4, wall)
    return RunResult(trace=trace, summary=summary, switch_events=summary["switch_events"])
