"""DAQ lists set up on an ECU's XCP slave in one process, without the protocol: for tests and benches that drive
``ecu.xcp.daq`` directly (a master on the bus asks the same through FREE_DAQ .. START_STOP_DAQ_LIST)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ecu.xcp.protocol import MODE_TIMESTAMP


def program_daq(daq: Any, odts: Sequence[Sequence[Sequence[Any]]]) -> None:
    """Free the slave's DAQ lists, then list ``i`` of ``odts`` on event ``i`` with timestamps, prescaler 1,
    started: ``odts[i][j]`` are the measurements (``.size``, ``.address``) of ODT ``j`` of list ``i``, in the
    order of FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY, SET_DAQ_PTR + WRITE_DAQ, SET_DAQ_LIST_MODE and
    START_STOP_DAQ_LIST."""
    daq.free()
    daq.alloc_daq(len(odts))
    for i, lst in enumerate(odts):
        daq.alloc_odt(i, len(lst))
    for i, lst in enumerate(odts):
        for j, entries in enumerate(lst):
            daq.alloc_entries(i, j, len(entries))
    for i, lst in enumerate(odts):
        for j, entries in enumerate(lst):
            daq.set_ptr(i, j, 0)
            for m in entries:
                daq.write(0xFF, m.size, 0, m.address)
        daq.set_mode(MODE_TIMESTAMP, i, i, 1, 0)
    for i in range(len(odts)):
        daq.start_stop(1, i)
