"""The simulated vehicle as the rig runs it, period by period: road, driver, sensor, quarter car, recording.

Shared by the offline runner and the vehicle process, so both integrate the same numbers in the same order.
"""

from __future__ import annotations

from array import array
from math import isfinite

import numpy as np

from plant_hil.vehicle.model import QuarterCar, WheelSpeedSensor
from plant_hil.vehicle.scenario import Scenario

PLANT_COLUMNS = ["time_s", "slip", "mu_true", "torque_cmd_rx_nm", "torque_applied_nm", "wheel_speed_radps",
                 "wheel_linear_speed_mps", "vehicle_speed_mps", "distance_m", "abs_active", "ecu_mode",
                 "fallback_active"]


class VehicleSim:
    """One braking run of the vehicle; call :meth:`measure` then :meth:`apply` once per control period."""

    def __init__(self, scenario: Scenario):
        run = scenario.run
        self.scenario = scenario
        self.period_s = run.control_period_s
        self.car = QuarterCar(scenario.vehicle, scenario.actuator, run.control_period_s, run.vehicle_substeps,
                              run.initial_speed_mps)
        self.sensor = WheelSpeedSensor(scenario.sensor)
        self.road = scenario.road
        self._shapes = [seg.shape for seg in scenario.road.segments]
        self.brake_demand_nm = scenario.driver.brake_demand_nm
        self._gain = scenario.actuator.gain
        self.max_periods = int(round(run.max_time_s / run.control_period_s)) + 1
        self._r = scenario.vehicle.wheel_radius_m
        self._seg = 0
        self._by_time = scenario.road.by == "time"
        self._seg_from = self._seg_to = 0.0  # the position range [from, to) of segment _seg, once looked up
        self._cols = [array("d", bytes(8 * self.max_periods)) for _ in PLANT_COLUMNS]
        self.k = 0

    @property
    def time_s(self) -> float:
        """Simulated time of the current period's start, s since braking started."""
        return self.k * self.period_s

    @property
    def finished(self) -> bool:
        """The vehicle stopped, or the run reached max_time_s."""
        return self.car.stopped or self.k >= self.max_periods

    def _segment(self, time_s: float, distance_m: float) -> int:
        """``road.index_at(time_s, distance_m, hint)``; while the position stays inside the segment found last
        (start <= pos < next start: what index_at returns then), without the call."""
        pos = time_s if self._by_time else distance_m
        if self._seg_from <= pos < self._seg_to:
            return self._seg
        i = self._seg = self.road.index_at(time_s, distance_m, self._seg)
        segs = self.road.segments
        self._seg_from = segs[i].start
        self._seg_to = segs[i + 1].start if i + 1 < len(segs) else float("inf")
        if not self._seg_from <= pos:  # index_at fell back to segment 0 (before the first start): look up again
            self._seg_from = self._seg_to = 0.0
        return i

    @property
    def mu_true(self) -> float:
        """True peak friction under the wheel now."""
        return self._shapes[self._segment(self.time_s, self.car.distance_m)].d

    def measure(self) -> tuple[float, float, float]:
        """(wheel speed rad/s, reference speed m/s, driver demand N m) as sensed at the start of this period."""
        w, v = self.sensor.measure(self.car)
        return w, v, self.brake_demand_nm

    def apply(self, torque_cmd_nm: float, abs_active: bool, ecu_mode: int, fallback: bool = False) -> None:
        """Record this period's row, then integrate one period holding ``torque_cmd_nm`` (N m)."""
        car = self.car
        k = self.k
        sh = self._shapes[self._segment(k * self.period_s, car.distance_m)]
        c = self._cols
        c[0][k] = k * self.period_s
        c[1][k] = car.slip_now()
        c[2][k] = sh.d
        c[3][k] = torque_cmd_nm
        c[4][k] = car.actuator.torque_nm
        c[5][k] = car.wheel_speed_radps
        c[6][k] = car.wheel_speed_radps * self._r
        c[7][k] = car.speed_mps
        c[8][k] = car.distance_m
        c[9][k] = 1.0 if abs_active else 0.0
        c[10][k] = float(ecu_mode)
        c[11][k] = 1.0 if fallback else 0.0
        gain = self._gain
        car.advance(torque_cmd_nm if gain == 1.0 else torque_cmd_nm * gain, sh.b, sh.c, sh.d, sh.e)
        self.k = k + 1

    def trace(self) -> dict[str, np.ndarray]:
        """Recorded periods by column name."""
        return {n: np.frombuffer(c, dtype=np.float64, count=self.k).copy() for n, c in zip(PLANT_COLUMNS, self._cols)}

    def outcome(self) -> dict:
        """How the stop ended: stop time and distance (None if it did not stop), final speed."""
        car = self.car
        return {"stopped": car.stopped,
                "stop_time_s": car.stop_time_s if isfinite(car.stop_time_s) else None,
                "stop_distance_m": car.distance_m if car.stopped else None,
                "final_speed_mps": car.speed_mps,
                "distance_m": car.distance_m}
