"""Sensor supervision: when the ECU may regulate, and when it must fall back to conventional braking.

State machine (one step per ECU cycle)::

    WAITING --(first valid WheelSpeed)--> NORMAL      (power-up: passive, no warning, until the sensor speaks)
    NORMAL --(no valid WheelSpeed for more than timeout_cycles)--> FAILSAFE
    FAILSAFE --(recovery_cycles consecutive cycles with a valid WheelSpeed)--> NORMAL

In FAILSAFE the ECU commands EcuMode FailSafe, AbsActive 0 and passes the last valid driver demand through;
the vehicle then brakes conventionally from its own driver demand, as a car does with its ABS unit passive.
"""

from __future__ import annotations

import dataclasses

from ecu.typed_config import param


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Timeouts of the sensor supervision, in ECU cycles."""

    sensor_timeout_cycles: int = param(10, ge=1, le=1000,
                                       source="10 ms of lost 1 ms WheelSpeed frames: the wheel-slip time constant")
    recovery_cycles: int = param(20, ge=1, le=10000, source="20 ms of valid frames before regulating again (hysteresis)")
    max_samples_per_cycle: int = param(4, ge=1, le=64, source="bound on the work one cycle does on a burst of frames")


class SensorSupervisor:
    """Counts cycles with and without a valid sensor sample and decides NORMAL / FAILSAFE."""

    __slots__ = ("_timeout", "_recovery", "missing", "valid_run", "failsafe", "entered", "recovered", "started")

    def __init__(self, config: SafetyConfig):
        self._timeout = config.sensor_timeout_cycles
        self._recovery = config.recovery_cycles
        self.missing = 0
        self.valid_run = 0
        self.failsafe = False
        self.entered = 0
        self.recovered = 0
        self.started = False

    def step(self, valid_sample: bool) -> bool:
        """Advance one cycle; True while in FAILSAFE."""
        if valid_sample:
            self.started = True
            self.missing = 0
            self.valid_run += 1
            if self.failsafe and self.valid_run >= self._recovery:
                self.failsafe = False
                self.recovered += 1
        else:
            self.valid_run = 0
            self.missing += 1
            if self.started and not self.failsafe and self.missing > self._timeout:
                self.failsafe = True
                self.entered += 1
        return self.failsafe
