"""The bus branch of the project's error tree: a project error that is also python-can's ``can.CanError``."""

from __future__ import annotations

import can
from can.exceptions import CanInitializationError

from ecu.errors import AbsHilError


class BusError(AbsHilError, can.CanError):
    """A bus problem raised by this project: ``except can.CanError`` and ``except AbsHilError`` both catch it."""


class BusUnavailableError(BusError, CanInitializationError):
    """The requested bus cannot be opened; the message says which one and what to do."""
