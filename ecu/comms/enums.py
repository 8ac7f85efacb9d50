"""The value tables of the bus contract as Python enums (checked against the DBC by tests/test_dbc_contract.py);
``ecu.comms.codec`` re-exports them."""

from __future__ import annotations

import enum


class EcuMode(enum.IntEnum):
    """``EcuMode`` value table of the DBC (checked against it by tests/test_dbc_contract.py)."""

    PASSIVE = 0
    ACTIVE = 1
    FAIL_SAFE = 2


class FaultFlag(enum.IntFlag):
    """Bits of ``EcuStatus.FaultFlags`` (DBC value table and comment)."""

    NONE = 0
    SENSOR_TIMEOUT = 1
    BAD_FRAMES = 2
    OVERRUN = 4


class WheelFlag(enum.IntFlag):
    """Bits of ``AbsVehicleState.AbsActive`` and ``.SensorFault``: one per wheel (DBC value tables)."""

    NONE = 0
    FL = 1
    FR = 2
    RL = 4
    RR = 8


class DegradedMode(enum.IntEnum):
    """``AbsVehicleState.DegradedMode`` value table of the DBC: the braking function left after lost wheels (a
    sensor's fault or a missing frame)."""

    NORMAL = 0
    REDUCED_ABS = 1
    EBD_ONLY = 2
    NO_FUNCTION = 3
