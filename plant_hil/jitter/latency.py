"""End-to-end latency of the control loop, per WheelSpeed frame, from the vehicle's per-frame record.

Input: ``VehicleNode.latency_arrays()`` (or the ``latency.npz`` the vehicle process writes): for each sensor
frame produced, CLOCK_MONOTONIC ns of ``produced`` (the vehicle's send call, before any injected sensor-path
delay), ``wire`` (on the bus), ``arrival`` (receive timestamp of the first BrakeCmd whose SensorCounterEcho
names the frame, plus any injected command-path delay), ``applied`` (the vehicle cycle that took that command
into force), and the vehicle period indices ``k_produced`` / ``k_applied``; -1 = never happened.

Figures (all through ``stats.summarize``, nearest-rank percentiles):

* ``end_to_end_arrival``: arrival - produced. Sensor frame sent -> the command computed from it is at the
  plant's bus interface. On the remote bus the receive timestamp is set by the python-can-remote server when
  the ECU's frame enters the shared bus (CLOCK_REALTIME, converted with one offset measured at start), so the
  last server -> vehicle hop (~50-70 us here) is not in it; on SocketCAN it is the kernel's receive time.
* ``end_to_end_applied``: applied - produced. Until the vehicle acts on it: adds the wait for the vehicle's
  next cycle (0..1 period, it drains once per cycle) and the last hop. This is what the physics sees.
* ``sensor_path``: wire - produced (the injected sensor delay plus the vehicle's own send cost).
* ``periods``: k_applied - k_produced, in vehicle periods. In lockstep this is exact: sensor-path delay +
  command-path delay, in whole periods, for every frame answered.
* ``unanswered``: frames no command ever named (dropped on either path, rejected, or superseded before the ECU
  used them, e.g. two frames in one ECU cycle).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from plant_hil.jitter.stats import summarize

__all__ = ["ARRAY_KEYS", "latency_report", "end_to_end_ns"]

ARRAY_KEYS = ("produced_ns", "wire_ns", "arrival_ns", "applied_ns", "k_produced", "k_applied")

DEFINITIONS = {
    "end_to_end_arrival": "BrakeCmd receive timestamp (+ injected command delay) - WheelSpeed send call, per "
                          "sensor frame, matched by SensorCounterEcho; CLOCK_MONOTONIC",
    "end_to_end_applied": "vehicle cycle that took the answering BrakeCmd into force - WheelSpeed send call",
    "sensor_path": "WheelSpeed on the bus - its send call (injected sensor delay + send cost)",
    "periods": "vehicle period index of the command taking effect - period index of the sensor frame",
}


def _arr(arrays: Mapping[str, Any], key: str) -> np.ndarray:
    return np.asarray(arrays[key], dtype=np.int64)


def end_to_end_ns(arrays: Mapping[str, Any], which: str = "arrival") -> np.ndarray:
    """Per answered frame: ``arrival`` or ``applied`` minus ``produced``, ns (int64)."""
    produced = _arr(arrays, "produced_ns")
    t = _arr(arrays, f"{which}_ns")
    ok = (t >= 0) & (produced >= 0) & (_arr(arrays, "k_applied") >= 0)
    return t[ok] - produced[ok]


def latency_report(arrays: Mapping[str, Any], period_ns: int, miss_threshold_ns: int | None = None) -> dict:
    """The ``end_to_end`` block of timing.json / vehicle_report.json (ns; see the module docstring).

    ``miss_threshold_ns``: count end-to-end (arrival) samples above it (e.g. one period); None: no count.
    """
    produced = _arr(arrays, "produced_ns")
    wire = _arr(arrays, "wire_ns")
    k_p = _arr(arrays, "k_produced")
    k_a = _arr(arrays, "k_applied")
    answered = k_a >= 0
    wired = wire >= 0
    n = int(produced.size)
    return {
        "units": "ns",
        "period_ns": int(period_ns),
        "frames_produced": n,
        "frames_on_wire": int(np.count_nonzero(wired)),
        "frames_answered": int(np.count_nonzero(answered)),
        "unanswered": n - int(np.count_nonzero(answered)),
        "definitions": DEFINITIONS,
        "end_to_end_arrival": summarize(end_to_end_ns(arrays, "arrival"), miss_threshold_ns),
        "end_to_end_applied": summarize(end_to_end_ns(arrays, "applied")),
        "sensor_path": summarize(wire[wired] - produced[wired]),
        "periods": summarize(k_a[answered] - k_p[answered]),
    }
