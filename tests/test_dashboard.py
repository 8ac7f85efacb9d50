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
from plant_hil.dashboard.blueprint import DTC_LOG_VIEW_NAME, SWITCH_LOG_VIEW_NAME, TIME_SERIES_VIEWS
from plant_hil.dashboard.recorder import (
    BANK_PATH_FMT,
    SERIES,
    SWITCH_EVENTS_PATH,
    TIMELINE,
    DashboardRecorder,
    series_for_column,
)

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
    assert sorted(names) == sorted([n for n, _ in TIME_SERIES_VIEWS] + [SWITCH_LOG_VIEW_NAME, DTC_LOG_VIEW_NAME])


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


def test_spawn_without_display_falls_back_to_file_without_hanging(tmp_path, monkeypatch, caplog):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    t0 = time.monotonic()
    with DashboardRecorder("abs_hil", "nodisplay", tmp_path / "nd.rrd", viewer="spawn") as dash:
        assert dash.viewer_url is None
        dash.log_columns(np.arange(3) * 1e-3, {"slip": np.zeros(3)})
    assert time.monotonic() - t0 < 5.0
    assert "no display" in caplog.text  # a logging warning (plant_hil.dashboard.recorder)
    assert Rrd(tmp_path / "nd.rrd").rows[SERIES["slip"].path] == 3


# --------------------------------------------------------------------------------------------------------------
# Bus listener: replay of a bus log written with the contract's own encoders

BUS_MS = 600  # 0.6 s of bus traffic, one ECU cycle per ms
START_CYCLE = 8150  # the ECU's 13-bit cycle count wraps 42 ms into the log
PREROLL_MS = 30  # braking (plant time 0) starts 30 cycles into the log: the axis must read time since then
SWITCH_MS = ((250, 2), (450, 3))  # (ms into the log, new active model), from model 0
V_EST = {i: 0.1 * (i + 1) for i in range(5)}


def _active_at(k: int) -> int:
    a = 0
    for ms, to in SWITCH_MS:
        if k >= ms:
            a = to
    return a


def write_bus_log(path: Path, t0: float = 1_700_000_000.0, *, preroll_ms: int = PREROLL_MS,
                  jitter_s: float = 0.0, drop_brake_cmd: tuple[int, ...] = (),
                  stall: tuple[int, int] | None = None) -> None:
    """The frames of a lockstep run, in its order: per ms WheelSpeed, BrakeCmd, and every 10 ms EcuStatus,
    EcuModelDebug (rotating 0..4), EcuTiming, then VehicleTruth (from braking start on: plant time 0 at
    ``preroll_ms``). Receive times: k ms plus a small in-cycle offset plus up to ``jitter_s`` of noise;
    ``stall=(k, ms)``: from cycle k on, everything is ``ms`` later (a real-time ECU that skipped ``ms`` deadlines:
    its cycle count goes on where it was)."""
    import can

    from ecu.comms import codec

    rng = np.random.default_rng(3)
    with can.Logger(str(path)) as log:
        for k in range(BUS_MS):
            msgs = [codec.encode_wheel_speed(100.0, 40.0 - k * 0.01, 2000.0 if k >= preroll_ms else 0.0, True, k)]
            if k not in drop_brake_cmd:
                msgs.append(codec.encode_brake_cmd(800.0 + k, k >= 20, 1, k))
            if k % 10 == 0:
                msgs += [codec.encode_ecu_status(0.15, 0.18, 0.9, _active_at(k), 1, 0, 0, 0),
                         codec.encode_ecu_model_debug((k // 10) % 5, V_EST[(k // 10) % 5], 0.01),
                         codec.encode_ecu_timing(30, 40, 1000, START_CYCLE + k)]
                if k >= preroll_ms:
                    msgs.append(codec.encode_plant_truth((k - preroll_ms) * 1e-3, k * 0.04, 0.9, 0.16, 790.0,
                                                         False))
            late = stall[1] * 1e-3 if stall is not None and k >= stall[0] else 0.0
            for n, m in enumerate(msgs):
                m.timestamp = t0 + k * 1e-3 + late + n * 50e-6 + float(rng.uniform(0, jitter_s))
                log.on_message_received(m)


def n_bus_frames(drop: int = 0) -> int:
    n10 = BUS_MS // 10
    return 2 * BUS_MS - drop + 3 * n10 + (BUS_MS - PREROLL_MS) // 10


@pytest.fixture(scope="module")
def bus_replay(tmp_path_factory):
    from plant_hil.dashboard import bus_listener

    d = tmp_path_factory.mktemp("bus")
    write_bus_log(d / "bus.blf", jitter_s=40e-6)
    rrd, listener = bus_listener.replay_log(d / "bus.blf", wheel_radius_m=0.3)
    return {"rrd": rrd, "listener": listener, "read": Rrd(rrd)}


def test_bus_replay_decodes_every_frame(bus_replay):
    lst = bus_replay["listener"]
    assert bus_replay["rrd"].name == "bus.rrd"
    assert lst.rejected == 0 and lst.other_ids == 0
    assert lst.frames == n_bus_frames()


def test_bus_replay_sample_counts_per_entity(bus_replay):
    r = bus_replay["read"]
    n10 = BUS_MS // 10
    n_truth = (BUS_MS - PREROLL_MS) // 10
    expected = {"slip": n10, "mu_hat": n10, "active_model": n10, "ecu_mode": n10, "mu_true": n_truth,
                "torque_applied_nm": n_truth, "wake_lateness_max_us": n10, "exec_time_max_us": n10,
                "torque_cmd_nm": BUS_MS, "abs_active": BUS_MS, "vehicle_speed_mps": BUS_MS,
                "wheel_linear_speed_mps": BUS_MS, "V_adaptive": n10 // 5,
                **{f"V_model_{i}": n10 // 5 for i in range(1, 5)}}
    for col, n in expected.items():
        assert r.rows[SERIES[col].path] == n, col
    assert r.rows[series_for_column("flag_overrun").path] == n10


def test_bus_replay_time_axis_is_time_since_braking_started(bus_replay):
    """ECU frames sit on their exact cycle (through the 8191 -> 0 wrap, despite receive jitter), counted from
    the cycle at which the plant's time was 0."""
    r = bus_replay["read"]
    assert bus_replay["listener"].origin_s == pytest.approx((START_CYCLE + PREROLL_MS) * 1e-3)
    cycles_ns = lambda ks: [round((k - PREROLL_MS) * 1e6) for k in ks]  # noqa: E731
    for col in ("slip", "wake_lateness_max_us", "V_adaptive"):
        t_ns, _ = r.scalars(SERIES[col].path)
        step = 50 if col == "V_adaptive" else 10
        assert list(t_ns) == cycles_ns(range(0, BUS_MS, step)), col
    t_ns, _ = r.scalars(SERIES["torque_cmd_nm"].path)
    assert list(t_ns) == cycles_ns(range(BUS_MS))
    t_ns, v = r.scalars(SERIES["wheel_linear_speed_mps"].path)  # plant frames: by receive time
    assert np.all(np.abs(t_ns - np.array(cycles_ns(range(BUS_MS)))) < 0.2e6)  # just before the cycle's command
    assert v[0] == pytest.approx(100.0 * 0.3)
    t_ns, sim = r.scalars(SERIES["vehicle_time_s"].path)
    assert np.all(np.abs(t_ns / 1e9 - sim) < 0.5e-3)  # plant time and the axis agree


def test_bus_replay_switch_events(bus_replay):
    """Without EcuSwitchEvent frames: from ActiveModel changes, at the status frame; Delta V unknown."""
    r = bus_replay["read"]
    assert r.rows[SWITCH_EVENTS_PATH] == len(SWITCH_MS)
    t_ns, frm = r.column(SWITCH_EVENTS_PATH, "from_model")
    _, to = r.column(SWITCH_EVENTS_PATH, "to_model")
    _, dv = r.column(SWITCH_EVENTS_PATH, "delta_v")
    _, exact = r.column(SWITCH_EVENTS_PATH, "delta_v_exact")
    _, text = r.column(SWITCH_EVENTS_PATH, "TextLog:text")
    prev = 0
    for k, (ms, new) in enumerate(SWITCH_MS):
        assert t_ns[k] == round((ms - PREROLL_MS) * 1e6)
        assert (frm[k][0], to[k][0]) == (prev, new)
        assert math.isnan(dv[k][0]) and exact[k] == [False] and "ΔV=n/a" in text[k][0]
        prev = new


def test_bus_replay_drops_samples_long_before_braking(tmp_path):
    """An ECU idling 300 ms before the vehicle starts: only the last KEEP_BEFORE_BRAKING_S of it is logged."""
    from plant_hil.dashboard import bus_listener

    write_bus_log(tmp_path / "bus.log", preroll_ms=300)
    rrd, lst = bus_listener.replay_log(tmp_path / "bus.log")
    t_ns, _ = Rrd(rrd).scalars(SERIES["torque_cmd_nm"].path)
    keep_ms = round(bus_listener.KEEP_BEFORE_BRAKING_S * 1e3)
    assert t_ns[0] == -keep_ms * 1_000_000 and len(t_ns) == BUS_MS - 300 + keep_ms
    assert lst.batcher.dropped_samples > 0


def test_bus_replay_keeps_exact_cycles_when_brake_commands_are_lost(tmp_path):
    from plant_hil.dashboard import bus_listener

    write_bus_log(tmp_path / "bus.log", drop_brake_cmd=(123, 124, 125))
    rrd, lst = bus_listener.replay_log(tmp_path / "bus.log")
    assert lst.rejected == 1  # the alive-counter check rejects the frame after the gap (and resynchronises)
    r = Rrd(rrd)
    assert r.rows[SERIES["torque_cmd_nm"].path] == BUS_MS - 4
    t_ns, _ = r.scalars(SERIES["torque_cmd_nm"].path)
    expect = [round((k - PREROLL_MS) * 1e6) for k in range(BUS_MS) if k not in (123, 124, 125, 126)]
    assert list(t_ns) == expect
    t_ns, _ = r.scalars(SERIES["slip"].path)
    assert list(t_ns) == [round((k - PREROLL_MS) * 1e6) for k in range(0, BUS_MS, 10)]
    assert lst.clock.reanchored == 0


def test_bus_replay_counts_the_deadlines_a_real_time_ecu_skipped(tmp_path):
    """After a 40 ms stall the ECU's cycle count is 40 behind its clock: the axis must not fall behind."""
    from plant_hil.dashboard import bus_listener

    write_bus_log(tmp_path / "bus.log", jitter_s=40e-6, stall=(200, 40))
    rrd, lst = bus_listener.replay_log(tmp_path / "bus.log")
    assert lst.clock.realtime and lst.clock.skipped == 40
    t_ns, _ = Rrd(rrd).scalars(SERIES["slip"].path)
    ks = list(range(0, BUS_MS, 10))
    late_ms = [0 if k < 200 else 40 for k in ks]
    window_ms = 10 * bus_listener.EcuClock.SKIP_WINDOW  # how long the listener needs to tell a stall
    for k, late, t in zip(ks, late_ms, t_ns):
        if not 200 <= k < 200 + window_ms:
            assert t == round((k - PREROLL_MS + late) * 1e6), k


def test_bus_replay_without_plant_truth_uses_ecu_time(tmp_path):
    from plant_hil.dashboard import bus_listener

    write_bus_log(tmp_path / "bus.log", preroll_ms=BUS_MS)  # the vehicle never starts braking
    rrd, lst = bus_listener.replay_log(tmp_path / "bus.log")
    assert lst.origin_s == 0.0 and "no VehicleTruth" in lst.origin_source
    t_ns, _ = Rrd(rrd).scalars(SERIES["slip"].path)
    assert t_ns[0] == START_CYCLE * 1_000_000


@pytest.mark.skipif("EcuSwitchEvent" not in __import__("ecu.comms.codec", fromlist=["x"]).frame_names(),
                    reason="the DBC has no EcuSwitchEvent frame (switch events come from EcuStatus)")
def test_bus_replay_uses_switch_event_frames(tmp_path):
    """With EcuSwitchEvent frames: exact cycle, from/to and Delta V, even for two switches within 10 ms and a
    switch back to the model already active (which ActiveModel changes cannot show)."""
    import can

    from ecu.comms import codec
    from plant_hil.dashboard import bus_listener

    events = {105: (0, 3, -1e-3), 108: (3, 2, -2e-3), 300: (2, 2, -3e-3)}  # cycle: from, to, Delta V
    sent_at = {105: 105, 108: 115, 300: 300}  # the ECU sends at most one per 10 ms: the second one goes later
    path = tmp_path / "bus.log"
    with can.Logger(str(path)) as log:
        active = 0
        for k in range(BUS_MS):
            msgs = [codec.encode_wheel_speed(100.0, 40.0, 2000.0, True, k), codec.encode_brake_cmd(800.0, 1, 1, k)]
            if k in events:
                active = events[k][1]
            for c, at in sent_at.items():
                if at == k:
                    frm, to, dv = events[c]
                    msgs.append(codec.encode_ecu_switch_event(c, frm, to, sorted(events).index(c) + 1, dv))
            if k % 10 == 0:
                msgs += [codec.encode_ecu_status(0.15, 0.18, 0.9, active, 1, 0, 0, 0),
                         codec.encode_ecu_timing(30, 40, 1000, k),
                         codec.encode_plant_truth(k * 1e-3, 0.0, 0.9, 0.16, 790.0, False)]
            for n, m in enumerate(msgs):
                m.timestamp = 1_700_000_000.0 + k * 1e-3 + n * 50e-6
                log.on_message_received(m)
    rrd, lst = bus_listener.replay_log(path)
    assert lst.event_frames == 3
    r = Rrd(rrd)
    t_ns, frm = r.column(SWITCH_EVENTS_PATH, "from_model")
    _, to = r.column(SWITCH_EVENTS_PATH, "to_model")
    _, dv = r.column(SWITCH_EVENTS_PATH, "delta_v")
    _, exact = r.column(SWITCH_EVENTS_PATH, "delta_v_exact")
    assert list(t_ns) == [k * 1_000_000 for k in events]
    assert [(a[0], b[0]) for a, b in zip(frm, to)] == [(f, t) for f, t, _ in events.values()]
    assert [x[0] for x in dv] == pytest.approx([d for *_, d in events.values()], rel=1e-6)
    assert all(x == [True] for x in exact)


def test_bus_batches_span_at_least_100_ms_of_ecu_time():
    from plant_hil.dashboard.batcher import Batcher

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


@pytest.mark.parametrize("suffix", [".asc", ".log", ".mf4"])
def test_bus_replay_reads_other_log_formats(tmp_path, suffix):
    from plant_hil.dashboard import bus_listener

    write_bus_log(tmp_path / f"bus{suffix}")
    rrd, lst = bus_listener.replay_log(tmp_path / f"bus{suffix}", tmp_path / "x.rrd")
    assert lst.rejected == 0 and lst.frames == n_bus_frames()
    assert Rrd(rrd).rows[SERIES["slip"].path] == BUS_MS // 10


def test_viewer_url_with_nobody_listening_falls_back_to_file(tmp_path, caplog):
    from plant_hil.dashboard.recorder import free_loopback_port

    url = f"rerun+http://127.0.0.1:{free_loopback_port()}/proxy"  # free: nothing listens there
    t0 = time.monotonic()
    with DashboardRecorder("abs_hil", "noviewer", tmp_path / "nv.rrd", viewer=url) as dash:
        assert dash.viewer_url is None
        dash.log_columns(np.arange(3) * 1e-3, {"slip": np.zeros(3)})
    assert time.monotonic() - t0 < 8.0
    assert "no viewer at" in caplog.text  # a logging warning (plant_hil.dashboard.recorder)
    assert Rrd(tmp_path / "nv.rrd").rows[SERIES["slip"].path] == 3
