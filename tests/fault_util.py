"""What each injected fault does to a receiver, shared by the quarter car's and the four-wheel rig's tests: a
genuine stream and the injector's copies into one receiver, and the reject counts each kind must cause."""

from __future__ import annotations

from collections.abc import Callable

import can

from ecu.comms import codec
from ecu.comms.codec import RejectReason as R
from plant_hil.faults.config import plan_from_mapping
from plant_hil.faults.injector import Injector

EXPECTED = {  # kind: (extra fields, reject counts per copy sent), on every E2E frame of either vehicle
    "bad_crc": ({}, {"BAD_CRC": 1}),
    "bit_flip": ({"bits": 3}, {"BAD_CRC": 1}),
    "wrong_dlc": ({"dlc": 5}, {"BAD_DLC": 1}),
    "out_of_range": ({}, {"OUT_OF_RANGE": 1, "COUNTER_REPEATED": 1}),
    "skip_counter": ({}, {"COUNTER_SKIPPED": 2}),
    "duplicate": ({}, {"COUNTER_REPEATED": 1}),
    "replay": ({"age_frames": 4}, {"COUNTER_SKIPPED": 2}),
}


def reject_counts(rx: codec.Receiver) -> dict[str, int]:
    return {r.name: rx.reject_counts[r] for r in R if rx.reject_counts[r]}


def drive(plan_table: dict, frame: str, genuine_frame: Callable[[int], can.Message],
          truth_frame: Callable[[int], can.Message], *, vehicle: str | None = None, n: int = 2003):
    """``genuine_frame(k)`` for k < n and the injector's copies of each into one receiver of ``frame``, the sim
    clock on ``truth_frame(k)`` every 10 frames (1 ms a frame); returns (receiver, injector, accepted payloads,
    genuine payloads)."""
    inj = Injector(plan_from_mapping(plan_table, source="<test>"), vehicle)
    rx = codec.Receiver([frame])
    genuine: set[bytes] = set()
    accepted: list[bytes] = []
    t = 0.0
    for k in range(n):
        if k % 10 == 0:
            assert inj.on_frame(truth_frame(k), t) == []  # the clock: no copies of a truth frame
        g = genuine_frame(k)
        genuine.add(bytes(g.data))
        for m in [g, *inj.on_frame(g, t)]:
            if not isinstance(rx.decode(m), R):
                accepted.append(bytes(m.data))
        t += 1e-3
    return rx, inj, accepted, genuine
