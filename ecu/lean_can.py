"""Import python-can without its MF4 classes, for the processes that never write or read MF4 (ECU, vehicle, CLI).

python-can 4.6 imports asammdf (and with it pandas) in ``import can`` whenever asammdf is installed, to offer
``can.MF4Writer`` / ``can.MF4Reader``: ~0.5 s more for every process that imports ``can`` here (0.10 -> 0.60 s,
``python -X importtime -c "import can"``), which doubled a 1 s lockstep run's wall time (three processes start).
Importing this module first makes that ``import asammdf`` fail inside ``import can`` only: python-can then
leaves its MF4 classes unusable in this process, and ``import asammdf`` works afterwards as usual.
``plant_hil.can_logs`` gives a process that imported this one python-can's MF4 classes back when it needs them
(the bus recorder writing ``bus.mf4``, the CLI reading one).

Nothing happens when ``can`` is already imported.
"""

from __future__ import annotations

import sys


def import_can_without_mf4() -> None:
    """``import can`` with python-can's optional asammdf import failing (see the module doc)."""
    if "can" in sys.modules:
        return
    had = "asammdf" in sys.modules
    if not had:
        sys.modules["asammdf"] = None  # type: ignore[assignment]  # an import of it raises ImportError
    try:
        import can  # noqa: F401 - the point: python-can imported now, without asammdf
    finally:
        if not had and sys.modules.get("asammdf", 0) is None:
            del sys.modules["asammdf"]


import_can_without_mf4()
