"""One word for the vehicle, and the earlier "plant" names still working where a user's tests or tooling use them:
the ``abs-plant`` command, ``RunOptions(extra_plant_args=...)``, ``write_plant_outputs`` and run folders written
as ``plant/plant_report.json``."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from plant_hil.jitter.measure import analyse_run
from plant_hil.nodes import vehicle_files as files
from plant_hil.nodes.vehicle_files import vehicle_dir, vehicle_file
from plant_hil.nodes.vehicle_outputs import write_plant_outputs, write_vehicle_outputs
from plant_hil.runs.options import RunOptions

REPO = Path(__file__).resolve().parents[1]


def test_abs_plant_is_an_alias_of_abs_vehicle():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["abs-vehicle"] == "plant_hil.__main__:main"
    assert scripts["abs-plant"] == scripts["abs-vehicle"]


def test_the_earlier_python_names_still_work():
    assert write_plant_outputs is write_vehicle_outputs
    opts = RunOptions(scenario_path=Path("paper"), out=Path("o"), extra_vehicle_args=["--a"],
                      extra_plant_args=["--b", "1"])
    assert opts.extra_vehicle_args == ["--a", "--b", "1"] and opts.extra_plant_args is None
    assert RunOptions(scenario_path=Path("p"), out=Path("o")).extra_vehicle_args == []


def test_a_run_folder_names_the_vehicle_and_an_earlier_one_is_still_read(tmp_path):
    new, old = tmp_path / "new", tmp_path / "old"
    assert vehicle_file(new, files.REPORT) == new / "vehicle" / "vehicle_report.json"  # nothing there yet: the new name
    (old / "plant").mkdir(parents=True)
    (old / "plant" / "plant_report.json").write_text("{}")
    (old / "plant" / "plant_trace.csv").write_text("time_s\n0\n")
    assert vehicle_dir(old) == old / "plant"
    assert vehicle_file(old, files.REPORT) == old / "plant" / "plant_report.json"
    assert vehicle_file(old, files.TRACE) == old / "plant" / "plant_trace.csv"
    (old / "vehicle").mkdir()
    (old / "vehicle" / "vehicle_report.json").write_text("{}")
    assert vehicle_file(old, files.REPORT) == old / "vehicle" / "vehicle_report.json"  # the new one wins


def test_the_jitter_analysis_reads_a_folder_of_the_earlier_names(tmp_path):
    (tmp_path / "ecu").mkdir()
    (tmp_path / "plant").mkdir()
    (tmp_path / "ecu" / "ecu_report.json").write_text(json.dumps({"loop": None}))
    (tmp_path / "plant" / "plant_report.json").write_text(json.dumps({"loop": None, "frames": {"answers": 7},
                                                                      "caught_up_periods": 3}))
    doc = analyse_run(tmp_path, 1_000_000, 500_000)
    assert doc["vehicle_frames"] == {"answers": 7} and doc["caught_up_periods"] == 3
    assert doc["vehicle_loop"] is None and doc["end_to_end"] is None


def test_a_scenario_with_the_former_substeps_key_loads():
    """run.plant_substeps is run.vehicle_substeps' former name: both loaders take it; both at once is refused."""
    from ecu.typed_config import ConfigError
    from plant_hil.vehicle.scenario import scenario_from_mapping
    from plant_hil.vehicle.scenario4w import scenario4w_from_mapping

    assert scenario_from_mapping({"run": {"plant_substeps": 8}}, source="a.toml").run.vehicle_substeps == 8
    road = {"by": "time", "segments": [{"start": 0.0, "mu_peak": 0.9, "surface": "dry"}]}
    four = scenario4w_from_mapping({"vehicle": "four_wheel", "road": road, "run": {"plant_substeps": 2}},
                                   source="b.toml")
    assert four.run.vehicle_substeps == 2
    with pytest.raises(ConfigError, match=r"a\.toml: field 'run\.plant_substeps': expected only one of"):
        scenario_from_mapping({"run": {"plant_substeps": 8, "vehicle_substeps": 4}}, source="a.toml")
