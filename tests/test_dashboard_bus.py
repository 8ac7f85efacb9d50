"""End to end: a short paper-like run, lockstep over the remote bus, with the dashboard as its own participant.

The .rrd it writes is read back (rerun.chunk.RrdReader): every dashboard entity is there with the number of
samples the bus carried (from the ECU's and the vehicle's own frame counts), on the axis of summary.json (time
since braking started), and the switching events are those of summary.json. Replaying the run's bus log
(`abs-hil dashboard --from-log`) builds the same recording; `abs-hil view DIR --viewer none` finds it.
No viewer is started (file sink only), so this needs no display and no Vulkan.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from test_dashboard import Rrd

from plant_hil.dashboard.recorder import BANK_PATH_FMT, SERIES, SWITCH_EVENTS_PATH, series_for_column

pytestmark = pytest.mark.slow

STATUS_PERIOD_S = 0.010  # EcuStatus cycle time (dbc/abs.dbc)

# The paper scenario with the road pattern compressed: 0.9, 0.2 from 0.3 s, 0.9 from 1.0 s; 1.5 s of braking.
SHORT_PAPER = """\
name = "paper_short"
description = "the paper scenario compressed for tests: dry 0.9, wet-icy 0.2 on [0.3, 1.0) s, dry 0.9"

[run]
initial_speed_mps = 40.0
window_s = 1.5
max_time_s = 1.5

[road]
by = "time"

[[road.segments]]
start = 0.0
mu_peak = 0.9
surface = "dry"

[[road.segments]]
start = 0.3
mu_peak = 0.2
surface = "dry"

[[road.segments]]
start = 1.0
mu_peak = 0.9
surface = "dry"
"""


@pytest.fixture(scope="module")
def bus_run(tmp_path_factory):
    from plant_hil.runs.runner import RunOptions, run

    d = tmp_path_factory.mktemp("dash_bus")
    scenario = d / "paper_short.toml"
    scenario.write_text(SHORT_PAPER)
    out = d / "run"
    summary = run(RunOptions(scenario_path=scenario, out=out, mode="lockstep", bus="remote", dashboard=True,
                             figures=False, progress=False, timeout_s=240.0))
    ecu = json.loads((out / "ecu" / "ecu_report.json").read_text())
    plant = json.loads((out / "vehicle" / "vehicle_report.json").read_text())
    return {"out": out, "summary": summary, "ecu": ecu, "plant": plant, "read": Rrd(out / "dashboard.rrd")}


def expected_rows(bus_run) -> dict[str, int]:
    """Samples per dashboard column: one per frame that carries it (the nodes' own counts)."""
    from ecu.app import periodic_schedule

    cycles = bus_run["ecu"]["counters"]["cycles"]  # one BrakeCmd per ECU cycle
    sched = periodic_schedule(0.001)  # each status frame in the cycles k with k % every == offset
    due = {name: [k for k in range(cycles) if k % every == at] for name, (every, at) in sched.items()}
    n_debug = len(due["EcuModelDebug"])
    debug_of = [sum(1 for j in range(n_debug) if j % 5 == i) for i in range(5)]  # ModelIndex rotates 0..4
    frames = bus_run["plant"]["frames"]
    n_status, n_truth, n_wheel = len(due["EcuStatus"]), frames["truth_sent"], frames["wheel_speed_sent"]
    rows = {c: n_status for c in ("slip", "slip_target", "mu_hat", "active_model", "ecu_mode", "flag_sensor_timeout",
                                  "flag_bad_frames", "flag_overrun", "loop_overruns", "rejected_frames")}
    rows.update({c: len(due["EcuTiming"]) for c in ("wake_lateness_max_us", "exec_time_max_us")})
    rows.update({c: cycles for c in ("torque_cmd_nm", "abs_active")})
    rows.update({c: n_truth for c in ("mu_true", "torque_applied_nm", "slip_true", "distance_m")})
    rows.update({c: n_wheel for c in ("vehicle_speed_mps", "wheel_linear_speed_mps", "flag_sensor_invalid")})
    rows["V_adaptive"] = debug_of[0]
    rows.update({f"V_model_{i}": debug_of[i] for i in range(1, 5)})
    return rows


def test_run_is_lockstep_and_switches(bus_run):
    s = bus_run["summary"]
    assert s["run_mode"] == "lockstep" and s["fallback_periods"] == 0
    assert len(s["switch_events"]) >= 2, "the compressed paper road must make the controller switch (once per change)"
    assert bus_run["ecu"]["counters"]["cycles"] == bus_run["plant"]["frames"]["wheel_speed_sent"] == s["steps"]


def test_every_entity_has_one_sample_per_frame(bus_run):
    r = bus_run["read"]
    for col, n in expected_rows(bus_run).items():
        path = series_for_column(col).path
        assert r.rows[path] == n, f"{col} ({path})"


def test_model_bank_reference_lines(bus_run):
    r = bus_run["read"]
    for i, mu in enumerate(bus_run["summary"]["model_bank_mu"], start=1):
        t_ns, v = r.scalars(BANK_PATH_FMT.format(index=i))
        assert len(v) >= 2 and np.all(v == mu)
        assert t_ns[0] <= 0 and t_ns[-1] >= round((bus_run["summary"]["steps"] - 10) * 1e6)


def test_time_axis_is_summarys_time_since_braking_started(bus_run):
    """Lockstep: the ECU's cycle k is sensor sample k, so the axis is exact: cycle k at k ms."""
    r = bus_run["read"]
    cycles = bus_run["ecu"]["counters"]["cycles"]
    t_ns, _ = r.scalars(SERIES["torque_cmd_nm"].path)
    assert list(t_ns) == [k * 1_000_000 for k in range(cycles)]
    t_ns, _ = r.scalars(SERIES["slip"].path)
    assert list(t_ns) == [k * 1_000_000 for k in range(0, cycles, 10)]
    t_ns, sim_s = r.scalars(SERIES["vehicle_time_s"].path)  # the vehicle's own clock says the same
    np.testing.assert_allclose(t_ns / 1e9, sim_s, atol=0.5e-3)


def test_values_follow_the_run(bus_run):
    """The dashboard shows what the run did: true road mu from the scenario, mu-hat tracking it."""
    r = bus_run["read"]
    t_ns, mu_true = r.scalars(SERIES["mu_true"].path)
    t = t_ns / 1e9
    assert np.all(mu_true[(t > 0.35) & (t < 0.95)] == pytest.approx(0.2))
    assert np.all(mu_true[t < 0.25] == pytest.approx(0.9)) and np.all(mu_true[t > 1.05] == pytest.approx(0.9))
    t_ns, mu_hat = r.scalars(SERIES["mu_hat"].path)
    t = t_ns / 1e9
    assert np.median(mu_hat[(t > 0.5) & (t < 0.95)]) < 0.35  # on the low-mu patch the estimate goes low
    assert np.median(mu_hat[t > 1.2]) > 0.6


def switch_events(r: Rrd) -> tuple[np.ndarray, list[int], list[int], list[float], list[bool]]:
    t_ns, frm = r.column(SWITCH_EVENTS_PATH, "from_model")
    _, to = r.column(SWITCH_EVENTS_PATH, "to_model")
    _, dv = r.column(SWITCH_EVENTS_PATH, "delta_v")
    _, exact = r.column(SWITCH_EVENTS_PATH, "delta_v_exact")
    return (t_ns / 1e9, [x[0] for x in frm], [x[0] for x in to], [x[0] for x in dv], [x[0] for x in exact])


def test_switch_events_match_summary(bus_run):
    expected = bus_run["summary"]["switch_events"]
    t, frm, to, dv, exact = switch_events(bus_run["read"])
    assert len(t) == len(expected)
    assert frm == [e["from"] for e in expected] and to == [e["to"] for e in expected]
    for k, e in enumerate(expected):
        # Seen at the first status frame that shows the new model (never before the switch), or exactly with
        # EcuSwitchEvent frames.
        assert 0 <= t[k] - e["time_s"] < STATUS_PERIOD_S + 1e-9, (k, t[k], e)
        if exact[k]:
            assert t[k] == pytest.approx(e["time_s"], abs=1e-9)
            assert dv[k] == pytest.approx(e["delta_v"], rel=1e-6)  # float32 on the bus
        else:
            assert math.isnan(dv[k])  # not on the bus without EcuSwitchEvent


def test_replaying_the_bus_log_builds_the_same_recording(bus_run, tmp_path):
    out = tmp_path / "replay.rrd"
    proc = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "dashboard", "--from-log",
                           str(bus_run["out"] / "bus.log"), "--rrd", str(out)],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    live, replay = bus_run["read"], Rrd(out)
    for col in expected_rows(bus_run):
        path = series_for_column(col).path
        assert replay.rows[path] == live.rows[path], col
    for col in ("slip", "mu_hat", "torque_cmd_nm", "active_model", "V_model_2"):  # ECU frames: same cycles
        t_live, v_live = live.scalars(SERIES[col].path)
        t_rep, v_rep = replay.scalars(SERIES[col].path)
        np.testing.assert_array_equal(t_rep, t_live, err_msg=col)
        np.testing.assert_array_equal(v_rep, v_live, err_msg=col)
    ev_live, ev_rep = switch_events(live), switch_events(replay)
    np.testing.assert_array_equal(ev_rep[0], ev_live[0])
    assert ev_rep[1:3] == ev_live[1:3]


def test_view_finds_the_recording(bus_run):
    proc = subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "view", str(bus_run["out"]),
                           "--viewer", "none"], capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    assert str(bus_run["out"] / "dashboard.rrd") in proc.stdout and "(recording," in proc.stdout


def test_listener_stats_account_for_every_frame(bus_run):
    stats = json.loads((bus_run["out"] / "dashboard_stats.json").read_text())
    from ecu.app import periodic_schedule

    cycles = bus_run["ecu"]["counters"]["cycles"]
    # EcuStatus, EcuModelDebug, EcuTiming (10 ms) and EcuRxDiag (100 ms), each at its offset
    n_periodic = sum(len(range(at, cycles, every)) for every, at in periodic_schedule(0.001).values())
    frames = bus_run["plant"]["frames"]
    n_events = stats["switch_event_frames"]  # 0 unless the ECU sends EcuSwitchEvent
    assert stats["frames"] == (cycles + n_periodic + frames["wheel_speed_sent"] + frames["truth_sent"] + n_events)
    assert stats["rejected"] == 0 and stats["origin_s"] == 0.0 and stats["origin_source"] == "VehicleTruth"
    assert 0 < stats["cpu_fraction"] < 1.5
    assert stats["niceness"] >= 10  # the listener steps back for the ECU
