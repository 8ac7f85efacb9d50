"""A four-wheel scenario on the bus, two processes (``python -m ecu --vehicle four_wheel`` and the four-wheel
vehicle) in lockstep: equal to the offline run through the DBC (``simulate_4w(..., link=DbcLink4W())``) bit for bit,
and the runner's summary carries the reference-speed error of the offline summary."""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest

from ecu.comms import dbc
from plant_hil.runs.dbc_link4w import DbcLink4W
from plant_hil.runs.offline4w import ecu_columns4w, simulate_4w
from plant_hil.runs.results import read_trace
from plant_hil.runs.runner import RunError, RunOptions, run
from plant_hil.vehicle.scenario4w import load_scenario4w, resolve_scenario4w_path

MAX_TIME_S = 1.5  # 1 s rolling, then the pedal and the first ABS cycles


@pytest.fixture(scope="module")
def short_file(tmp_path_factory):
    src = resolve_scenario4w_path("paper_4w")
    text = src.read_text()
    assert "max_time_s" not in tomllib.loads(text).get("run", {})
    path = tmp_path_factory.mktemp("sc") / "paper_4w_short.toml"
    path.write_text(text.replace("[run]\n", f"[run]\nmax_time_s = {MAX_TIME_S}\n", 1))
    return path


@pytest.fixture(scope="module")
def bus_run(short_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    summary = run(RunOptions(scenario_path=short_file, out=out, mode="lockstep", figures=False, progress=False,
                             timeout_s=300.0))
    return summary, out


def test_lockstep_bus_run_equals_offline_through_the_dbc(short_file, bus_run):
    summary, out = bus_run
    sc = load_scenario4w(short_file)
    assert sc.run.max_time_s == MAX_TIME_S
    offline = simulate_4w(sc, "acm", link=DbcLink4W(sc.run.control_period_s))
    trace = read_trace(out)
    assert summary["fallback_periods"] == 0 and summary["vehicle"] == "four_wheel"
    assert len(trace["time_s"]) == len(offline.trace["time_s"]) > 1000
    for name, col in offline.trace.items():
        np.testing.assert_array_equal(trace[name], col, err_msg=name)
    assert set(ecu_columns4w()) <= set(trace)
    for key in ("reference_speed_error_rms", "reference_speed_error_max", "stop_distance_m", "switches_per_wheel"):
        assert summary[key] == offline.summary[key], key
    assert summary["reference_speed_error_periods"] > 100  # ABS regulated above 5 m/s in this window
    # every participant accounted for: the senders' own counts, each receiver by name, nothing lost in lockstep
    drops = summary["bus_drops"]
    assert set(drops) == {"ecu", "vehicle"} and all(d["tx_frames"] > 1000 and d["tx_dropped"] == 0
                                                    for d in drops.values()), drops


def test_the_bus_log_carries_the_four_wheel_frames_at_their_cycle_times(bus_run):
    import can

    _, out = bus_run
    counts: dict[int, int] = {}
    with can.LogReader(str(out / "bus.log")) as log:
        for msg in log:
            counts[msg.arbitration_id] = counts.get(msg.arbitration_id, 0) + 1
    periods = counts[dbc.frame_id("WheelSpeedFront")]
    assert periods > 2000
    for name in ("WheelSpeedRear", "BrakePressureCmd"):
        assert counts[dbc.frame_id(name)] == periods, name
    for name in ("Inertial", "AbsVehicleState", "AbsWheelSpeeds", "AbsWheelStatus", "VehicleTruth4W"):
        expected = periods * 1e-3 / dbc.cycle_time_s(name)
        assert abs(counts[dbc.frame_id(name)] - expected) <= 1, name
    assert dbc.frame_id("WheelSpeed") not in counts and dbc.frame_id("BrakeCmd") not in counts


def test_four_wheel_run_refuses_what_it_does_not_support(short_file, tmp_path):
    # a vehicle option of the quarter car's node: the four-wheel vehicle takes --link-faults (and --sensor-faults,
    # --faults through the run's own options)
    opts = RunOptions(scenario_path=short_file, out=tmp_path, mode="lockstep", progress=False,
                      extra_vehicle_args=["--preroll-s", "0.1"])
    with pytest.raises(RunError, match="four-wheel scenario's vehicle takes --link-faults FILE"):
        run(dataclasses.replace(opts))


def test_the_live_dashboard_of_the_four_wheel_rig_follows_the_run(bus_run, tmp_path):
    """The four-wheel listener on the run's bus log (as it listens live): one sample per frame on the ECU's clock,
    the reference speed where the trace has it, the four-wheel views."""
    import can
    from test_dashboard import Rrd

    from plant_hil.dashboard.bus_listener import replay_log
    from plant_hil.dashboard.four_wheel import WHEELS

    _, out = bus_run
    rrd_path, listener = replay_log(out / "bus.log", tmp_path / "d.rrd", vehicle="four_wheel")
    assert listener.rejected == 0 and listener.origin_source == "VehicleTruth"
    with can.LogReader(str(out / "bus.log")) as reader:
        ids = [m.arbitration_id for m in reader]
    rrd = Rrd(rrd_path)
    assert "reference vs true speed" in rrd.view_names
    state, cmd = ids.count(dbc.frame_id("AbsVehicleState")), ids.count(dbc.frame_id("BrakePressureCmd"))
    assert state > 100 and cmd > 1000
    # the origin is the run's start: nothing before braking-start filtering drops a sample of the run
    assert rrd.rows["/speed/reference_mps"] == state
    for w in WHEELS:
        assert rrd.rows[f"/pressure/{w}/command_bar"] == cmd, w
    t_ns, ref = rrd.column("/speed/reference_mps", "Scalars:scalars")
    trace = read_trace(out)
    period = dbc.cycle_time_s("BrakePressureCmd")
    k = np.clip(np.searchsorted(trace["time_s"], np.asarray(t_ns) * 1e-9 - period / 2), 0, len(trace["time_s"]) - 1)
    # the frame's signal resolution (0.005 m/s) and at most one period of the estimate's change apart
    bound = 0.0025 + np.max(np.abs(np.diff(trace["reference_speed_mps"])))
    np.testing.assert_array_less(np.abs(np.asarray(ref, dtype=float).ravel() - trace["reference_speed_mps"][k]),
                                 bound + 1e-9)
