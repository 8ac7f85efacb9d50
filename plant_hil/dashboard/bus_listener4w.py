"""The live dashboard of the four-wheel rig: its frames decoded from the bus into the four-wheel views.

The same listener as the quarter car's (``plant_hil.dashboard.frame_listener``: its ECU clock, batching, time
origin and DTC panel), on the four-wheel rig's frames (``dbc/abs.dbc``):

* the ECU's clock steps on BrakePressureCmd (one per cycle, first in the cycle, alive counter), re-anchored by
  EcuTiming, as BrakeCmd does on the quarter car; AbsVehicleState / AbsWheelStatus / AbsWheelSpeeds belong to the
  cycle of the command before them;
* the rig's frames (WheelSpeedFront/Rear, Inertial, PlantTruth4W) are placed by receive time after the latest
  ECU cycle; PlantTruth4W.SimTime_s (the vehicle's time since the run started, the unbraked rolling included)
  sets the origin, so the axis is the one ``abs-hil view`` gives a finished run's ``trace.csv``.

Entity paths are those of the finished run's dashboard (``plant_hil.dashboard.four_wheel``): speed (the ECU's
reference against the true speed, each wheel's sensor speed), slip / mu / pressure per wheel, yaw and steering,
ECU state; with the same blueprint.  What only the bus has goes under ``/ecu`` (the ECU's broadcast wheel speeds,
its timing, the inertial sensor's accelerations) and ``/state`` (lamps, sensor faults, degraded mode).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import rerun as rr

from ecu.comms import codec
from plant_hil.dashboard.four_wheel import WHEELS, _blueprint
from plant_hil.dashboard.frame_listener import BusListener
from plant_hil.dashboard.recorder import DashboardRecorder, _time_index

#: the four-wheel rig's frames the dashboard decodes
FRAMES: tuple[str, ...] = ("WheelSpeedFront", "WheelSpeedRear", "BrakePressureCmd", "Inertial", "AbsWheelSpeeds",
                           "AbsVehicleState", "AbsWheelStatus", "AbsWheelStatusFd", "EcuTiming", "PlantTruth4W")


class FourWheelRecorder(DashboardRecorder):
    """A Rerun recording with the four-wheel blueprint; a column's name is its entity path (``/ecu/NAME`` for a
    name without a path)."""

    def __init__(self, app_id: str, recording_id: str, rrd_path: Any, viewer: str | None = None, **kw: Any) -> None:
        super().__init__(app_id, recording_id, rrd_path, viewer, blueprint=_blueprint(), **kw)

    def _log_static_styles(self) -> None:
        """The quarter car's series styles name entities this recording does not have."""

    def log_columns(self, time_s: np.ndarray, columns: Mapping[str, np.ndarray]) -> None:
        self._check_open()
        t = np.asarray(time_s, dtype=np.float64).reshape(-1)
        if t.shape[0] == 0:
            return
        if not np.all(np.isfinite(t)):
            raise ValueError("log_columns: time_s has NaN/inf values; ECU time must be finite")
        index = _time_index(t)
        for name, values in columns.items():
            v = np.asarray(values, dtype=np.float64).reshape(-1)
            if v.shape[0] != t.shape[0]:
                raise ValueError(f"log_columns: column {name!r} has {v.shape[0]} values, time_s has {t.shape[0]}")
            path = name if "/" in name else f"ecu/{name}"
            self.rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=v))


class FourWheelBusListener(BusListener):
    """Decodes the four-wheel rig's frames into the four-wheel dashboard's columns (module docstring)."""

    COMMAND_FRAME = codec.BrakePressureCmd
    FRAMES = FRAMES

    def __init__(self, sink: Any, *, wheel_radius_m: float, **kw: Any) -> None:
        super().__init__(sink, wheel_radius_m=wheel_radius_m, **kw)
        self.frame_names = FRAMES
        self.receiver = codec.Receiver(FRAMES)
        self._handlers = {
            codec.BrakePressureCmd: self._pressure_cmd, codec.EcuTiming: self._timing,
            codec.AbsVehicleState: self._vehicle_state, codec.AbsWheelStatus: self._wheel_status,
            codec.AbsWheelStatusFd: self._wheel_status_fd,
            codec.AbsWheelSpeeds: self._abs_wheel_speeds, codec.WheelSpeedFront: self._front,
            codec.WheelSpeedRear: self._rear, codec.Inertial: self._inertial, codec.PlantTruth4W: self._truth4w,
        }

    def _pressure_cmd(self, r: codec.BrakePressureCmd, rx: float) -> None:
        t = self.clock.on_brake_cmd(r.alive_counter, rx)
        p = (r.pressure_cmd_fl_bar, r.pressure_cmd_fr_bar, r.pressure_cmd_rl_bar, r.pressure_cmd_rr_bar)
        self.batcher.add("BrakePressureCmd", t, {f"pressure/{w}/command_bar": p[i] for i, w in enumerate(WHEELS)}
                         | {"state/ecu_mode": float(r.ecu_mode)})

    def _vehicle_state(self, r: codec.AbsVehicleState, rx: float) -> None:
        active, fault = int(r.abs_active), int(r.sensor_fault)
        cols = {"speed/reference_mps": r.ref_speed_mps, "ecu/reference_accel_mps2": r.ref_accel_mps2,
                "ecu/accel_offset_mps2": r.accel_offset_mps2, "state/degraded": float(r.degraded_mode),
                "state/abs_warning_lamp": float(r.abs_warning_lamp), "state/ebd_active": float(r.ebd_active),
                "state/ebd_warning_lamp": float(r.ebd_warning_lamp), "state/inertial_fault": float(r.inertial_fault),
                "ecu/rejected_frames": float(r.rejected_frames)}
        for i, w in enumerate(WHEELS):
            cols[f"state/abs_active_{w}"] = float(active >> i & 1)
            cols[f"state/sensor_fault_{w}"] = float(fault >> i & 1)
        self.batcher.add("AbsVehicleState", self.clock.t(rx), cols)

    def _wheel_status(self, r: codec.AbsWheelStatus, rx: float) -> None:
        i = int(r.wheel_index)
        if not 0 <= i < len(WHEELS):
            self.rejected += 1  # a wheel index outside the DBC's value table
            return
        w = WHEELS[i]
        self.batcher.add(f"AbsWheelStatus/{w}", self.clock.t(rx), {
            f"slip/{w}/ecu": r.slip, f"slip/{w}/target": r.slip_target, f"mu/{w}/mu_hat": r.mu_hat,
            f"mu/{w}/active_model": float(r.active_model), f"ecu/radius_scale_{w}": r.radius_scale})

    def _wheel_status_fd(self, r: codec.AbsWheelStatusFd, rx: float) -> None:
        """A CAN FD bus's AbsWheelStatusFd: the four wheels' AbsWheelStatus at once (8 fields a wheel)."""
        t = self.clock.t(rx)
        for i, w in enumerate(WHEELS):
            slip, target, mu_hat, model, _valid, _fault, _switches, radius = r[8 * i:8 * i + 8]
            self.batcher.add(f"AbsWheelStatus/{w}", t, {
                f"slip/{w}/ecu": slip, f"slip/{w}/target": target, f"mu/{w}/mu_hat": mu_hat,
                f"mu/{w}/active_model": float(model), f"ecu/radius_scale_{w}": radius})

    def _abs_wheel_speeds(self, r: codec.AbsWheelSpeeds, rx: float) -> None:
        v = (r.wheel_speed_fl_mps, r.wheel_speed_fr_mps, r.wheel_speed_rl_mps, r.wheel_speed_rr_mps)
        self.batcher.add("AbsWheelSpeeds", self.clock.t(rx), {f"ecu/wheel_speed_{w}_mps": v[i]
                                                               for i, w in enumerate(WHEELS)})

    def _front(self, r: codec.WheelSpeedFront, rx: float) -> None:
        rw = self.wheel_radius_m
        self.batcher.add("WheelSpeedFront", self.clock.at(rx), {
            "speed/wheel_fl_mps": r.wheel_speed_fl_radps * rw, "speed/wheel_fr_mps": r.wheel_speed_fr_radps * rw,
            "ecu/master_cyl_pressure_bar": r.master_cyl_pressure_bar})

    def _rear(self, r: codec.WheelSpeedRear, rx: float) -> None:
        rw = self.wheel_radius_m
        self.batcher.add("WheelSpeedRear", self.clock.at(rx), {
            "speed/wheel_rl_mps": r.wheel_speed_rl_radps * rw, "speed/wheel_rr_mps": r.wheel_speed_rr_radps * rw})

    def _inertial(self, r: codec.Inertial, rx: float) -> None:
        self.batcher.add("Inertial", self.clock.at(rx), {
            "yaw/inertial_yaw_rate_radps": r.yaw_rate_radps, "ecu/accel_x_mps2": r.accel_x_mps2,
            "ecu/accel_y_mps2": r.accel_y_mps2})

    def _truth4w(self, r: codec.PlantTruth4W, rx: float) -> None:
        # Lockstep: the truth of period k follows the ECU's command of cycle k, so the cycle is its exact time.
        t = self._truth_time(rx, r.sim_time_s)
        self.batcher.add("PlantTruth4W", t, {
            "speed/true_mps": r.vehicle_speed_mps, "yaw/yaw_rate_radps": r.yaw_rate_radps,
            "yaw/steering_rad": r.steering_angle_rad, "yaw/lateral_offset_m": r.lateral_offset_m,
            "state/fallback": 1.0 if r.fallback_active else 0.0})


__all__ = ["FRAMES", "FourWheelBusListener", "FourWheelRecorder"]
