"""Per-sensor faults of the four-wheel rig (plant_hil.faults.wheel_sensor): the same faults offline and on the
lockstep bus give the same run bit for bit; the ECU then reports the lost sensor on the bus (degraded mode, lamp)."""

from __future__ import annotations

import can
import numpy as np
import pytest
from test_bus4w import lockstep_run, short_paper_4w

from ecu.comms import codec, dbc
from ecu.config4w import FourChannelConfig
from ecu.typed_config import ConfigError
from plant_hil.faults.wheel_sensor import load_sensor_faults
from plant_hil.runs.dbc_link4w import DbcLink4W
from plant_hil.runs.offline4w import simulate_4w

FAULTS = """
description = "rear-left wheel-speed sensor flags itself faulty during the stop; inertial sensor lost for 0.3 s"
[[sensor]]
sensor = "rl"
kind = "invalid"
start_s = 1.3
[[sensor]]
sensor = "inertial"
kind = "invalid"
start_s = 1.2
stop_s = 1.5
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    path = tmp_path_factory.mktemp("f") / "faults.toml"
    path.write_text(FAULTS)
    sc = short_paper_4w(2.0)
    dt = sc.run.control_period_s
    offline = simulate_4w(sc, "acm", link=DbcLink4W(dt), fault=load_sensor_faults(path, dt))
    app, node, bus = lockstep_run(sc, faults=load_sensor_faults(path, dt))
    return offline, app, node, bus


def test_offline_and_lockstep_with_the_same_sensor_faults_are_equal(runs):
    offline, _, node, _ = runs
    assert node.sensor_faults.applied_periods > 1000
    for name, col in node.veh.trace().items():
        np.testing.assert_array_equal(col, offline.trace[name], err_msg=name)
    assert offline.summary["sensor_fault"] == {"fl": False, "fr": False, "rl": True, "rr": False}


def test_the_lost_sensor_is_on_the_bus(runs):
    _, app, _, bus = runs
    sid = dbc.frame_id("AbsVehicleState")
    states = [codec.decode(can.Message(arbitration_id=f, data=d, is_extended_id=False))
              for f, d in bus.sent_by_ecu if f == sid]
    last = states[-1]
    assert last.sensor_fault == codec.WheelFlag.RL
    assert last.abs_warning_lamp and last.degraded_mode == codec.DegradedMode.REDUCED_ABS
    assert app.abs4.sensor_fault == [False, False, True, False]
    assert ("wheel_sensor_rl", True) in app.dtc_states()


@pytest.mark.parametrize("text, field", [
    ('[[sensor]]\nsensor = "rx"\n', "sensor"),
    ('[[sensor]]\nsensor = "inertial"\nkind = "zero"\n', "kind"),
    ('[[sensor]]\nsensor = "inertial"\nkind = "frozen"\n', "kind"),
    ('[[sensor]]\nsensor = "fl"\nstart_s = 2.0\nstop_s = 1.0\n', "stop_s"),
    ('[[sensor]]\nsensor = "fl"\nstart_s = -1.0\n', "start_s"),
    ('[[wheel]]\nsensor = "fl"\n', "wheel"),
])
def test_bad_sensor_fault_files_name_the_file_and_field(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"bad.toml.*{field}"):
        load_sensor_faults(path, 1e-3)


@pytest.mark.parametrize("kind, hold", [("zero", "sensor_zero_released_s"), ("frozen", "sensor_frozen_s")])
def test_a_sensor_that_dies_during_the_stop_is_latched_on_the_bus(tmp_path, kind, hold):
    """A wheel-speed sensor that reads 0 rad/s flagged valid (a lost tone-wheel signal), or keeps its last value (a
    stuck sensor), while the car brakes. Zero: its first frames are refused as implausible steps, then its channel
    lets the wheel go, and ``sensor_zero_released_s`` later the sensor is lost. Frozen: lost after
    ``sensor_frozen_s`` of equal values while the car decelerates. Then DTC, lamp, reduced ABS on the bus."""
    path = tmp_path / "dead.toml"
    path.write_text(f'[[sensor]]\nsensor = "fl"\nkind = "{kind}"\nstart_s = 1.3\n')
    sc = short_paper_4w(2.5)
    dt = sc.run.control_period_s
    app, node, bus = lockstep_run(sc, faults=load_sensor_faults(path, dt))
    assert app.abs4.sensor_fault == [True, False, False, False] and not any(app.abs4.comm_lost)
    assert ("wheel_sensor_fl", True) in app.dtc_states() and ("wheel_sensor_fr", False) in app.dtc_states()
    tr = app.trace.columns()
    latched = tr["sensor_fault_fl"] > 0.5
    assert latched[-1] and not tr["sensor_fault_fr"].any()
    # from the fault's start (vehicle time, as the ECU's trace): a few periods (the refused frames and the channel's
    # release for zero), then the rule's time
    t_latch = tr["ecu_time_s"][np.argmax(latched)] - 1.3
    hold_s = getattr(FourChannelConfig(), hold)
    assert hold_s < t_latch <= hold_s + 0.03, t_latch
    sid = dbc.frame_id("AbsVehicleState")
    last = [codec.decode(can.Message(arbitration_id=f, data=d, is_extended_id=False))
            for f, d in bus.sent_by_ecu if f == sid][-1]
    assert last.sensor_fault == codec.WheelFlag.FL
    assert last.abs_warning_lamp and last.degraded_mode == codec.DegradedMode.REDUCED_ABS
