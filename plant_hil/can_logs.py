"""python-can's log readers and MF4 classes in a process that imported python-can lean (``ecu.lean_can``).

``log_reader(path)`` is ``can.LogReader(path)`` (a reader chosen by the suffix: .log, .asc, .blf, .mf4, .trc, ...)
that first gives python-can its MF4 classes back for an ``.mf4`` file (``enable_can_mf4``).
"""

from __future__ import annotations

import importlib
import os

import can
import can.io.mf4 as can_mf4


def enable_can_mf4() -> None:
    """python-can's MF4 classes usable in this process, also after ``ecu.lean_can`` imported python-can without
    them: its ``can.io.mf4`` is executed again, now with asammdf (the classes that ``can.MF4Writer`` and
    ``can.LogReader`` hold look their names up in it; ImportError where asammdf is not installed)."""
    if can_mf4.asammdf is None:
        import asammdf  # noqa: F401 - ImportError here names the missing package

        importlib.reload(can_mf4)


def log_reader(path: str | os.PathLike[str]) -> can.LogReader:
    """``can.LogReader(path)``, with python-can's MF4 reader usable for an ``.mf4`` file."""
    if str(path).lower().endswith(".mf4"):
        enable_can_mf4()
    return can.LogReader(str(path))
