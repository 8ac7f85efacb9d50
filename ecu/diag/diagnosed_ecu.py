"""What the diagnostic node (and the XCP slave it carries) needs of the ECU application it is attached to.

Both applications are one (``ecu.app.EcuApplication``, ``ecu.app4w.FourWheelEcuApplication``); the node knows
them only through this Protocol, so ``ecu.diag`` imports nothing of the application that imports it.
"""

from __future__ import annotations

from typing import Protocol

from ecu.config import ControllerConfig
from ecu.core.controller import AbsController, EcuMode
from ecu.rx_guard import GuardedReceiver
from ecu.safety import SensorSupervisor


class DiagnosedEcu(Protocol):
    """The ECU application as the diagnostic node reads and reconfigures it."""

    config: ControllerConfig
    cycle_count: int
    overruns: int  # cycles that overran their period
    sensor_invalid: int  # accepted sensor frames that flagged a sensor invalid
    receiver: GuardedReceiver
    supervisor: SensorSupervisor

    @property
    def ctrl(self) -> AbsController:
        """The controller (the four-channel ECU: its first channel's)."""

    @property
    def mode(self) -> EcuMode: ...

    @property
    def vehicle_speed_mps(self) -> float:
        """The speed the ECU works with (the reference speed of the last valid sample)."""

    def reconfigure(self, config: ControllerConfig) -> None:
        """Take a new calibration between two cycles (the controller rebuilt with its state carried over)."""
