"""Path faults on the four-wheel rig: the sensor path holds a period's WheelSpeedFront + WheelSpeedRear (+ Inertial)
as one unit, the command path BrakePressureCmd; in lockstep the delays are whole periods on simulated time.

The two-process run (unixdgram) is the reference; the in-process bus (``virtual``) runs the same vehicle node, ECU
application and lockstep loop, and equals it bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ecu.typed_config import ConfigError
from plant_hil import data
from plant_hil.cli.main import main
from plant_hil.jitter.latency_sweep import run_sweep
from plant_hil.runs.results import read_trace
from plant_hil.runs.runner import RunError, RunOptions, run


@pytest.fixture(scope="module")
def short_stop(tmp_path_factory) -> Path:
    """dry_4w from 15 m/s: 1 s of unbraked rolling, then a stop in about 1.7 s (the run ends when the car stops)."""
    text = (data.folder("scenario") / "dry_4w.toml").read_text()
    assert "initial_speed_mps = 40.0" in text and "max_time_s = 20.0" in text
    path = tmp_path_factory.mktemp("sc4w") / "short_stop_4w.toml"
    path.write_text(text.replace("initial_speed_mps = 40.0", "initial_speed_mps = 15.0")
                    .replace("max_time_s = 20.0", "max_time_s = 5.0"))
    return path


def _run(scenario: Path, out: Path, *, bus: str = "virtual", link: str | None = None, faults: Path | None = None):
    extra = ["--link-faults", link] if link else []
    return run(RunOptions(scenario_path=scenario, out=out, bus=bus, mode="lockstep", figures=False, progress=False,
                          record=False, faults=faults, extra_vehicle_args=extra))


def _vehicle(out: Path) -> dict:
    return json.loads((out / "vehicle" / "vehicle_report.json").read_text())


def _ecu(out: Path) -> dict:
    return json.loads((out / "ecu" / "ecu_report.json").read_text())["counters"]


@pytest.fixture(scope="module")
def clean(short_stop, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    s = _run(short_stop, out)
    assert s["stop_distance_m"] is not None and s["fallback_periods"] == 0
    return s, out


@pytest.fixture(scope="module")
def command_2ms_bus(short_stop, tmp_path_factory):
    """A fault file's [command_path] (2 ms = 2 periods) on the two-process lockstep bus."""
    d = tmp_path_factory.mktemp("cmd2bus")
    faults = d / "cmd2.toml"
    faults.write_text('description = "BrakePressureCmd held 2 ms by the rig"\n[command_path]\ndelay_ms = 2.0\n')
    s = _run(short_stop, d / "run", bus="unixdgram", faults=faults)
    return s, d / "run"


def test_a_command_delay_of_n_periods_is_n_periods_of_end_to_end_latency_on_four_wheels(command_2ms_bus):
    s, out = command_2ms_bus
    rep = _vehicle(out)
    per = rep["end_to_end"]["periods"]  # k_applied - k_produced, in periods (the *_ns names are the summary's)
    assert per["count"] > 2000 and per["min_ns"] == per["max_ns"] == 2
    path = rep["link_faults"]["command_path"]
    assert path["dropped"] == 0 and path["delay_ns"]["min"] == path["delay_ns"]["max"] == 2_000_000
    # every command resolved its echo before the delay: each answered frame once, none unmatched
    frames = rep["frames"]
    assert frames["echo_unmatched"] == frames["echo_repeats"] == frames["no_echo"] == 0, frames
    assert per["count"] == frames["answers"] == path["delivered"] == path["pushed"] - 2  # two still in flight
    # the first two periods have no command yet: conventional braking, counted
    assert s["fallback_periods"] == 2 and rep["link_faults"]["sensor_path"] is None


def test_lockstep_path_faults_are_repeatable_across_buses_and_a_delay_changes_the_stop(short_stop, clean,
                                                                                      command_2ms_bus, tmp_path):
    (tmp_path / "cmd2.toml").write_text("[command_path]\ndelay_ms = 2.0\n")
    (tmp_path / "cmd20.toml").write_text("[command_path]\ndelay_ms = 20.0\n")
    s2 = _run(short_stop, tmp_path / "v2", link=str(tmp_path / "cmd2.toml"))
    bus2, bus_out = command_2ms_bus
    ours, theirs = (read_trace(d / "vehicle", "vehicle_trace.csv") for d in (tmp_path / "v2", bus_out))
    assert ours.keys() == theirs.keys() and len(ours["time_s"]) > 2000
    for col in ours:  # simulated time: the same delays on either bus, bit for bit
        assert (ours[col] == theirs[col]).all(), col
    s20 = _run(short_stop, tmp_path / "v20", link=str(tmp_path / "cmd20.toml"))
    d0, d2, d20 = clean[0]["stop_distance_m"], s2["stop_distance_m"], s20["stop_distance_m"]
    assert d2 == bus2["stop_distance_m"]
    # dead time in the loop costs distance: 20 periods more than 2, 2 more than none
    assert d0 < d2 < d20, (d0, d2, d20)
    # beyond the 4-bit echo's 16 frames: still every answer timed against its own frame (echo resolved on arrival)
    per = _vehicle(tmp_path / "v20")["end_to_end"]["periods"]
    assert s20["fallback_periods"] == 20 and per["count"] > 2000 and per["min_ns"] == per["max_ns"] == 20


def test_a_sensor_path_drop_is_counted_and_the_ecu_sees_the_gap_on_every_sensor_frame(short_stop, tmp_path):
    (tmp_path / "drop.toml").write_text("[sensor_path]\ndrop_probability = 0.02\nseed = 3\n")
    _run(short_stop, tmp_path / "run", link=str(tmp_path / "drop.toml"))
    rep, ecu = _vehicle(tmp_path / "run"), _ecu(tmp_path / "run")
    path = rep["link_faults"]["sensor_path"]
    assert path["dropped"] > 20 and path["pushed"] == path["dropped"] + path["delivered"] + path["in_flight"]
    assert path["in_flight"] == 0 and rep["frames"]["wheel_speed_sent"] == path["delivered"]
    trk = ecu["counter_tracker"]
    front, rear, ine = trk["WheelSpeedFront"], trk["WheelSpeedRear"], trk["Inertial"]
    # the period's frames go (or vanish) together: the ECU sees the same gaps on the front and the rear frame
    assert front == rear, (front, rear)
    skipped = ecu["rejected_by_cause"].get("COUNTER_SKIPPED", 0)  # a run of drops wider than the counter window
    assert front["accepted"] + front["skipped"] == path["delivered"] and 2 * front["skipped"] <= skipped
    assert 0 < front["lost"] <= path["dropped"]
    assert ine["lost"] > 0  # an Inertial frame in a dropped period is lost with it
    # every accepted front frame was answered, each once: the latency record has no holes the drops did not make
    assert rep["end_to_end"]["periods"]["count"] == front["accepted"]


def test_sweep_latency_on_four_wheels_measures_the_injected_periods(short_stop, tmp_path):
    doc = run_sweep(short_stop, [0.0, 3.0], tmp_path / "sw", controllers=("acm",), path="split", bus="virtual")
    assert doc["vehicle"] == "four_wheel" and len(doc["points"]) == 2
    p0, p3 = doc["points"]
    assert (p0["expected_periods"], p3["expected_periods"]) == (0, 3)
    assert (p3["sensor_delay_ms"], p3["command_delay_ms"]) == (1.0, 2.0)  # split: the odd period on the command
    for p in doc["points"]:
        m = p["measured_periods"]
        assert m["count"] > 2000 and m["min"] == m["max"] == p["expected_periods"], p
        assert p["iae"] is None and p["ratio_to_limit"] > 1.0
    assert p3["stop_distance_m"] > p0["stop_distance_m"]
    assert (tmp_path / "sw" / "latency_sweep.png").stat().st_size > 10_000


def test_the_offline_four_wheel_latency_sweep_equals_the_lockstep_rig(short_stop, tmp_path):
    """The command path offline (DelayedCommandLink4W) is the lockstep rig's, to the bit."""
    off = run_sweep(short_stop, [0.0, 2.0, 20.0], tmp_path / "off", controllers=("acm",), backend="offline")
    bus = run_sweep(short_stop, [2.0], tmp_path / "bus", controllers=("acm",), bus="virtual")
    p0, p2, p20 = off["points"]
    (b2,) = bus["points"]
    assert off["mode"] == "offline" and b2["measured_periods"]["min"] == b2["measured_periods"]["max"] == 2
    for key in ("stop_distance_m", "stop_time_s", "fallback_periods", "ratio_to_limit"):
        assert p2[key] == b2[key], key
    assert [p["fallback_periods"] for p in off["points"]] == [0, 2, 20]
    assert p0["stop_distance_m"] < p2["stop_distance_m"] < p20["stop_distance_m"]


def test_what_the_four_wheel_paths_refuse_they_say_before_anything_starts(short_stop, tmp_path, capsys):
    assert main(["sweep-latency", str(short_stop), "--backend", "offline", "--path", "sensor",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "field 'path'" in err and "'command' for an offline four-wheel sweep" in err, err
    (tmp_path / "bad.toml").write_text("[command_path]\ndelay_ms = -1.0\n")
    with pytest.raises(ConfigError, match="command_path.delay_ms"):
        _run(short_stop, tmp_path / "r1", bus="unixdgram", link=str(tmp_path / "bad.toml"))
    with pytest.raises(RunError, match="takes --link-faults FILE"):
        run(RunOptions(scenario_path=short_stop, out=tmp_path / "r2", bus="unixdgram", mode="lockstep",
                       progress=False, extra_vehicle_args=["--preroll-s", "0.1"]))
    assert not (tmp_path / "r1" / "ecu").exists() and not (tmp_path / "r2" / "ecu").exists()


def test_the_rigs_link_faults_hold_the_four_wheel_commands(tmp_path):
    """RigConfig.link_faults on the four-wheel vehicle: 5 ms on the command path is 5 periods of end-to-end
    latency in the node's record, and the first 5 periods brake conventionally."""
    from plant_hil.testing.rig import Rig, RigConfig

    cfg = RigConfig("paper_4w", bus="virtual", link_faults={"command_path": {"delay_ms": 5.0}})
    with Rig(cfg, workdir=tmp_path) as rig:
        rig.run_until(0.3)
        node = rig.node
        assert node.links is not None and node.links.sensor is None and node.links.command.in_flight == 5
        k = node.latency_arrays()
        answered = k["k_applied"] >= 0
        assert answered.sum() > 250 and ((k["k_applied"] - k["k_produced"])[answered] == 5).all()
        assert node.stats.fallback_periods == 5
