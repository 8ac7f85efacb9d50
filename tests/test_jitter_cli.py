"""`abs-hil jitter` and `abs-hil sweep-latency`: statistics on synthetic timestamps, run folders, CLI errors.

Behaviour only: known percentiles and misses on made-up timestamps, an overrun detected and counted, the scenario
copy valid; one short real-time smoke run whose tails are never asserted (the shared VM stalls).
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from ecu.rt.fixed_rate_loop import FixedRateLoop
from plant_hil import data
from plant_hil.cli.main import main as cli_main
from plant_hil.jitter.latency import latency_report
from plant_hil.jitter.latency_sweep import split_delay_ms
from plant_hil.jitter.measure import analyse_run, derive_scenario, dump_toml, percentile_ratios
from plant_hil.vehicle.scenario import load_scenario

US = 1000
P = 1_000_000  # 1 ms, ns


class FakeTime:
    """Fake clock: a sleep to deadline slot k wakes ``late_ns[k]`` after it; a cycle's work advances the clock."""

    def __init__(self, late_ns, t0_ns):
        self.now = t0_ns - P
        self.t0 = t0_ns
        self.late = list(late_ns)

    def clock_ns(self):
        return self.now

    def sleep(self, s):
        target = self.now + round(s * 1e9)
        slot = (target - self.t0) // P
        self.now = target + (self.late[slot] if 0 <= slot < len(self.late) else 0)


def _fake_run(tmp_path, late_ns, work_ns):
    """A run folder as the ECU and vehicle leave it, from a FixedRateLoop on a fake clock."""
    ft = FakeTime(late_ns, t0_ns=10**12)
    loop = FixedRateLoop(1e-3, len(late_ns), clock_ns=ft.clock_ns, sleep_fn=ft.sleep)

    def cycle(k, deadline):
        ft.now += work_ns.get(k, 10 * US)
        return True

    rec = loop.run(cycle, t0_ns=ft.t0)
    (tmp_path / "ecu").mkdir()
    (tmp_path / "vehicle").mkdir()
    np.savez(tmp_path / "ecu" / "ecu_loop.npz", lateness_ns=rec.lateness_ns, execution_ns=rec.execution_ns,
             period_ns=rec.actual_period_ns, deadline_index=rec.deadline_index)
    (tmp_path / "ecu" / "ecu_report.json").write_text(json.dumps({"loop": rec.counts(), "rt_options": None}))
    (tmp_path / "vehicle" / "vehicle_report.json").write_text(json.dumps({"loop": None}))
    return rec


def test_lateness_percentiles_misses_and_an_overrun_from_synthetic_timestamps(tmp_path):
    # 1000 deadlines; cycle k wakes (k % 100) + 1 us late, so lateness takes each of 1..100 us ten times.
    late = [((k % 100) + 1) * US for k in range(1000)]
    # Cycle 500 works 2.5 ms: it ends after the next two deadlines -> one overrun, two deadlines skipped.
    rec = _fake_run(tmp_path, late, {500: 2500 * US})
    assert rec.overruns == 1 and rec.skipped_cycles == 2 and rec.cycles == 998
    doc = analyse_run(tmp_path, P, miss_threshold_ns=90 * US)
    e = doc["ecu"]
    assert (e["overruns"], e["skipped_cycles"], e["deadlines"]) == (1, 2, 1000)
    lat = e["lateness"]
    expected = np.array([late[k] for k in rec.deadline_index])
    assert lat["count"] == 998 and lat["min_ns"] == 1 * US and lat["max_ns"] == 100 * US
    srt = np.sort(expected)
    assert lat["p50_ns"] == srt[498]  # nearest rank: ceil(0.5 * 998) = 499th sample
    assert lat["p99_ns"] == srt[int(np.ceil(0.99 * 998)) - 1]
    assert lat["mean_ns"] == pytest.approx(expected.mean())
    late_cycles = int(np.count_nonzero(expected > 90 * US))
    assert e["late_cycles"] == late_cycles and e["missed_deadlines"] == late_cycles + 2
    assert e["miss_rate"] == pytest.approx((late_cycles + 2) / 1000)
    assert e["execution"]["max_ns"] == 2500 * US
    # The actual period after the overrun spans the skipped deadlines.
    assert e["period"]["max_ns"] >= 3 * P


def test_end_to_end_latency_report_on_synthetic_frames():
    n = 200
    produced = np.arange(n, dtype=np.int64) * P + 5_000_000
    e2e = (np.arange(n) % 4 + 1) * 250 * US  # 250, 500, 750, 1000 us, 50 times each
    arrival = produced + e2e
    applied = arrival + 100 * US
    k_p = np.arange(n)
    k_a = k_p + 1
    unanswered = [3, 77, 150]
    for i in unanswered:
        arrival[i] = applied[i] = k_a[i] = -1
    wire = produced + 2 * US
    wire[150] = -1  # dropped on the sensor path
    rep = latency_report({"produced_ns": produced, "wire_ns": wire, "arrival_ns": arrival, "applied_ns": applied,
                          "k_produced": k_p, "k_applied": k_a}, P, miss_threshold_ns=700 * US)
    assert rep["frames_produced"] == n and rep["frames_answered"] == n - 3 and rep["unanswered"] == 3
    assert rep["frames_on_wire"] == n - 1
    a = rep["end_to_end_arrival"]
    assert (a["min_ns"], a["max_ns"], a["p50_ns"]) == (250 * US, 1000 * US, 500 * US)
    kept = np.delete(e2e, unanswered)
    assert a["misses"] == int(np.count_nonzero(kept > 700 * US))
    assert rep["end_to_end_applied"]["min_ns"] == 350 * US
    assert rep["sensor_path"]["max_ns"] == 2 * US and rep["periods"]["max_ns"] == 1


def test_ratios_to_cyclictest():
    ours = {"p50_ns": 90, "p99_ns": 250, "p99_9_ns": 400, "p99_99_ns": 800, "max_ns": 1000}
    theirs = {"p50_ns": 45, "p99_ns": 125, "p99_9_ns": 0, "p99_99_ns": 400, "max_ns": None}
    r = percentile_ratios(ours, theirs)
    assert r == {"p50": 2.0, "p99": 2.0, "p99_9": None, "p99_99": 2.0, "max": None}
    assert percentile_ratios(ours, None) is None


def test_scenario_copy_sets_rate_and_length_and_stays_valid(tmp_path, repo):
    dst = derive_scenario(data.folder("scenario") / "paper.toml", tmp_path / "s.toml", rate_hz=5000, seconds=3)
    s = load_scenario(dst)
    assert s.run.control_period_s == pytest.approx(2e-4) and s.controller.period_s == s.run.control_period_s
    assert s.run.max_time_s == 3.0 and [seg.mu_peak for seg in s.road.segments] == [0.9, 0.2, 0.9]


@pytest.mark.parametrize("name", ["paper", "ice", "split_distance", "paper_sensor"])
def test_toml_writer_round_trips_the_scenarios(repo, name):
    doc = tomllib.loads((data.folder("scenario") / f"{name}.toml").read_text())
    assert tomllib.loads(dump_toml(doc)) == doc


def test_toml_writer_refuses_non_finite_values_naming_the_key():
    with pytest.raises(ValueError, match=r"road\.segments\[1\]\.mu_peak"):
        dump_toml({"road": {"segments": [{"mu_peak": 0.9}, {"mu_peak": float("nan")}]}})


def test_split_delay_puts_whole_periods_on_each_path():
    assert split_delay_ms(5.0, "split", 1e-3) == (2.0, 3.0)
    assert split_delay_ms(5.0, "command", 1e-3) == (0.0, 5.0)
    assert split_delay_ms(5.0, "sensor", 1e-3) == (5.0, 0.0)


@pytest.mark.parametrize("argv, needle", [
    (["jitter", "--rate", "6000", "--out", "X"], "rate_hz"),
    (["jitter", "--loop", "precise", "--precise-margin-us", "1500", "--out", "X"], "precise_margin_us"),
    (["jitter", "--bus", "virtual", "--out", "X"], "virtual"),
    (["sweep-latency", "paper", "--latency-ms", "1,x"], "latency-ms"),
    (["sweep-latency", "paper", "--controllers", "pid"], "controllers"),
])
def test_cli_rejects_bad_options_with_a_clear_message(argv, needle, capsys, tmp_path):
    argv = [str(tmp_path / a) if a == "X" else a for a in argv]
    assert cli_main(argv) == 2
    assert needle in capsys.readouterr().err


def test_offline_sweep_writes_figure_and_points(tmp_path, repo):
    assert cli_main(["sweep-latency", str(data.folder("scenario") / "dry.toml"), "--latency-ms", "0,30",
                     "--backend", "offline", "--controllers", "acs", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "sweep.json").read_text())
    assert [p["latency_ms"] for p in doc["points"]] == [0.0, 30.0]
    assert all(p["expected_periods"] == round(p["latency_ms"]) for p in doc["points"])
    assert doc["points"][0]["iae"] != doc["points"][1]["iae"]  # the delay reached the loop
    assert (tmp_path / "latency_sweep.png").stat().st_size > 10_000


def test_lockstep_over_the_remote_bus_delays_every_answer_exactly(tmp_path, repo):
    """The vehicle process applies --link-faults given through RunOptions.extra_vehicle_args, exactly."""
    from plant_hil.runs.runner import RunOptions, run

    scen = derive_scenario(data.folder("scenario") / "dry.toml", tmp_path / "s.toml", rate_hz=1000, seconds=0.3)
    faults = tmp_path / "faults.toml"
    faults.write_text("[sensor_path]\ndelay_ms = 2.0\n[command_path]\ndelay_ms = 3.0\n")
    run(RunOptions(scenario_path=scen, out=tmp_path / "run", bus="remote", mode="lockstep", record=False,
                   figures=False, progress=False, extra_vehicle_args=["--link-faults", str(faults)]))
    rep = json.loads((tmp_path / "run" / "vehicle" / "vehicle_report.json").read_text())
    per = rep["end_to_end"]["periods"]
    assert per["count"] > 250 and per["min_ns"] == per["max_ns"] == 5
    assert rep["link_faults"]["sensor_path"]["delay_ns"]["max"] == 2_000_000
    # conventional braking until the first command arrived: the command path's 3 periods (the ECU answers every
    # LockstepTick, passive until the first sensor frame reaches it 2 periods late: the driver's demand, no fallback)
    assert rep["fallback_periods"] == 3


def test_jitter_smoke_run_writes_the_report(tmp_path, repo):
    """1 s of real time at 1 kHz: the report has every block; no tail is asserted."""
    out = tmp_path / "j"
    assert cli_main(["jitter", str(data.folder("scenario") / "ice.toml"), "--seconds", "1", "--out", str(out)]) == 0
    doc = json.loads((out / "jitter.json").read_text())
    e = doc["ecu"]
    assert e["cycles"] > 200 and e["deadlines"] == e["cycles"] + e["skipped_cycles"]
    assert set(e["lateness"]) >= {"p50_ns", "p99_ns", "p99_9_ns", "p99_99_ns", "stddev_ns", "misses"}
    assert doc["end_to_end"]["frames_answered"] > 0 and doc["end_to_end"]["end_to_end_arrival"]["min_ns"] > 0
    assert doc["machine"]["cpu_count"] >= 1 and doc["policy_granted"] == "SCHED_OTHER"
    assert (doc["ratio_to_cyclictest"] is None) == (doc["cyclictest"]["summary"] is None)
    # the execution time's floor: the same scenario's cycle hot in-process, one per vehicle period of that run
    h = doc["execution_to_hot_cycle"]
    assert h["hot_cycles"] > 200 and 0 < h["hot_p50_ns"] <= h["hot_p99_ns"]
    assert h["p50"] == e["execution"]["p50_ns"] / h["hot_p50_ns"]
    assert h["p99"] == e["execution"]["p99_ns"] / h["hot_p50_ns"]
    for f in doc["figures"]:
        assert (out / f).stat().st_size > 5000


def test_scenario_copy_of_a_four_wheel_scenario_sets_the_four_channel_period_too(tmp_path, repo):
    from ecu.config4w import load_four_channel_config
    from plant_hil.vehicle.scenario4w import load_scenario4w

    dst = derive_scenario(data.folder("scenario") / "paper_4w.toml", tmp_path / "s.toml", rate_hz=2000, seconds=2)
    s = load_scenario4w(dst)
    assert s.run.control_period_s == pytest.approx(5e-4) and s.run.max_time_s == 2.0
    assert load_four_channel_config(dict(s.abs)).period_s == s.run.control_period_s


def test_jitter_smoke_run_of_the_four_channel_ecu(tmp_path, repo):
    """1 s of real time with the four-wheel vehicle and the four-channel ECU: the same report, its floor the
    four-channel cycle run hot."""
    out = tmp_path / "j4"
    assert cli_main(["jitter", "paper_4w", "--seconds", "1.5", "--no-cyclictest", "--no-figures",
                     "--out", str(out)]) == 0
    doc = json.loads((out / "jitter.json").read_text())
    e = doc["ecu"]
    assert e["cycles"] > 300 and e["deadlines"] == e["cycles"] + e["skipped_cycles"]
    assert doc["end_to_end"]["frames_answered"] > 300
    h = doc["execution_to_hot_cycle"]
    assert h["hot_cycles"] > 300 and h["p50"] == e["execution"]["p50_ns"] / h["hot_p50_ns"]
    assert doc["run_summary"]["scenario"].startswith("paper_4w")
