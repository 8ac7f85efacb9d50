"""abs-hil sweep: spec expansion and validation, determinism (serial / 1 / 2 Dask workers / abs-hil simulate),
a worker killed mid-sweep, an interrupted sweep resumed, bad specs refused with the field named.

Tiny sweeps on short stops (8 m/s, the road changes at 0.2 s and 0.5 s), so each point takes milliseconds; no
test depends on the controller's exact numbers: every comparison is against ``simulate`` run here.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from plant_hil import data
from plant_hil.cli.main import main
from plant_hil.runs.offline import simulate
from plant_hil.sweep.engine import run_sweep
from plant_hil.sweep.point import NONDETERMINISTIC, performance_index
from plant_hil.sweep.spec import count_points, expand, load_spec, spec_from_mapping
from plant_hil.sweep.store import read_table
from plant_hil.vehicle.scenario import load_scenario, scenario_from_mapping

PAPER = (data.folder("scenario") / "paper.toml").as_posix()
SHORT = (f'scenario = "{PAPER}"\nclass = "split-mu"\n'
         'set = { "run.initial_speed_mps" = 8.0, "run.max_time_s" = 2.0, "run.window_s" = 2.0, '
         '"road.segments[1].start" = 0.2, "road.segments[2].start" = 0.5 }\n')


def write_spec(tmp_path: Path, axes: str, *, extra: str = "", name: str = "spec.toml") -> Path:
    p = tmp_path / name
    p.write_text(f'name = "t"\ncontrollers = ["acs", "acm"]\n{extra}\n[[base]]\n{SHORT}\n{axes}')
    return p


GRID = """
[[axis]]
path = "controller.gamma"
values = [40.0, 80.0]

[[axis]]
path = "road.segments[1].mu_peak"
values = [0.2, 0.4]

[[axis]]
path = "link.command_path.delay_ms"
values = [0.0, 3.0]
"""


def deterministic(table):
    return table.drop([c for c in NONDETERMINISTIC if c in table.column_names])


# -- spec -------------------------------------------------------------------------------------------------------------

def test_axes_lists_ranges_random_lhs_zip(tmp_path):
    spec = load_spec(write_spec(tmp_path, """
[[axis]]
path = "controller.gamma"
range = [20.0, 120.0]
num = 6

[[axis]]
path = "sensor.seed"
range = [1, 7]
step = 3

[[axis]]
sample = "lhs"
n = 10
seed = 3
bounds = { "controller.delta" = [0.0001, 0.002], "road.segments[1].mu_peak" = [0.1, 0.5] }

[[axis]]
paths = ["run.initial_speed_mps", "link.sensor_path.delay_ms"]
values = [[6.0, 0.0], [7.0, 2.0]]
"""))
    g, s, lhs, z = spec.axes
    assert [r[0] for r in g.rows] == [20.0, 40.0, 60.0, 80.0, 100.0, 120.0]
    assert [r[0] for r in s.rows] == [1, 4, 7] and all(type(r[0]) is int for r in s.rows)
    # Latin hypercube: exactly one sample in each tenth of each range
    for j, (lo, hi) in enumerate([(0.0001, 0.002), (0.1, 0.5)]):
        strata = sorted(int((r[j] - lo) / (hi - lo) * 10) for r in lhs.rows)
        assert strata == list(range(10))
    assert lhs.rows == load_spec(tmp_path / "spec.toml").axes[2].rows  # seeded: the same samples every time
    assert z.paths == ("run.initial_speed_mps", "link.sensor_path.delay_ms") and len(z.rows) == 2
    assert count_points(spec) == 6 * 3 * 10 * 2 * 2
    pts = list(expand(spec, limit=50))
    assert len({p.hash for p in pts}) == 50  # every point distinct by content
    assert all(p.twin_hash == pts[i - 1].hash for i, p in enumerate(pts) if p.controller == "acm")


@pytest.mark.parametrize("axis, field, expected", [
    ('path = "controller.gamma"\nvalues = [60.0, -1.0]', "controller.gamma", "expected > 0"),
    ('path = "controller.gama"\nvalues = [60.0]', "controller.gama", "unknown key"),
    ('path = "road.segments[5].mu_peak"\nvalues = [0.3]', "road.segments[5].mu_peak", "an index below 3"),
    ('path = "road.segments[1].start"\nvalues = [0.7]', "road.segments[2].start", "greater than segments[1].start"),
    ('path = "link.command_path.jitter"\nvalues = ["pink"]', "link.command_path.jitter", "one of none, uniform"),
    ('path = "controller.gamma"\nrange = [1.0, 2.0]', "axis[0].num", "num = N"),
    ('sample = "lhs"\nn = 4\nbounds = { "controller.gamma" = [5.0, 1.0] }', 'axis[0].bounds."controller.gamma"',
     "low <= high"),
])
def test_bad_spec_exit_2_with_the_field_named(tmp_path, capsys, axis, field, expected):
    spec = write_spec(tmp_path, f"[[axis]]\n{axis}\n")
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--serial", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(spec) in err and f"field '{field}'" in err and expected in err, err
    assert not (out / "points").exists()  # nothing ran


def test_bad_spec_top_level_fields(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text('controllers = ["acs", "mpc"]\n[[base]]\nscenario = "x.toml"\n')
    assert main(["sweep", str(p), "--serial"]) == 2
    assert "field 'controllers'" in capsys.readouterr().err
    p.write_text('[[base]]\nscenario = "no/such/file.toml"\n')
    assert main(["sweep", str(p), "--serial"]) == 2
    assert "field 'base[0].scenario'" in capsys.readouterr().err


# -- determinism and equality with simulate --------------------------------------------------------------------------

def test_serial_rows_equal_simulate_and_worst_points_replay(tmp_path, capsys):
    spec_path = write_spec(tmp_path, GRID, extra='[report]\nworst = 2\nworst_by = "iae"\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec_path), "--out", str(out), "--serial", "--no-progress"]) == 0
    table = read_table(out)
    spec = load_spec(spec_path)
    assert table.num_rows == count_points(spec) == 16
    rows = table.to_pylist()
    by_hash = {r["point_hash"]: r for r in rows}
    for r in rows:
        assert r["error"] is None
        cfg = json.loads(r["config_json"])
        if cfg["link_faults"] is not None:
            continue  # link points: covered by the worst-point replay below only where offline
        res = simulate(scenario_from_mapping(cfg["scenario"], source="t"), r["controller"])
        s = res.summary
        assert (r["iae"], r["stop_distance_m"], r["stop_time_s"], r["switch_count"], r["steps"]) == \
            (s["iae"], s["stop_distance_m"], s["stop_time_s"], len(s["switches"]), s["steps"])
        if r["controller"] == "acm":
            twin = by_hash[r["twin_hash"]]
            assert r["iae_acs_twin"] == twin["iae"]
            assert r["pi_percent"] == performance_index(twin["iae"], r["iae"])
    assert any(r["switch_count"] > 0 for r in rows if r["controller"] == "acm")
    # the worst points are scenario files `abs-hil simulate` replays to the same numbers
    doc = json.loads((out / "sweep.json").read_text())
    assert len(doc["worst"]) == 2 and doc["worst"][0]["iae"] >= doc["worst"][1]["iae"]
    offline = [r for r in rows if json.loads(r["config_json"])["link_faults"] is None]
    worst_offline = max(offline, key=lambda r: r["iae"])
    from plant_hil.sweep.report import write_point

    w = write_point(worst_offline, tmp_path / "replay", "point")
    sim_out = tmp_path / "sim"
    assert main(["simulate", w["scenario"], "--controller", worst_offline["controller"], "--out", str(sim_out),
                 "--no-figures"]) == 0
    summary = json.loads((sim_out / "summary.json").read_text())
    assert summary["iae"] == worst_offline["iae"] and summary["stop_distance_m"] == worst_offline["stop_distance_m"]
    assert (out / "heatmap_iae.png").stat().st_size > 0 and (out / "pi_by_road_class.png").stat().st_size > 0
    # re-running the same spec runs nothing
    capsys.readouterr()
    assert main(["sweep", str(spec_path), "--out", str(out), "--serial", "--no-progress", "--no-report"]) == 0
    assert "0 points run (0 failed), 16 already stored" in capsys.readouterr().out
    assert read_table(out).num_rows == 16


@pytest.fixture(scope="module")
def cluster():
    """One 2-worker LocalCluster of processes for the Dask tests of this module."""
    from plant_hil.sweep.engine import connect

    client, cl = connect(None, 2)
    client.wait_for_workers(2, timeout=60)
    yield client
    client.close()
    cl.close()


def test_same_table_serially_and_on_1_and_2_workers(tmp_path, cluster):
    spec = load_spec(write_spec(tmp_path, GRID))
    run_sweep(spec, tmp_path / "serial", serial=True, progress=False)
    one = sorted(cluster.nthreads())[:1]
    r1 = run_sweep(spec, tmp_path / "w1", client=cluster, workers=one, progress=False)
    r2 = run_sweep(spec, tmp_path / "w2", client=cluster, progress=False, batch=1)
    assert (r1.workers, r2.workers) == (1, 2) and r1.ran == r2.ran == 16
    ref = deterministic(read_table(tmp_path / "serial"))
    assert deterministic(read_table(tmp_path / "w1")).equals(ref)
    assert deterministic(read_table(tmp_path / "w2")).equals(ref)
    # the CLI on a running scheduler (--scheduler tcp://HOST:PORT), as on a cluster of other machines
    assert main(["sweep", spec.source, "--out", str(tmp_path / "cli"), "--scheduler", cluster.scheduler.address,
                 "--no-progress", "--no-report"]) == 0
    assert deterministic(read_table(tmp_path / "cli")).equals(ref)


def _slow_spec(tmp_path: Path, name: str) -> Path:
    # 24 distinct points: enough in flight on both workers to kill or interrupt in the middle
    return write_spec(tmp_path, """
[[axis]]
path = "controller.gamma"
values = [30.0, 45.0, 60.0, 75.0, 90.0, 105.0]

[[axis]]
path = "sensor.noise_std_radps"
values = [0.0, 0.5]
""", name=name)


def test_worker_killed_mid_sweep_table_complete(tmp_path, cluster):
    spec = load_spec(_slow_spec(tmp_path, "kill.toml"))
    pids_before = set(cluster.run(os.getpid).values())
    killed = []

    def on_row(row):
        if not killed:  # the first row back: the other worker is busy, both have queued tasks
            victim = sorted(pids_before)[0]
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)

    res = run_sweep(spec, tmp_path / "out", client=cluster, progress=False, batch=1, on_row=on_row)
    table = read_table(tmp_path / "out")
    assert killed and res.failed == 0 and table.num_rows == count_points(spec) == 24
    assert len(set(table.column("point_hash").to_pylist())) == 24
    assert all(e is None for e in table.column("error").to_pylist())
    run_sweep(spec, tmp_path / "serial", serial=True, progress=False)
    assert deterministic(table).equals(deterministic(read_table(tmp_path / "serial")))
    cluster.wait_for_workers(2, timeout=60)  # the nanny restarted the killed worker
    assert killed[0] not in set(cluster.run(os.getpid).values())


def test_interrupted_sweep_resumes_without_running_a_point_twice(tmp_path, cluster):
    spec = load_spec(_slow_spec(tmp_path, "resume.toml"))
    first: list[str] = []

    def interrupt(row):
        first.append(row["point_hash"])
        if len(first) == 7:
            raise KeyboardInterrupt  # Ctrl-C in the middle of the sweep

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path / "out", client=cluster, progress=False, batch=1, on_row=interrupt, flush_s=0.0)
    stored = read_table(tmp_path / "out").column("point_hash").to_pylist()
    assert 0 < len(stored) < 24 and set(stored) <= set(first)
    second: list[str] = []
    res = run_sweep(spec, tmp_path / "out", client=cluster, progress=False, batch=1,
                    on_row=lambda r: second.append(r["point_hash"]))
    assert res.skipped == len(stored) and not set(second) & set(stored)  # no stored point ran again
    table = read_table(tmp_path / "out")
    hashes = table.column("point_hash").to_pylist()
    assert len(hashes) == len(set(hashes)) == 24
    # ACM rows whose twin ran in the first part still got their PI
    assert all(r["pi_percent"] is not None for r in table.to_pylist() if r["controller"] == "acm")


def test_failed_point_is_a_row_and_the_rest_go_on(tmp_path, monkeypatch):
    spec = spec_from_mapping({"controllers": ["acs"], "base": [{"scenario": PAPER, "set": {
        "run.initial_speed_mps": 6.0, "run.max_time_s": 1.0}}],
        "axis": [{"path": "controller.gamma", "values": [40.0, 50.0, 60.0]}]}, source="mem", base_dir=tmp_path)
    import plant_hil.runs.offline as offline

    real = offline.simulate

    def flaky(scenario, kind="acm", **kw):
        if scenario.controller.gamma == 50.0:
            raise FloatingPointError("boom")
        return real(scenario, kind, **kw)

    monkeypatch.setattr(offline, "simulate", flaky)
    res = run_sweep(spec, tmp_path / "out", serial=True, progress=False)
    rows = read_table(tmp_path / "out").to_pylist()
    assert res.ran == 3 and res.failed == 1
    assert [r["error"] is None for r in rows] == [True, False, True]
    assert "FloatingPointError: boom" in rows[1]["error"] and rows[1]["iae"] is None


def test_sweep_latency_offline_is_the_sweep_engine_and_equals_a_faulty_link_run(tmp_path):
    """`abs-hil sweep-latency --backend offline` runs through plant_hil.sweep; same numbers as FaultyLink runs."""
    import tomllib

    from plant_hil.jitter.latency_sweep import faults_mapping, split_delay_ms
    from plant_hil.jitter.latency_sweep import run_sweep as latency_sweep
    from plant_hil.nodes.link_faults import FaultyLink, link_faults_from_mapping
    from plant_hil.sweep.toml_writer import dumps

    raw = tomllib.loads(Path(PAPER).read_text())
    raw["run"].update({"initial_speed_mps": 8.0, "max_time_s": 2.0, "window_s": 2.0})
    scen_path = tmp_path / "short.toml"
    scen_path.write_text(dumps(raw))
    doc = latency_sweep(scen_path, [0.0, 3.0], tmp_path / "out", controllers=("acm",), path="split",
                        backend="offline")
    assert read_table(tmp_path / "out").num_rows == 4  # 2 latencies x (ACM + its ACS twin), stored as a sweep
    scenario = load_scenario(scen_path)
    for p in doc["points"]:
        s_ms, c_ms = split_delay_ms(p["latency_ms"], "split", 1e-3)
        cfg = link_faults_from_mapping(faults_mapping(s_ms, c_ms))
        ref = simulate(scenario, "acm", link=FaultyLink(cfg, 1e-3, fallback_torque_nm=scenario.driver.brake_demand_nm))
        assert (p["iae"], p["stop_distance_m"]) == (ref.summary["iae"], ref.summary["stop_distance_m"])


def test_stored_points_of_other_code_are_not_reused(tmp_path, capsys, monkeypatch):
    import plant_hil.sweep.identity as identity

    spec_path = write_spec(tmp_path, '[[axis]]\npath = "controller.gamma"\nvalues = [50.0]\n')
    out = tmp_path / "out"
    argv = ["sweep", str(spec_path), "--out", str(out), "--serial", "--no-progress", "--no-report"]
    assert main(argv) == 0
    monkeypatch.setattr(identity, "_code", "0123456789abcdef")  # as if ecu/ had changed since
    assert main(argv) == 2
    assert "computed by other code" in capsys.readouterr().err


def test_sweep_killed_with_sigkill_resumes_complete(tmp_path):
    """kill -9 of `abs-hil sweep` mid-run leaves only whole Parquet files; the re-run stores only the rest."""
    import subprocess
    import sys

    spec_path = write_spec(tmp_path, """
[[axis]]
path = "controller.gamma"
range = [20.0, 118.0]
step = 2.0
""", extra='[report]\nworst = 0\n')
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "plant_hil.cli.main", "sweep", str(spec_path), "--out", str(out), "--serial",
            "--no-progress", "--no-report", "--flush-s", "0.1"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and not list((out / "points").glob("part-*")):
            time.sleep(0.01)
        proc.kill()
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the sweep finished before it could be killed: make it longer"
    stored = read_table(out).column("point_hash").to_pylist()
    assert 0 < len(stored) < 100
    spec = load_spec(spec_path)
    ran: list[str] = []
    res = run_sweep(spec, out, serial=True, progress=False, on_row=lambda r: ran.append(r["point_hash"]))
    assert res.skipped == len(stored) and not set(ran) & set(stored)
    hashes = read_table(out).column("point_hash").to_pylist()
    assert len(hashes) == len(set(hashes)) == 100
