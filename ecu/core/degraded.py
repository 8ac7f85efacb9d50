"""The degraded modes of the four-channel ABS (``ecu.core.four_channel``, step 2 of its module docstring)."""

from __future__ import annotations

from enum import IntEnum


class Degraded(IntEnum):
    """What is left of the braking functions."""

    NORMAL = 0
    REDUCED_ABS = 1  # one wheel-speed sensor lost: ABS on the others, its wheel copies the other of its axle
    EBD_ONLY = 2
    NO_FUNCTION = 3  # conventional braking (fail-safe)
