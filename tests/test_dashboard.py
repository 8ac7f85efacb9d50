"""Dashboard recording: build it from a synthetic run, read the .rrd back, check every entity and event.

No viewer and no network: recordings go to files only (the "spawn" case checks that a missing display falls back
to the file without starting anything).
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from plant_hil.dashboard import from_trace
from plant_hil.dashboard.blueprint import SWITCH_LOG_VIEW_NAME, TIME_SERIES_VIEWS
from plant_hil.dashboard.recorder import (BANK_PATH_FMT, SERIES, SWITCH_EVENTS_PATH, TIMELINE, DashboardRecorder,
                                          series_for_column)

DURATION_S = 1.5
N_ROWS = 1500  # DURATION_S at 1 ms
BATCH_ROWS = 400  # -> 4 send_columns batches per column (400, 400, 400, 300)
N_BATCHES = 4
CONTRACT_COLUMNS = from_trace.TRACE_COLUMNS[1:] + from_trace.TIMING_COLUMNS


class Rrd:
    """What an .rrd holds, per entity: temporal row counts, static entities, record batches."""

    def __init__(self, path: Path) -> None:
        reader = RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.rows: Counter[str] = Counter()
        self.static: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        self.batches: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        for chunk in reader.stream():
            p = str(chunk.entity_path)
            if chunk.is_static:
                self.static[p].append(chunk.to_record_batch())
            else:
                self.rows[p] += chunk.num_rows
                self.batches[p].append(chunk.to_record_batch())
        self.view_names: list[str] = []
        if self.blueprints:
            for chunk in reader.stream(store=self.blueprints[0]):
                rb = chunk.to_record_batch()
                if "ViewBlueprint:display_name" in rb.schema.names:
                    self.view_names += [v[0] for v in rb.column("ViewBlueprint:display_name").to_pylist()]

    def column(self, path: str, name: str) -> tuple[np.ndarray, list]:
        """(ecu_time [ns], values) of one component, sorted by time."""
        t, v = [], []
        for rb in self.batches[path]:
            t += rb.column(TIMELINE).cast(pa.int64()).to_pylist()
            v += rb.column(name).to_pylist()
        order = np.argsort(np.array(t), kind="stable")
        return np.array(t)[order], [v[i] for i in order]

    def scalars(self, path: str) -> tuple[np.ndarray, np.ndarray]:
        t, v = self.column(path, "Scalars:scalars")
        return t, np.array([x[0] if x else np.nan for x in v], dtype=float)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    summary = from_trace.write_synthetic_run(d, duration_s=DURATION_S)
    rrd = from_trace.build_recording(d, batch_rows=BATCH_ROWS)
    time_s, cols = from_trace.load_trace(d)
    return {"dir": d, "summary": summary, "rrd": rrd, "time_s": time_s, "cols": cols, "read": Rrd(rrd)}


def test_synthetic_run_has_the_contract_columns(run):
    header = (run["dir"] / "trace.csv").read_text().splitlines()[0].split(",")
    assert header == list(from_trace.TRACE_COLUMNS + from_trace.TIMING_COLUMNS)
    assert len(run["time_s"]) == N_ROWS
    assert json.loads((run["dir"] / "summary.json").read_text())["model_bank_mu"] == [0.2, 0.5, 0.7, 0.9]


def test_rrd_is_written_with_one_recording_and_the_default_blueprint(run):
    r = run["read"]
    assert run["rrd"] == run["dir"] / "dashboard.rrd"
    assert len(r.recordings) == 1
    assert r.recordings[0].application_id == "abs_hil"
    assert len(r.blueprints) == 1


def test_every_contract_column_has_one_sample_per_control_cycle(run):
    r = run["read"]
    for col in CONTRACT_COLUMNS:
        assert r.rows[SERIES[col].path] == N_ROWS, col


def test_values_and_times_round_trip_per_entity(run):
    """Catches a column mapped to the wrong entity (counts alone would not)."""
    r = run["read"]
    expect_t_ns = np.round(run["time_s"] * 1e9).astype(np.int64)
    for col in CONTRACT_COLUMNS:
        t_ns, v = r.scalars(SERIES[col].path)
        np.testing.assert_array_equal(t_ns, expect_t_ns, err_msg=col)
        np.testing.assert_allclose(v, run["cols"][col], rtol=0, atol=0, equal_nan=True, err_msg=col)


def test_not_excited_lyapunov_values_stay_nan(run):
    _, v = run["read"].scalars(SERIES["V_model_3"].path)
    assert np.isnan(v[:20]).all() and np.isfinite(v[20:]).all()


def test_timeline_is_an_ecu_time_duration(run):
    rb = run["read"].batches[SERIES["slip"].path][0]
    assert pa.types.is_duration(rb.schema.field(TIMELINE).type)


def test_each_series_is_styled_once_as_static(run):
    r = run["read"]
    for col in CONTRACT_COLUMNS:
        s = SERIES[col]
        static = r.static[s.path]
        assert len(static) == 1, col
        rb = static[0]
        assert rb.column("SeriesLines:names").to_pylist() == [[s.label]], col
        assert ("SeriesLines:interpolation_mode" in rb.schema.names) == s.step, col


def test_model_bank_reference_lines(run):
    r = run["read"]
    for i, mu in enumerate(run["summary"]["model_bank_mu"], start=1):
        path = BANK_PATH_FMT.format(index=i)
        assert r.rows[path] == N_BATCHES + 1, path  # first batch start, then every batch end
        t_ns, v = r.scalars(path)
        assert np.all(v == mu)
        assert t_ns[0] == 0 and t_ns[-1] == round(run["time_s"][-1] * 1e9)


def test_switch_events_match_summary(run):
    r = run["read"]
    expected = run["summary"]["switch_events"]
    assert len(expected) == 3
    assert r.rows[SWITCH_EVENTS_PATH] == len(expected)
    t_ns, frm = r.column(SWITCH_EVENTS_PATH, "from_model")
    _, to = r.column(SWITCH_EVENTS_PATH, "to_model")
    _, dv = r.column(SWITCH_EVENTS_PATH, "delta_v")
    _, text = r.column(SWITCH_EVENTS_PATH, "TextLog:text")
    for k, e in enumerate(expected):
        assert t_ns[k] == round(e["time_s"] * 1e9)
        assert frm[k] == [e["from"]] and to[k] == [e["to"]]
        assert math.isclose(dv[k][0], e["delta_v"], rel_tol=1e-12)
        assert f"ΔV={e['delta_v']:+.4g}" in text[k][0]
    # The summary's `switches` list says the same thing.
    assert [[t / 1e9, x[0]] for t, x in zip(t_ns, to)] == run["summary"]["switches"]


def test_blueprint_has_every_view(run):
    names = run["read"].view_names
    assert sorted(names) == sorted([n for n, _ in TIME_SERIES_VIEWS] + [SWITCH_LOG_VIEW_NAME])


def test_run_without_timing_columns_and_without_switch_events(tmp_path):
    from_trace.write_synthetic_run(tmp_path, duration_s=0.3, with_timing=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    del summary["switch_events"]  # older summaries: only [time_s, model_index]
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    r = Rrd(from_trace.build_recording(tmp_path))
    assert r.rows[SERIES["slip"].path] == 300
    for col in from_trace.TIMING_COLUMNS:
        assert r.rows[SERIES[col].path] == 0, col
    _, frm = r.column(SWITCH_EVENTS_PATH, "from_model")
    _, to = r.column(SWITCH_EVENTS_PATH, "to_model")
    _, dv = r.column(SWITCH_EVENTS_PATH, "delta_v")
    assert [x[0] for x in to] == [s[1] for s in summary["switches"]]
    assert [x[0] for x in frm] == [0] + [s[1] for s in summary["switches"][:-1]]
    assert all(math.isnan(x[0]) for x in dv)


def test_live_style_batches_and_flag_columns(tmp_path):
    """Bus-style use: small batches per frame type, extra flag_* columns under /flags."""
    path = tmp_path / "live.rrd"
    with DashboardRecorder("abs_hil", "live", path) as dash:
        for b in range(5):  # 5 batches of 100 ms at the 10 ms frame cadence
            t = 0.1 * b + 0.01 * np.arange(10)
            dash.log_columns(t, {"slip": np.full(10, 0.1), "flag_sensor_timeout": np.zeros(10)})
        dash.log_switch(0.25, 0, 2, float("nan"))
        dash.log_switch(0.35, 2, 3, -0.5)
    r = Rrd(path)
    assert r.rows[SERIES["slip"].path] == 50
    assert r.rows[series_for_column("flag_sensor_timeout").path] == 50
    assert series_for_column("flag_sensor_timeout").path == "/flags/sensor_timeout"
    assert r.rows[BANK_PATH_FMT.format(index=1)] == 6
    _, text = r.column(SWITCH_EVENTS_PATH, "TextLog:text")
    assert text[0][0] == "adaptive -> M2 (μ_H 0.5)  ΔV=n/a"
    assert text[1][0] == "M2 (μ_H 0.5) -> M3 (μ_H 0.7)  ΔV=-0.5"


def test_bad_input_is_reported(tmp_path):
    with DashboardRecorder("abs_hil", "bad", tmp_path / "bad.rrd") as dash:
        with pytest.raises(ValueError, match="'slip' has 3 values, time_s has 2"):
            dash.log_columns(np.array([0.0, 0.001]), {"slip": np.zeros(3)})
        with pytest.raises(ValueError, match="NaN"):
            dash.log_columns(np.array([0.0, np.nan]), {"slip": np.zeros(2)})
        with pytest.warns(UserWarning, match="'no_such_column'"):
            dash.log_columns(np.array([0.0]), {"no_such_column": np.zeros(1)})
    with pytest.raises(ValueError, match="viewer="):
        DashboardRecorder("abs_hil", "bad", tmp_path / "bad2.rrd", viewer="http://example.invalid")
    with pytest.raises(RuntimeError, match="closed"):
        dash.log_switch(0.0, 0, 1, 0.0)


def test_trace_errors_name_file_and_line(tmp_path):
    (tmp_path / "trace.csv").write_text("time_s,slip\n0.0,0.1\n0.001,abc\n")
    with pytest.raises(ValueError, match=r"trace.csv:3: not a number"):
        from_trace.load_trace(tmp_path)
    (tmp_path / "trace.csv").write_text("slip,time_s\n0.1,0.0\n")
    with pytest.raises(ValueError, match="expected 'time_s'"):
        from_trace.load_trace(tmp_path)


def test_spawn_without_display_falls_back_to_file_without_hanging(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    t0 = time.monotonic()
    with DashboardRecorder("abs_hil", "nodisplay", tmp_path / "nd.rrd", viewer="spawn") as dash:
        assert dash.viewer_url is None
        dash.log_columns(np.arange(3) * 1e-3, {"slip": np.zeros(3)})
    assert time.monotonic() - t0 < 5.0
    assert "no display" in capsys.readouterr().err
    assert Rrd(tmp_path / "nd.rrd").rows[SERIES["slip"].path] == 3


# --------------------------------------------------------------------------------------------------------------
# Bus listener: replay of a bus log written with the contract's own encoders

BUS_MS = 600  # 0.6 s of bus traffic
START_CYCLE = 8150  # the ECU's 13-bit cycle count wraps 42 ms into the log
SWITCH_MS = ((250, 2), (450, 3))  # (ms into the log, new active model), from model 0
V_EST = {i: 0.1 * (i + 1) for i in range(5)}


def _active_at(k: int) -> int:
    a = 0
    for ms, to in SWITCH_MS:
        if k >= ms:
            a = to
    return a


def write_bus_log(path: Path, t0: float = 1_700_000_000.0) -> None:
    """1 ms frames (WheelSpeed, BrakeCmd) and 10 ms frames (EcuStatus before EcuTiming, EcuModelDebug
    rotating 0..4, PlantTruth), timestamps exact."""
    import can

    from ecu.comms import codec

    with can.Logger(str(path)) as log:
        for k in range(BUS_MS):
            t = t0 + k * 1e-3
            msgs = [codec.encode_wheel_speed(100.0, 40.0 - k * 0.01, 2000.0, True, k),
                    codec.encode_brake_cmd(800.0 + k, k >= 20, 1, k)]
            if k % 10 == 0:
                msgs += [codec.encode_ecu_status(0.15, 0.18, 0.9, _active_at(k), 1, 0, 0, 0),
                         codec.encode_ecu_timing(30, 40, 1000, START_CYCLE + k),
                         codec.encode_ecu_model_debug((k // 10) % 5, V_EST[(k // 10) % 5], 0.01),
                         codec.encode_plant_truth(k * 1e-3, k * 0.04, 0.9, 0.16, 790.0, False)]
            for m in msgs:
                m.timestamp = t
                log.on_message_received(m)


@pytest.fixture(scope="module")
def bus_replay(tmp_path_factory):
    from plant_hil.dashboard import bus_listener

    d = tmp_path_factory.mktemp("bus")
    write_bus_log(d / "bus.blf")
    rrd, listener = bus_listener.replay_log(d / "bus.blf", wheel_radius_m=0.3)
    return {"rrd": rrd, "listener": listener, "read": Rrd(rrd)}


def test_bus_replay_decodes_every_frame(bus_replay):
    lst = bus_replay["listener"]
    assert bus_replay["rrd"].name == "bus.rrd"
    assert lst.rejected == 0 and lst.other_ids == 0
    assert lst.frames == 2 * BUS_MS + 4 * (BUS_MS // 10)


def test_bus_replay_sample_counts_per_entity(bus_replay):
    r = bus_replay["read"]
    n10 = BUS_MS // 10
    expected = {"slip": n10, "mu_hat": n10, "active_model": n10, "ecu_mode": n10, "mu_true": n10,
                "torque_applied_nm": n10, "wake_lateness_max_us": n10, "exec_time_max_us": n10,
                "torque_cmd_nm": BUS_MS, "abs_active": BUS_MS, "vehicle_speed_mps": BUS_MS,
                "wheel_linear_speed_mps": BUS_MS, "V_adaptive": n10 // 5,
                **{f"V_model_{i}": n10 // 5 for i in range(1, 5)}}
    for col, n in expected.items():
        assert r.rows[SERIES[col].path] == n, col
    assert r.rows[series_for_column("flag_overrun").path] == n10


def test_bus_replay_uses_unwrapped_ecu_time(bus_replay):
    r = bus_replay["read"]
    t_ns, _ = r.scalars(SERIES["slip"].path)
    expect = [round((START_CYCLE + k) * 1e6) for k in range(0, BUS_MS, 10)]  # 1 ms per cycle, in ns
    assert list(t_ns) == expect  # continuous through the 8191 -> 0 wrap
    t_ns, v = r.scalars(SERIES["wheel_linear_speed_mps"].path)
    assert abs(t_ns[1] - (START_CYCLE + 1) * 1e6) < 1e3  # 1 ms frames placed by the EcuTiming offset
    assert v[0] == pytest.approx(100.0 * 0.3)


def test_bus_replay_switch_events(bus_replay):
    r = bus_replay["read"]
    assert r.rows[SWITCH_EVENTS_PATH] == len(SWITCH_MS)
    t_ns, frm = r.column(SWITCH_EVENTS_PATH, "from_model")
    _, to = r.column(SWITCH_EVENTS_PATH, "to_model")
    _, dv = r.column(SWITCH_EVENTS_PATH, "delta_v")
    prev = 0
    for k, (ms, new) in enumerate(SWITCH_MS):
        assert t_ns[k] == round((START_CYCLE + ms) * 1e6)
        assert (frm[k][0], to[k][0]) == (prev, new)
        assert dv[k][0] == pytest.approx(V_EST[new] - V_EST[prev], rel=1e-6)
        prev = new


def test_bus_batches_span_at_least_100_ms_of_ecu_time():
    from plant_hil.dashboard.bus_listener import Batcher

    class Sink:
        def __init__(self):
            self.calls = []

        def log_columns(self, t, cols):
            self.calls.append((len(self.calls), t))

        def log_switches(self, ev):
            pass

    sink = Sink()
    b = Batcher(sink)
    spans = []
    for k in range(1000):  # 1 s at 1 ms
        b.add("x", k * 1e-3, {"slip": 0.1})
        if b.due():
            start = len(sink.calls)
            b.flush()
            t = np.concatenate([c[1] for c in sink.calls[start:]])
            spans.append(t.max() - t.min())
    assert len(spans) == 9 and min(spans) >= 0.1 - 1e-12
    with pytest.raises(ValueError, match="0.1"):
        Batcher(sink, min_batch_s=0.05)


@pytest.mark.parametrize("suffix", [".asc", ".log"])
def test_bus_replay_reads_other_log_formats(tmp_path, suffix):
    from plant_hil.dashboard import bus_listener

    write_bus_log(tmp_path / f"bus{suffix}")
    rrd, lst = bus_listener.replay_log(tmp_path / f"bus{suffix}", tmp_path / "x.rrd")
    assert lst.rejected == 0 and lst.frames == 2 * BUS_MS + 4 * (BUS_MS // 10)
    assert Rrd(rrd).rows[SERIES["slip"].path] == BUS_MS // 10
