"""The project's one exception tree: every error this code raises on purpose is an :class:`AbsHilError`.

``except AbsHilError`` catches them all; each subclass also keeps the standard base it always had
(``ValueError`` for bad input, ``RuntimeError`` for a failed operation, python-can's ``can.CanError`` for a bus
that cannot be opened or is lost), so existing ``except ValueError`` / ``except can.CanError`` keep working. This module imports nothing, so
the pure parts (``ecu.core``, ``ecu.typed_config``) may use it; the bus branch lives in ``ecu.comms.errors``.

The tree (where each one lives)::

    AbsHilError
    +-- ConfigError (ValueError)            ecu.typed_config      a typed-config field out of range / unknown
    +-- DbcError (RuntimeError)             ecu.comms.dbc         the CAN database is missing or malformed
    +-- BusError (can.CanError)             ecu.comms.errors      a bus problem the project raises
    |   +-- BusUnavailableError (can.CanInitializationError)  ecu.comms.bus
    |   +-- BusServerError (can.CanInitializationError)       plant_hil.nodes.bus_server
    +-- DescriptionError, ValueOutOfRange (ValueError)  ecu.diag.description
    +-- CalibrationRejected (ValueError)    ecu.diag.calibration
    +-- SecretError (RuntimeError)          ecu.diag.security
    +-- RunError (RuntimeError)             plant_hil.runs.processes (also plant_hil.runs.runner.RunError)
    +-- RigError (RuntimeError)             plant_hil.testing.rig_config (also plant_hil.testing.rig.RigError)
    +-- ReplayError, SignalError (ValueError)  plant_hil.testing.replay / .signals
    +-- PathError (ValueError)              plant_hil.sweep.paths
    +-- DataFileNotFound (FileNotFoundError)  plant_hil.data        neither a file nor a packaged name
    +-- BusLost (RuntimeError)              ecu.runtime           the bus failed under the running ECU
    +-- FrameFormatError (ValueError)       ecu.comms.frame_time  a frame no CAN controller could send
    +-- WireError (OSError)                 ecu.comms.wire        the timed bus's shared wire file is unusable
    +-- ParticipantFailure (AssertionError) plant_hil.testing.watch  a rig participant exited, hung or fell silent
    +-- Inconclusive                        plant_hil.testing.rt_timing  the rig's own timing cannot judge a check
    +-- XcpError (ValueError)               ecu.xcp.protocol      a command the XCP slave answers with ERR

Outside the tree: ``ecu.diag.server._Nrc`` (the server's internal negative-response signal,
never leaves that module). ``tools/vcan_vm.py``'s ``VMError`` is a stdlib-only tool's own.
"""

from __future__ import annotations


class AbsHilError(Exception):
    """Root of every exception this project raises on purpose."""
