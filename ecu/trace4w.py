"""The four-channel ECU's trace (ecu_trace.csv): its columns and the per-cycle rows ``ecu.app4w`` records, in a
preallocated float64 buffer."""

from __future__ import annotations

from typing import Any

#: The four-channel ECU's trace columns: those of the offline run's ECU trace
#: (plant_hil.runs.offline4w.ecu_columns4w, so a bus run's trace.csv has the same columns), then what the
#: application itself saw: its cycle's time, the inputs it handed the core (per wheel _fl _fr _rl _rr).
_WHEELS = ("fl", "fr", "rl", "rr")
SCALAR_COLUMNS = ("reference_speed_mps", "reference_accel_mps2", "accel_offset_mps2", "ebd_active", "ecu_mode",
                  "degraded", "abs_warning_lamp", "ebd_warning_lamp", "anchor_wheel", "inertial_fault")
WHEEL_GROUPS = ("abs_active", "slip_ecu", "mu_hat", "active_model", "radius_scale", "sensor_fault",
                "ecu_pressure_cmd_bar")
APP_SCALAR_COLUMNS = ("ecu_time_s", "ecu_rig_period", "ecu_pedal_pressure_bar", "ecu_inertial_valid",
                      "ecu_inertial_comm_lost")
APP_WHEEL_GROUPS = ("ecu_wheel_speed_radps", "ecu_wheel_valid", "ecu_wheel_received", "ecu_comm_lost")


def trace_columns_4w() -> list[str]:
    """Column names of the four-channel ECU's trace (ecu_trace.csv), in record order."""
    return (list(SCALAR_COLUMNS) + [f"{g}_{w}" for g in WHEEL_GROUPS for w in _WHEELS] + list(APP_SCALAR_COLUMNS)
            + [f"{g}_{w}" for g in APP_WHEEL_GROUPS for w in _WHEELS])


class Trace4W:
    """Per-cycle state of the four-channel ECU in a preallocated float64 buffer (``capacity`` cycles at most)."""

    def __init__(self, capacity: int, populate_rows: int = 40_000) -> None:
        import struct

        import numpy as np

        from ecu.measurement import anonymous_buffer

        self.names = trace_columns_4w()
        self.capacity = capacity
        ncol = len(self.names)
        # on small pages, the first 40 s faulted in now: the pages of rows never recorded are never touched (the
        # capacity is the run's upper bound), and no cycle zeroes a huge page (ecu.measurement.anonymous_buffer)
        self._mm = anonymous_buffer(8 * ncol * capacity, 8 * ncol * populate_rows)
        self._rows = np.frombuffer(self._mm, dtype=np.float64, count=capacity * ncol).reshape(capacity, ncol)
        # one row is one pack_into into the same bytes (native float64, as numpy's), not a numpy item assignment
        # per column
        self._buf = memoryview(self._mm)
        self._pack_row = struct.Struct(f"={ncol}d").pack_into
        self._row_bytes = 8 * ncol
        self.n = 0
        self.switch_events: list[dict[str, Any]] = []

    def record(self, time_s: float, app: Any) -> None:
        """Append one cycle of ``app`` (the ``ecu.app4w.FourWheelEcuApplication``; no-op once full). Every value
        is stored as ``float(value)``: struct's ``d`` converts bools and ints as ``float`` does."""
        k = self.n
        if k >= self.capacity:
            return
        a = app.abs4
        r = a.reference  # what abs4's reference_* / accel_offset / anchor / radius_scale properties read
        self._pack_row(self._buf, k * self._row_bytes,
                       r.speed_mps, r.accel_mps2, r.offset_mps2, a.ebd_active, app.mode,
                       int(a.degraded), a.abs_warning_lamp, a.ebd_warning_lamp, r.anchor_wheel, a.inertial_fault,
                       *a.abs_active, *a.slip, *a.mu_hat, *a.active_model, *r.radius_scale, *a.sensor_fault,
                       *app.pressure_cmd_bar,
                       time_s, app.rig_period, app.pedal_pressure_bar, app.inertial_valid, a.inertial_comm_lost,
                       *app.wheel_speed_radps, *app.wheel_valid, *app.wheel_received, *a.comm_lost)
        self.n = k + 1

    def columns(self) -> dict[str, Any]:
        return {name: self._rows[:self.n, i].copy() for i, name in enumerate(self.names)}

    def close(self) -> None:
        """Nothing to release (the buffer is in memory)."""
