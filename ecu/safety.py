"""Sensor supervision: when the ECU may regulate, and when it must fall back to conventional braking.

State machine (one step per ECU cycle; "valid" = at least one WheelSpeed frame that passed every check of
``ecu.comms.codec`` this cycle and says SensorStatus = Valid)::

    WAITING --(first valid cycle)--> NORMAL                       power-up: passive, no warning, until the
                                                                  sensor speaks
    NORMAL --(more than sensor_timeout_cycles cycles in a row     ABS passive, driver demand passed through,
              without a valid sample)--> FAILSAFE                 EcuMode FailSafe, FaultFlags.SensorTimeout
    FAILSAFE --(recovery_cycles valid cycles, none of the gaps    hysteresis: a sensor that comes back must
                between them longer than recovery_gap_cycles)     stay back before the ABS regulates again
                --> NORMAL

A gap of up to ``recovery_gap_cycles`` empty cycles does not restart the recovery count: the sensor and the
ECU run on different clocks, so a frame that lands just after the ECU's read shows as one empty cycle followed
by one with two frames (phase jitter), which is not a loss. A longer gap does restart it.

Before any of this a frame must pass the receive check (``ecu.rx_guard.GuardedReceiver``): E2E, DBC range,
and plausibility against the last accepted frame (``wheel_speed_plausibility``); a rejected frame moves
nothing, not even the alive-counter check.

In FAILSAFE the ECU commands EcuMode FailSafe, AbsActive 0 and passes the last valid driver demand through;
the vehicle then brakes conventionally from its own driver demand, as a car does with its ABS unit passive.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable, Sequence

from ecu.typed_config import param


class SupervisorState(enum.IntEnum):
    WAITING = 0
    NORMAL = 1
    FAILSAFE = 2


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Timeouts of the sensor supervision, in ECU cycles."""

    sensor_timeout_cycles: int = param(10, ge=1, le=1000,
                                       source="10 ms of lost 1 ms WheelSpeed frames: the wheel-slip time constant")
    recovery_cycles: int = param(20, ge=1, le=10000, source="20 ms of valid frames before regulating again (hysteresis)")
    recovery_gap_cycles: int = param(2, ge=0, le=100,
                                     source="the alive counter's max delta (DBC E2EMaxDeltaCounter 2): phase "
                                            "jitter of up to 2 periods between sensor and ECU is not a loss")
    max_samples_per_cycle: int = param(4, ge=1, le=64, source="bound on the work one cycle does on a burst of frames")
    resync_frames: int = param(3, ge=2, le=15,
                               source="the receive check follows a sender's new alive-counter sequence after 3 "
                                      "frames in sequence (a replay or a forged counter is one frame; see "
                                      "ecu.rx_guard)")
    max_wheel_step_radps: float = param(20.0, gt=0, le=1000.0, unit="rad/s",
                                        source="plausibility per sensor period: 10x this quarter car's fastest "
                                               "wheel deceleration ((2000 N m + mu Fz r) / J ~ 1.7 rad/s per ms)")
    max_speed_step_mps: float = param(1.0, gt=0, le=100.0, unit="m/s",
                                      source="plausibility per sensor period: 1000 m/s^2 at 1 kHz, ~70x mu g")

    def __post_init__(self) -> None:
        if self.recovery_gap_cycles >= self.sensor_timeout_cycles:
            raise ValueError(f"recovery_gap_cycles: < sensor_timeout_cycles ({self.sensor_timeout_cycles}), "
                             f"else a gap that trips the fail-safe would not restart the recovery")


def wheel_speed_plausibility(config: SafetyConfig) -> Callable[[Sequence[float], Sequence[float], int], bool]:
    """Check of a WheelSpeed frame against the last accepted one, ``periods`` sensor periods earlier.

    Rejects what no wheel can do (a jump of more than ``max_wheel_step_radps`` / ``max_speed_step_mps`` per
    period): a babbling node's random payload that passes the 8-bit CRC (1 in 256) and lands in the counter
    window is then still refused, with a margin of 10x and more for every real stop. The brake demand is not
    checked (a driver may stamp on the pedal).
    """
    w_step, v_step = config.max_wheel_step_radps, config.max_speed_step_mps

    def plausible(prev: Sequence[float], new: Sequence[float], periods: int) -> bool:
        return abs(new[0] - prev[0]) <= w_step * periods and abs(new[1] - prev[1]) <= v_step * periods

    return plausible


class SensorSupervisor:
    """Counts cycles with and without a valid sensor sample and decides WAITING / NORMAL / FAILSAFE."""

    __slots__ = ("_timeout", "_recovery", "_gap", "missing", "valid_run", "failsafe", "entered", "recovered",
                 "started")

    def __init__(self, config: SafetyConfig):
        self._timeout = config.sensor_timeout_cycles
        self._recovery = config.recovery_cycles
        self._gap = config.recovery_gap_cycles
        self.missing = 0  # cycles in a row without a valid sample
        self.valid_run = 0  # valid cycles since the last gap longer than recovery_gap_cycles
        self.failsafe = False
        self.entered = 0
        self.recovered = 0
        self.started = False

    @property
    def state(self) -> SupervisorState:
        if self.failsafe:
            return SupervisorState.FAILSAFE
        return SupervisorState.NORMAL if self.started else SupervisorState.WAITING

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
            self.missing += 1
            if self.missing > self._gap:
                self.valid_run = 0
            if self.started and not self.failsafe and self.missing > self._timeout:
                self.failsafe = True
                self.entered += 1
                self.valid_run = 0
        return self.failsafe
