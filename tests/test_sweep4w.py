"""abs-hil sweep over four-wheel scenarios: points resolved and validated as `abs-hil run` would, rows equal to
``simulate_4w`` run here, worst points replayed by `abs-hil simulate`; the shipped robustness spec validates."""

from __future__ import annotations

import json

import pytest

from ecu.typed_config import ConfigError
from plant_hil import data
from plant_hil.cli.main import main
from plant_hil.runs.offline4w import simulate_4w
from plant_hil.sweep.spec import count_points, expand, load_spec
from plant_hil.sweep.store import read_table
from plant_hil.vehicle.scenario4w import scenario4w_from_mapping

BASE = (data.folder("scenario") / "r13h_high_mu.toml").as_posix()
SPEC = f"""name = "t4w"
controllers = ["acm"]

[[base]]
scenario = "{BASE}"
class = "dry"
set = {{ "run.initial_speed_mps" = 12.0 }}

[[axis]]
path = "chassis.mass_kg"
values = [1093.3, 1421.29]

[report]
worst = 1
"""


def test_four_wheel_rows_equal_simulate_4w_and_the_worst_point_replays(tmp_path, capsys):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "out"
    assert main(["sweep", str(spec_path), "--out", str(out), "--serial", "--no-progress"]) == 0
    rows = read_table(out).to_pylist()
    assert len(rows) == count_points(load_spec(spec_path)) == 4  # 2 masses x (ACM + its ACS twin)
    for r in rows:
        assert r["error"] is None, r["error"]
        cfg = json.loads(r["config_json"])
        assert cfg["scenario"]["vehicle"] == "four_wheel"
        s = simulate_4w(scenario4w_from_mapping(cfg["scenario"], source="t"), r["controller"]).summary
        assert (r["stop_distance_m"], r["stop_distance_ratio_to_limit"], r["reference_speed_error_rms"],
                r["lock_time_s"], r["steps"]) == (s["stop_distance_m"], s["stop_distance_ratio_to_limit"],
                                                  s["reference_speed_error_rms"], s["lock_time_s"], s["steps"])
        assert r["iae"] is None and r["pi_percent"] is None  # a four-wheel point has no single-wheel IAE
    assert {r["chassis.mass_kg"] for r in rows} == {1093.3, 1421.29}
    worst = json.loads((out / "sweep.json").read_text())["worst"][0]
    capsys.readouterr()
    assert main(["simulate", worst["scenario"], "--controller", worst["controller"], "--out",
                 str(tmp_path / "sim")]) == 0
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["stop_distance_ratio_to_limit"] == worst["stop_distance_ratio_to_limit"]


def test_a_bad_four_wheel_point_is_refused_naming_the_field(tmp_path):
    bad = SPEC.replace("values = [1093.3, 1421.29]", "values = [1093.3, -5.0]")
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(ConfigError, match="chassis.mass_kg"):
        list(expand(load_spec(tmp_path / "bad.toml")))
    link = SPEC.replace('path = "chassis.mass_kg"\nvalues = [1093.3, 1421.29]',
                        'path = "link.command_path.delay_ms"\nvalues = [0.0, 2.0]')
    (tmp_path / "link.toml").write_text(link)
    with pytest.raises(ConfigError, match="link.*\"dbc\" for a command delay on four wheels"):
        list(expand(load_spec(tmp_path / "link.toml")))  # the delay is the bus's: through the DBC frames
    for path, value, field in (("link.sensor_path.delay_ms", "2.0", "link.sensor_path"),
                               ("link.command_path.drop_probability", "0.1", "link.command_path.drop_probability")):
        other = SPEC.replace('path = "chassis.mass_kg"\nvalues = [1093.3, 1421.29]', f'path = "{path}"\nvalues = [{value}]')
        (tmp_path / "other.toml").write_text(other)
        with pytest.raises(ConfigError, match=f"{field}.*offline four-wheel sweep .*sweep-latency"):
            list(expand(load_spec(tmp_path / "other.toml", link="dbc")))


def test_a_four_wheel_sweep_over_a_command_delay_equals_the_lockstep_sweep_latency_backend(tmp_path):
    """`link.command_path.delay_ms` on four wheels (link dbc): each point's stop is the offline delayed-command
    run's (plant_hil.runs.dbc_link4w.DelayedCommandLink4W, bit for bit the lockstep bus's), and a longer delay
    gives a different stop."""
    from plant_hil.runs.dbc_link4w import DelayedCommandLink4W

    spec = SPEC.replace('path = "chassis.mass_kg"\nvalues = [1093.3, 1421.29]',
                        'path = "link.command_path.delay_ms"\nvalues = [0.0, 10.0]')
    (tmp_path / "delay.toml").write_text(spec)
    out = tmp_path / "out"
    assert main(["sweep", str(tmp_path / "delay.toml"), "--out", str(out), "--serial", "--no-progress",
                 "--link", "dbc"]) == 0
    rows = [r for r in read_table(out).to_pylist() if r["controller"] == "acm"]
    assert [r["link.command_path.delay_ms"] for r in rows] == [0.0, 10.0]
    for r in rows:
        assert r["error"] is None, r["error"]
        sc = scenario4w_from_mapping(json.loads(r["config_json"])["scenario"], source="t")
        want = simulate_4w(sc, "acm", link=DelayedCommandLink4W(r["link.command_path.delay_ms"],
                                                                sc.run.control_period_s)).summary
        assert r["stop_distance_m"] == want["stop_distance_m"] and r["steps"] == want["steps"]
    assert rows[0]["stop_distance_m"] != rows[1]["stop_distance_m"]


def test_the_shipped_four_wheel_robustness_sweep_validates():
    spec = load_spec("robustness_4w")
    points = list(expand(spec))
    assert len(points) == 7 * 2  # the mismatch rows, each ACM with its ACS twin
