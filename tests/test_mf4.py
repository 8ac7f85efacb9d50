"""MDF4 recordings: the bus log as MF4 (python-can's writer, in blocks) equals the run's candump log frame for
frame; the trace as MF4 (named channels with units, asammdf) equals trace.csv; abs-hil view opens it."""

from __future__ import annotations

import shutil
import subprocess
import sys

import can
import numpy as np
import pytest
from asammdf import MDF

from plant_hil import data
from plant_hil.can_logs import enable_can_mf4, log_reader
from plant_hil.dashboard import from_trace
from plant_hil.nodes.mf4_bus_log import BlockMF4Writer
from plant_hil.runs.mf4 import (
    Mf4Error,
    Mf4Group,
    read_mf4_channels,
    read_trace_mf4,
    trace_unit,
    write_mf4_channels,
    write_mf4_groups,
)
from plant_hil.runs.options import BUS_LOG_FORMATS, parse_formats
from plant_hil.runs.results import read_trace
from plant_hil.runs.runner import RunOptions, run

MAX_TIME_S = 0.6  # a short lockstep run: ~600 periods, ~2000 frames


def _frames_of(path):
    with log_reader(path) as reader:
        return list(reader)


def _same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, bytes(a.data), a.is_remote_frame, a.is_error_frame, a.is_fd,
            a.dlc) == (b.arbitration_id, b.is_extended_id, bytes(b.data), b.is_remote_frame, b.is_error_frame,
                       b.is_fd, b.dlc)


def _timestamps_agree(text_ts: np.ndarray, mf4_ts: np.ndarray) -> None:
    """candump writes microseconds (rounded: half a microsecond off at most); MF4 stores float64 seconds since
    its start time, so a timestamp comes back within a few float64 steps of an epoch time."""
    tol = 0.5e-6 + 4 * np.spacing(np.abs(text_ts))
    bad = np.nonzero(np.abs(text_ts - mf4_ts) > tol)[0]
    assert not len(bad), (bad[:5], text_ts[bad[:5]], mf4_ts[bad[:5]])


@pytest.fixture(scope="module")
def mf4_run(tmp_path_factory):
    """One short lockstep run writing every bus log format and both trace formats."""
    d = tmp_path_factory.mktemp("mf4_run")
    text = (data.folder("scenario") / "paper.toml").read_text()
    scenario = d / "paper_short.toml"
    scenario.write_text(text.replace("[run]\n", f"[run]\nmax_time_s = {MAX_TIME_S}\n", 1))
    out = d / "out"
    summary = run(RunOptions(scenario_path=scenario, out=out, mode="lockstep", figures=False, progress=False,
                             bus_log_formats=("log", "asc", "mf4"), trace_format="both"))
    return out, summary


def test_the_mf4_bus_log_holds_the_text_logs_frames(mf4_run):
    out, summary = mf4_run
    text = _frames_of(out / "bus.log")
    enable_can_mf4()
    with can.MF4Reader(str(out / "bus.mf4")) as reader:
        mf4 = list(reader)
    assert len(text) > 3 * summary["steps"]  # WheelSpeed and BrakeCmd every period, more every ten
    assert len(mf4) == len(text)
    assert all(_same_frame(a, b) for a, b in zip(text, mf4))
    _timestamps_agree(np.array([m.timestamp for m in text]), np.array([m.timestamp for m in mf4]))
    assert len(_frames_of(out / "bus.asc")) == len(text)


def test_asammdf_reads_the_bus_log_as_can_bus_channels(mf4_run):
    out, _ = mf4_run
    text = _frames_of(out / "bus.log")
    with MDF(out / "bus.mf4") as mdf:
        ids = mdf.get("CAN_DataFrame.ID", 0)
        length = mdf.get("CAN_DataFrame.DataLength", 0).samples
        data_bytes = mdf.get("CAN_DataFrame.DataBytes", 0).samples
        start_s = mdf.header.start_time.timestamp()
        assert mdf.groups[0].channel_group.acq_source.bus_type == 2  # CAN (ASAM MDF 4.1 SI block)
    assert list(ids.samples) == [m.arbitration_id for m in text]
    assert [bytes(data_bytes[i][:length[i]]) for i in range(len(text))] == [bytes(m.data) for m in text]
    _timestamps_agree(np.array([m.timestamp for m in text]), ids.timestamps + start_s)


def test_the_mf4_trace_equals_the_csv_trace(mf4_run):
    out, _ = mf4_run
    csv = read_trace(out)
    time_s, channels = read_mf4_channels(out / "trace.mf4")
    assert list(channels) == [c for c in csv if c != "time_s"]
    np.testing.assert_array_equal(time_s, csv["time_s"])
    for name, (values, _) in channels.items():
        np.testing.assert_array_equal(values.astype(np.float64), csv[name], err_msg=name)  # the same floats, NaN too
    units = {n: u for n, (_, u) in channels.items()}
    assert (units["torque_cmd_nm"], units["vehicle_speed_mps"], units["wheel_speed_radps"], units["distance_m"],
            units["slip"]) == ("Nm", "m/s", "rad/s", "m", "")
    with MDF(out / "trace.mf4") as mdf:
        assert mdf.get_channel_unit("time") == "s"
        assert "paper_short.toml" in mdf.header.comment and "--lockstep" in mdf.header.comment


def test_view_builds_the_same_dashboard_from_the_mf4_trace(mf4_run, tmp_path):
    from test_dashboard import Rrd

    out, _ = mf4_run
    only_mf4, only_csv = tmp_path / "mf4", tmp_path / "csv"
    for d, trace in ((only_mf4, "trace.mf4"), (only_csv, "trace.csv")):
        d.mkdir()
        shutil.copy(out / trace, d / trace)
        shutil.copy(out / "summary.json", d / "summary.json")
    rrd_mf4, how = from_trace.ensure_recording(only_mf4)
    assert how == "built from trace.mf4"
    rrd_csv, _ = from_trace.ensure_recording(only_csv)
    a, b = Rrd(rrd_mf4), Rrd(rrd_csv)
    assert a.rows == b.rows and len(a.rows) > 10  # the same entities, as many samples each
    assert sorted(a.view_names) == sorted(b.view_names) and a.view_names
    for path in a.batches:
        if any("Scalars:scalars" in rb.schema.names for rb in a.batches[path]):
            ta, va = a.scalars(path)
            tb, vb = b.scalars(path)
            np.testing.assert_array_equal(ta, tb)
            np.testing.assert_array_equal(va, vb, err_msg=path)


def test_view_command_opens_a_run_folder_with_an_mf4_trace(mf4_run, tmp_path, capsys):
    from plant_hil.cli.main import main

    out, _ = mf4_run
    (tmp_path / "run").mkdir()
    for name in ("trace.mf4", "summary.json"):
        shutil.copy(out / name, tmp_path / "run" / name)
    assert main(["view", str(tmp_path / "run"), "--viewer", "none"]) == 0
    assert "built from trace.mf4" in capsys.readouterr().out
    assert (tmp_path / "run" / "dashboard.rrd").stat().st_size > 0


def test_four_wheel_trace_mf4_carries_the_wheel_columns_units(tmp_path):
    from test_bus4w import short_paper_4w

    from plant_hil.runs.offline4w import simulate_4w
    from plant_hil.runs.results import write_traces

    res = simulate_4w(short_paper_4w(0.3), "acm")
    write_traces(tmp_path, res.trace, "both", "simulate_4w paper_4w 0.3 s")
    back, csv = read_trace_mf4(tmp_path / "trace.mf4"), read_trace(tmp_path)
    assert list(back) == list(csv)
    for name, values in back.items():
        np.testing.assert_array_equal(values, csv[name], err_msg=name)
    _, channels = read_mf4_channels(tmp_path / "trace.mf4")
    assert channels["wheel_pressure_bar_fl"][1] == "bar" and channels["normal_load_n_rr"][1] == "N"
    assert channels["reference_accel_mps2"][1] == "m/s^2" and channels["slip_ecu_fl"][1] == ""
    t_mf4, cols_mf4 = from_trace.load_trace(tmp_path)  # the CSV where both exist ...
    (tmp_path / "trace.csv").unlink()
    t_only, cols_only = from_trace.load_trace(tmp_path)  # ... the MF4 alone gives the same columns
    np.testing.assert_array_equal(t_mf4, t_only)
    assert list(cols_only) == list(cols_mf4)


@pytest.mark.parametrize(("column", "unit"), [
    ("time_s", "s"), ("exec_time_us", "us"), ("torque_cmd_nm", "Nm"), ("wheel_speed_true_radps_rl", "rad/s"),
    ("accel_offset_mps2", "m/s^2"), ("force_long_n_fr", "N"), ("heading_rad", "rad"), ("V_model_3", ""),
    ("mu_hat_fl", ""), ("abs_active", ""), ("slip", ""),
])
def test_trace_units_come_from_the_column_names(column, unit):
    assert trace_unit(column) == unit


def test_channels_in_several_groups_round_trip_with_their_dtypes(tmp_path):
    """The writer a DAQ recording uses: a group per time base, integer and float channels as they are."""
    t1 = np.arange(50) * 1e-3
    t10 = np.arange(5) * 1e-2
    counts = np.arange(50, dtype=np.uint16)
    slip = np.linspace(0.0, 0.2, 5)
    slip[2] = np.nan
    path = write_mf4_groups(tmp_path / "daq.mf4", [
        Mf4Group(t1, {"cycle_counter": (counts, "")}, name="1 ms", comment="event 1 ms"),
        Mf4Group(t10, {"slip": (slip, ""), "torque_nm": (slip * 1e3, "Nm")}, name="10 ms"),
    ], comment="a DAQ test")
    t, ch = read_mf4_channels(path, 0)
    np.testing.assert_array_equal(t, t1)
    assert ch["cycle_counter"][0].dtype == np.uint16
    np.testing.assert_array_equal(ch["cycle_counter"][0], counts)
    t, ch = read_mf4_channels(path, 1)
    np.testing.assert_array_equal(t, t10)
    np.testing.assert_array_equal(ch["slip"][0], slip)
    assert ch["torque_nm"][1] == "Nm"
    with pytest.raises(Mf4Error, match="no channel group 2"):
        read_mf4_channels(path, 2)
    with pytest.raises(Mf4Error, match="'x' has"):
        write_mf4_channels(tmp_path / "bad.mf4", t1, {"x": (np.zeros(3), "")})


def test_block_writer_writes_what_python_cans_writer_writes(tmp_path):
    """Classic and FD frames, extended IDs, remote and error frames in between, a frame without a timestamp:
    the block writer's file reads back as python-can's own writer's, frame for frame."""
    msgs = []
    for k in range(700):
        if k % 97 == 5:
            msgs.append(can.Message(timestamp=100.0 + k * 1e-4, arbitration_id=0x123, is_remote_frame=True, dlc=4,
                                    is_extended_id=False))
        elif k % 211 == 7:
            msgs.append(can.Message(timestamp=100.0 + k * 1e-4, is_error_frame=True, arbitration_id=0x20000080))
        else:
            fd = k % 5 == 0
            msgs.append(can.Message(timestamp=None if k == 300 else 100.0 + k * 1e-4, arbitration_id=0x1ABCDE00 + k
                                    if k % 3 == 0 else 0x100 + k % 50, is_extended_id=k % 3 == 0, is_fd=fd,
                                    bitrate_switch=fd and k % 2 == 0, data=bytes(range(k % 9 if not fd else 12)),
                                    is_rx=k % 4 != 0))
    enable_can_mf4()
    for writer in (can.MF4Writer(tmp_path / "own.mf4"), BlockMF4Writer(tmp_path / "block.mf4", block_frames=64)):
        for m in msgs:
            writer.on_message_received(m)
        writer.stop()
    own, block = _frames_of(tmp_path / "own.mf4"), _frames_of(tmp_path / "block.mf4")
    assert len(block) == len(own) == len(msgs)
    assert all(_same_frame(a, b) and a.is_rx == b.is_rx and a.bitrate_switch == b.bitrate_switch
               for a, b in zip(own, block))
    # the same relative times (each file has its own start time)
    np.testing.assert_allclose(np.diff([m.timestamp for m in block]), np.diff([m.timestamp for m in own]),
                               atol=1e-6)


def test_bus_log_formats_are_checked():
    assert parse_formats("mf4, asc,mf4", BUS_LOG_FORMATS, "--x") == ("mf4", "asc")
    with pytest.raises(ValueError, match="trc: expected one or more of log, asc, blf, mf4"):
        parse_formats("asc,trc", BUS_LOG_FORMATS, "--bus-log-format")
    with pytest.raises(ValueError, match="nothing given"):
        parse_formats(",", BUS_LOG_FORMATS, "--bus-log-format")


def test_run_refuses_an_unknown_bus_log_format_before_it_starts(tmp_path, capsys):
    from plant_hil.cli.main import main

    assert main(["run", "paper", "--lockstep", "--bus-log-format", "asc,mdf", "--out", str(tmp_path / "o")]) == 2
    assert "--bus-log-format: mdf" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_nodes_import_python_can_without_asammdf():
    """The ECU, the vehicle, the CLI and a recorder without bus.mf4 do not pay for asammdf (pandas) at start;
    a process that needs python-can's MF4 classes gets them back."""
    code = (
        "import sys\n"
        "import ecu.__main__, plant_hil.__main__, plant_hil.cli.main, plant_hil.nodes.bus_recorder\n"
        "import can\n"
        "print(sorted(m for m in ('asammdf', 'pandas') if sys.modules.get(m) is not None), can.io.mf4.asammdf)\n"
        "import asammdf\n"
        "from plant_hil.can_logs import enable_can_mf4\n"
        "enable_can_mf4()\n"
        "w = can.MF4Writer(sys.argv[1]); w.on_message_received(can.Message(arbitration_id=5, data=b'ab')); w.stop()\n"
        "print([bytes(m.data) for m in can.LogReader(sys.argv[1])])\n"
    )
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        done = subprocess.run([sys.executable, "-c", code, f"{d}/x.mf4"], capture_output=True, text=True,
                              timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["[] None", "[b'ab']"]


@pytest.mark.parametrize("module", ["ecu", "plant_hil", "plant_hil.testing.rt_tap", "plant_hil.testing.rt_probe",
                                    "plant_hil.testing.rt_plant", "plant_hil.testing.ecu_build_main",
                                    "plant_hil.faults.injector"])
def test_a_child_process_of_the_rig_imports_neither_asammdf_nor_the_rig(module):
    """What ``python -m MODULE`` imports before its main runs (its packages first, as -m does): not asammdf
    (pandas), not can_remote (until a remote bus is opened) and not the rig, which a real-time rig's start waits
    for in each of its processes."""
    code = ("import runpy, sys\n"
            "runpy.run_module(sys.argv[1])\n"
            "print(sorted(m for m in ('asammdf', 'pandas', 'can_remote', 'plant_hil.testing.rig')"
            " if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", code, module], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["[]"], done.stdout


def test_simulate_writes_the_same_trace_as_mf4(tmp_path, capsys):
    from plant_hil.cli.main import main

    text = (data.folder("scenario") / "paper.toml").read_text()
    scenario = tmp_path / "paper_short.toml"
    scenario.write_text(text.replace("[run]\n", "[run]\nmax_time_s = 0.3\n", 1))
    for fmt in ("csv", "mf4"):
        assert main(["simulate", str(scenario), "--no-figures", "--trace-format", fmt, "--out",
                     str(tmp_path / fmt)]) == 0
    assert not (tmp_path / "mf4" / "trace.csv").exists() and not (tmp_path / "csv" / "trace.mf4").exists()
    csv, mf4 = read_trace(tmp_path / "csv"), read_trace_mf4(tmp_path / "mf4" / "trace.mf4")
    assert list(mf4) == list(csv) and len(csv["time_s"]) == 301
    for name in csv:
        np.testing.assert_array_equal(mf4[name], csv[name], err_msg=name)


def test_run_options_name_a_format_they_cannot_write(tmp_path):
    for bad in ({"bus_log_formats": ("asc", "csv")}, {"trace_format": "parquet"}):
        with pytest.raises(ValueError, match="csv|parquet"):
            run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path / "o",
                           mode="lockstep", progress=False, **bad))
    assert not (tmp_path / "o").exists()
