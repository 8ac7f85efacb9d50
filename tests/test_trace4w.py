"""The four-channel ECU's trace row (ecu.app4w.Trace4W): every column holds ``float`` of the value it names,
whatever its type (float, bool, int, IntEnum), in the column order of ``trace_columns_4w``."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ecu.app4w import APP_SCALAR_COLUMNS, SCALAR_COLUMNS, Trace4W
from ecu.build4w import build_four_wheel_ecu, load_four_wheel_ecu_config
from ecu.core.four_channel import Degraded

_APP_SCALARS = ("time_s", "rig_period", "pedal_pressure_bar", "inertial_valid", "inertial_comm_lost")
_CORE_WHEELS = ("abs_active", "slip", "mu_hat", "active_model", "radius_scale", "sensor_fault")


def _expected_row(time_s, app) -> list[float]:
    """The row as the column names say, one ``float`` per column (the reference of the packed row)."""
    a = app.abs4
    scalars = {"reference_speed_mps": a.reference_speed_mps, "reference_accel_mps2": a.reference_accel_mps2,
               "accel_offset_mps2": a.accel_offset_mps2, "ebd_active": a.ebd_active, "ecu_mode": app.mode,
               "degraded": int(a.degraded), "abs_warning_lamp": a.abs_warning_lamp,
               "ebd_warning_lamp": a.ebd_warning_lamp, "anchor_wheel": a.anchor_wheel,
               "inertial_fault": a.inertial_fault}
    row = [float(scalars[n]) for n in SCALAR_COLUMNS]
    for group in (*(getattr(a, g) for g in _CORE_WHEELS), app.pressure_cmd_bar):
        row += [float(group[i]) for i in range(4)]
    app_values = {"time_s": time_s, "rig_period": app.rig_period, "pedal_pressure_bar": app.pedal_pressure_bar,
                  "inertial_valid": app.inertial_valid, "inertial_comm_lost": a.inertial_comm_lost}
    assert len(APP_SCALAR_COLUMNS) == len(_APP_SCALARS)
    row += [float(app_values[n]) for n in _APP_SCALARS]
    for group in (app.wheel_speed_radps, app.wheel_valid, app.wheel_received, a.comm_lost):
        row += [float(group[i]) for i in range(4)]
    return row


def test_each_column_holds_float_of_its_value_in_column_order():
    app = build_four_wheel_ecu(load_four_wheel_ecu_config(None), "acm", trace_capacity=3)
    trace = app.trace
    assert isinstance(trace, Trace4W)
    a = app.abs4
    rows = []
    for k in range(2):  # distinct values in every column, of every type the columns hold
        for i in range(4):
            a.slip[i] = 0.1 * i + k + 0.01
            a.mu_hat[i] = -0.3 * i - k
            a.active_model[i] = i + k
            a.abs_active[i] = (i + k) % 2 == 0
            a.sensor_fault[i] = (i + k) % 2 == 1
            app.pressure_cmd_bar[i] = 10.5 * i + k
            app.wheel_speed_radps[i] = 100.0 / 3.0 + i + k
            app.wheel_valid[i] = i != k
            app.wheel_received[i] = i != k + 1
            a.comm_lost[i] = i == k + 2
        a.ebd_active = k == 0
        a.degraded = Degraded(k + 1)
        a.abs_warning_lamp, a.ebd_warning_lamp, a.inertial_fault = k == 1, k == 0, k == 1
        a.inertial_comm_lost = k == 0
        app.pedal_pressure_bar = 55.25 + k
        t = 0.001 * (k + 7)
        trace.record(t, app)
        rows.append(_expected_row(t, app))
    cols = trace.columns()
    assert list(cols) == trace.names and trace.n == 2
    for k, want in enumerate(rows):
        got = [float(cols[n][k]) for n in trace.names]
        assert len(got) == len(want)
        for name, g, w in zip(trace.names, got, want):
            assert g == w or (math.isnan(g) and math.isnan(w)), (k, name, g, w)


def test_a_full_trace_records_no_more_rows():
    app = build_four_wheel_ecu(load_four_wheel_ecu_config(None), "acm", trace_capacity=2)
    for k in range(5):
        app.trace.record(0.001 * k, app)
    assert app.trace.n == 2
    assert list(app.trace.columns()["ecu_time_s"]) == [0.0, 0.001]


def _smaps_entry(addr: int) -> dict[str, str]:
    with open("/proc/self/smaps") as fh:
        lines = fh.read().splitlines()
    for i, line in enumerate(lines):
        head = line.split()[0]
        if "-" in head and not head.endswith(":"):
            lo, hi = (int(x, 16) for x in head.split("-"))
            if lo <= addr < hi:
                entry = {}
                for rest in lines[i + 1:]:
                    if "-" in rest.split()[0] and not rest.split()[0].endswith(":"):
                        break
                    k, _, v = rest.partition(":")
                    entry[k.strip()] = v.strip()
                return entry
    raise AssertionError(f"no mapping holds {addr:#x}")


_THP = Path("/sys/kernel/mm/transparent_hugepage/enabled")


@pytest.mark.skipif(not _THP.exists() or "[never]" in _THP.read_text(),
                    reason="no transparent huge pages here: every buffer is on small pages")
def test_the_four_wheel_trace_rows_are_on_small_pages_and_the_first_ones_faulted_in():
    """Where THP serves numpy's large arrays, an array's first write into each 2 MiB zeroes a huge page in the
    cycle (2-4 ms in the ECU's loop): the trace's rows are in a mapping that is not THP-eligible, and the rows it
    populates are resident."""
    import numpy as np

    from ecu.app4w import Trace4W

    big = np.empty((20_000, 50))  # numpy's own large allocation, for contrast: advised for huge pages
    big_entry = _smaps_entry(big[10_000].ctypes.data)  # (the kernel splits off the unaligned start of it)
    tr = Trace4W(20_000, populate_rows=10_000)
    entry = _smaps_entry(tr._rows[10_000].ctypes.data)
    assert entry["THPeligible"] == "0", (entry, big_entry.get("THPeligible"))
    assert int(entry["Rss"].split()[0]) * 1024 >= 10_000 * tr._row_bytes, entry
