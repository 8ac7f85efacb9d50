"""The four-channel ECU's one factory (ecu.build4w): built from a scenario file's tables, the same ECU whichever
caller builds it, and a bad ``[abs]`` table refused with the file, the table and the field named."""

from __future__ import annotations

import dataclasses

import pytest

from ecu.app4w import FourWheelEcuApplication
from ecu.build4w import build_four_wheel_ecu, four_wheel_ecu, load_four_wheel_ecu_config
from ecu.config4w import load_four_channel_config
from ecu.process_files import load_configs
from ecu.typed_config import ConfigError
from plant_hil.vehicle.scenario import resolve_scenario_path
from plant_hil.vehicle.scenario4w import load_scenario4w


def test_the_factory_reads_the_scenarios_tables():
    path = resolve_scenario_path("paper_4w")
    cfg = load_four_wheel_ecu_config(path)
    ctrl, safety = load_configs(path)
    assert cfg.controller == ctrl and cfg.safety == safety
    want = load_four_channel_config(dict(load_scenario4w(path).abs), source="x")
    assert dataclasses.asdict(cfg.four) == dataclasses.asdict(want)
    app = four_wheel_ecu(path, "acs", trace_capacity=10)
    assert type(app) is FourWheelEcuApplication and app.kind == "acs"
    assert app.trace is not None and dataclasses.asdict(app.four) == dataclasses.asdict(want)


def test_the_factory_builds_a_tests_build_class():
    class Build(FourWheelEcuApplication):
        pass

    app = build_four_wheel_ecu(load_four_wheel_ecu_config(None), "acm", build=Build)
    assert type(app) is Build and app.trace is None


def test_a_period_other_than_the_control_period_is_refused(tmp_path):
    path = tmp_path / "ecu.toml"
    path.write_text("[run]\ncontrol_period_s = 0.001\n[abs]\nperiod_s = 0.002\n")
    with pytest.raises(ConfigError) as err:
        load_four_wheel_ecu_config(path)
    assert str(path) in str(err.value) and "[abs]" in str(err.value) and "period_s" in str(err.value)


def test_an_abs_entry_that_is_not_a_table_is_refused(tmp_path):
    path = tmp_path / "ecu.toml"
    path.write_text("abs = 3\n")
    with pytest.raises(ConfigError, match="field 'abs': expected a table"):
        four_wheel_ecu(path, "acm")
