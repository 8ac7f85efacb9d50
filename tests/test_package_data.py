"""Package data: the packaged files resolve by name, a user's own file by path wins, and an unknown
name says which packaged names exist."""

from __future__ import annotations

import pytest

from ecu.comms import dbc
from ecu.diag.description import DEFAULT_DIAG_PATH
from ecu.typed_config import ConfigError
from plant_hil import data
from plant_hil.faults.config import load_fault_plan
from plant_hil.sweep.spec import load_spec
from plant_hil.vehicle.scenario import load_scenario


def test_packaged_files_exist_and_are_listed():
    assert dbc.DEFAULT_DBC_PATH.is_file() and dbc.DEFAULT_DBC_PATH.parent.name in ("dbc", "data")  # checkout, wheel
    assert DEFAULT_DIAG_PATH.is_file()
    assert {"paper", "dry", "ice", "paper_sensor"} <= set(data.names("scenario"))
    assert {"soak", "kill_ecu", "corrupt_frames"} <= set(data.names("faults"))
    assert {"latency", "calibration_delta_gamma"} <= set(data.names("sweep"))


@pytest.mark.parametrize("given", ["paper", "paper.toml", "scenarios/paper.toml"])
def test_a_name_resolves_to_the_packaged_scenario(given, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing of that name here
    path = data.scenario_path(given)
    assert path == data.folder("scenario") / "paper.toml"
    assert load_scenario(given).name == "paper"


def test_an_existing_path_wins_over_the_packaged_name(tmp_path, monkeypatch):
    own = tmp_path / "paper.toml"
    own.write_text((data.folder("scenario") / "dry.toml").read_text())
    monkeypatch.chdir(tmp_path)
    assert data.scenario_path("paper.toml") == own.relative_to(tmp_path)
    assert load_scenario("paper.toml").road.segments == load_scenario("dry").road.segments
    assert data.scenario_path("paper") == data.folder("scenario") / "paper.toml"  # no file called "paper"
    (tmp_path / "dry").mkdir()  # a folder of that name is not a scenario file
    assert data.scenario_path("dry") == data.folder("scenario") / "dry.toml"


def test_fault_files_and_sweeps_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_fault_plan("kill_ecu").source.endswith("kill_ecu.toml")
    assert load_fault_plan("scenarios/faults/kill_ecu.toml").source == load_fault_plan("kill_ecu").source
    spec = load_spec("latency")
    assert spec.bases[0].path == data.folder("scenario").resolve() / "paper.toml"  # scenario = "paper" inside


def test_unknown_names_list_the_packaged_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"packaged scenario name \(one of: .*paper.*\)"):
        load_scenario("no_such")
    with pytest.raises(ConfigError, match=r"packaged fault file name \(one of: .*kill_ecu.*\)"):
        load_fault_plan("no_such")
    with pytest.raises(ConfigError, match=r"packaged sweep spec name \(one of: .*latency.*\)"):
        load_spec("no_such")
    with pytest.raises(data.DataFileNotFound, match="packaged: alternating"):
        data.scenario_path("no_such")
    assert data.packaged("scenario", "../paper") is None and data.packaged("scenario", "x/paper") is None


def test_abs_hil_without_arguments_runs_the_packaged_four_wheel_paper_scenario():
    from plant_hil.cli.main import DEFAULT_ARGV, build_parser
    from plant_hil.vehicle.scenario4w import is_four_wheel_file

    args = build_parser().parse_args(DEFAULT_ARGV)
    assert data.scenario_path(args.scenario) == data.folder("scenario") / "paper_4w.toml"
    assert is_four_wheel_file(args.scenario)
    # `abs-hil run` without a scenario is the same run; `abs-hil run paper` stays the quarter car
    assert build_parser().parse_args(["run"]).scenario == args.scenario
    assert not is_four_wheel_file(data.scenario_path("paper"))


@pytest.mark.parametrize("name,points", [("mismatch", 5 * 8 * 2 * 2), ("acs_gamma", 10 * 9)])
def test_shipped_robustness_sweeps_validate(name, points):
    """The mismatch grid (ACM, each with its ACS twin) and ACS's Gamma grid: every point resolves and validates."""
    from plant_hil.sweep.spec import expand, load_spec

    assert len(list(expand(load_spec(name)))) == points
