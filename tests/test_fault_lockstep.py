"""Faults must not change the stop: lockstep runs of the paper scenario under every shipped fault file
and every corruption kind alone, a hypothesis property over random mixes, and kill -9 of the ECU at a random
time. Lockstep is deterministic, so each run is compared with the clean run made in this session (not with
fixed numbers: the controller may change)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu.comms import codec, dbc, e2e
from ecu.rx_guard import GuardedReceiver
from ecu.safety import SafetyConfig, wheel_speed_plausibility
from plant_hil import data
from plant_hil.faults.config import CORRUPT_KINDS, load_fault_plan
from plant_hil.runs.results import read_trace
from plant_hil.runs.runner import RunOptions, run

REPO = Path(__file__).resolve().parents[1]
SCENARIO = data.folder("scenario") / "paper.toml"
# the quarter car's fault files (the four-wheel rig's: tests/test_fault_4w.py)
FAULT_FILES = sorted(p for p in data.folder("faults").glob("*.toml")
                     if getattr(load_fault_plan(p).vehicle_frames, "vehicle", "quarter_car") == "quarter_car")
WHEEL_ID = dbc.frame_id("WheelSpeed")
MAX_DELTA = e2e.config("WheelSpeed").max_delta_counter


def _lockstep(out: Path, faults: Path | None, record: bool = False) -> dict:
    return run(RunOptions(scenario_path=SCENARIO, out=out, bus="remote", mode="lockstep", figures=False,
                          progress=False, record=record, faults=faults))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    s = _lockstep(tmp_path_factory.mktemp("clean"), None)
    assert s["fallback_periods"] == 0 and s["switches"]
    return s


def _assert_like_clean(s: dict, clean: dict, what: str) -> None:
    assert abs(s["iae"] / clean["iae"] - 1) <= 0.05, (what, s["iae"], clean["iae"])
    assert abs(s["stop_distance_m"] - clean["stop_distance_m"]) <= 0.5, (what, s["stop_distance_m"])
    assert [to for _, to in s["switches"]] == [to for _, to in clean["switches"]], (what, s["switches"])
    assert s["fallback_periods"] == 0, what


def _reports(out: Path) -> tuple[dict, dict, dict]:
    ecu = json.loads((out / "ecu" / "ecu_report.json").read_text())["counters"]
    plant = json.loads((out / "vehicle" / "vehicle_report.json").read_text())
    inj = json.loads((out / "injector" / "injector_report.json").read_text())
    return ecu, plant, inj


def _copies(inj: dict, frame: str) -> int:
    return sum(s["sent"] for s in inj["sent"] if s.get("frame") == frame and s["kind"] != "babble")


# ------------------------------------------------------------------------- every corruption kind alone
KIND_EXTRA = {"bit_flip": "bits = 2\n", "wrong_dlc": "dlc = 6\n", "replay": "age_frames = 4\n"}


@pytest.mark.parametrize("kind", CORRUPT_KINDS)
def test_each_corruption_kind_alone_leaves_the_stop_as_clean(tmp_path, clean, kind):
    """One kind on both E2E frames (WheelSpeed every 7th, BrakeCmd every 5th, the issue's heaviest rates)."""
    f = tmp_path / "f.toml"
    extra = KIND_EXTRA.get(kind, "")
    f.write_text(f'seed = 3\n[[corrupt]]\nframe = "WheelSpeed"\nkind = "{kind}"\nevery_n = 7\n{extra}'
                 f'[[corrupt]]\nframe = "BrakeCmd"\nkind = "{kind}"\nevery_n = 5\n{extra}')
    s = _lockstep(tmp_path / "run", f)
    _assert_like_clean(s, clean, kind)
    ecu, plant, inj = _reports(tmp_path / "run")
    wheel_copies, cmd_copies = _copies(inj, "WheelSpeed"), _copies(inj, "BrakeCmd")
    assert wheel_copies > 900 and cmd_copies > 1000
    if kind == "stuck_counter":
        # E2E cannot reject a stuck copy whose counter lands 1..max delta ahead (its content is a genuine
        # frame's): some are taken, each in place of the genuine frame with that counter.
        assert ecu["rejected_frames"] + ecu["accepted_frames"] == plant["frames"]["wheel_speed_sent"] + wheel_copies
        return
    # every copy rejected, every genuine frame accepted: nothing used but what the vehicle sent
    assert ecu["rejected_frames"] == wheel_copies and ecu["accepted_frames"] == plant["frames"]["wheel_speed_sent"]
    assert plant["frames"]["command_rx_rejected"] == cmd_copies
    assert plant["frames"]["command_rx_accepted"] == ecu["cycles"]  # one command per ECU cycle, all taken
    assert ecu["counter_tracker"]["WheelSpeed"]["lost"] == 0


def test_babble_on_the_wheel_speed_id_leaves_the_stop_as_clean(tmp_path, clean):
    f = tmp_path / "f.toml"
    f.write_text('seed = 7\n[[babble]]\nframe = "WheelSpeed"\nrate_hz = 1000.0\npayload = "random"\n'
                 'start_s = 2.0\nstop_s = 2.5\n')
    s = _lockstep(tmp_path / "run", f)
    _assert_like_clean(s, clean, "babble")
    ecu, plant, inj = _reports(tmp_path / "run")
    assert inj["sent"][0]["sent"] == 500  # on simulated time: exactly the window
    assert ecu["rejected_frames"] == 500 and ecu["accepted_frames"] == plant["frames"]["wheel_speed_sent"]


# ---------------------------------------------------------------------------------- every shipped file
REMOVES = {"kill_ecu.toml", "kill_restart_ecu.toml", "stop_bus_server.toml"}
# Path faults that lose genuine sensor frames (no copies): the ECU fails safe by its documented rule.
LOSES_SENSOR = {"sensor_dropout.toml", "sensor_outage.toml"}


@pytest.mark.parametrize("path", FAULT_FILES, ids=lambda p: p.name)
def test_every_shipped_fault_file(tmp_path, clean, path):
    plan = load_fault_plan(path)
    s = _lockstep(tmp_path / "run", path, record=bool(plan.events))  # the bus log: the record of a killed ECU
    if path.name in REMOVES:
        assert plan.events  # the file removes the ECU or the bus: what the report says must be what happened
        if plan.stops_bus:
            assert s["vehicle_outcome"] == "bus_lost"
            return
        tr = read_trace(tmp_path / "run" / "vehicle", "vehicle_trace.csv")
        assert s["fallback_periods"] == int(np.count_nonzero(tr["fallback_active"] > 0.5)) > 0
        kill_s = plan.events[0].at_s
        assert s["first_fallback_s"] >= kill_s
        # before the kill the run is the clean one
        before = [to for t, to in s["switches"] if t < kill_s - 0.02]
        assert before == [to for t, to in clean["switches"] if t < kill_s - 0.02]
        assert s["ecu_record"]["source"] in ("ecu_trace_stream+bus_log", "bus_log")
        return
    if path.name in LOSES_SENSOR:
        ecu = json.loads((tmp_path / "run" / "ecu" / "ecu_report.json").read_text())["counters"]
        plant = json.loads((tmp_path / "run" / "vehicle" / "vehicle_report.json").read_text())
        lost = plant["frames"]["wheel_speed_produced"] - plant["frames"]["wheel_speed_sent"]
        # every frame that reached the ECU was accepted or rejected by its cause (a counter jump past a gap)
        assert lost > 0 and ecu["accepted_frames"] + ecu["rejected_frames"] == plant["frames"]["wheel_speed_sent"]
        assert set(ecu["rejected_by_cause"]) <= {"COUNTER_SKIPPED", "COUNTER_REPEATED"}  # a gap of 16: same counter
        # the ECU still ran one cycle per vehicle period (LockstepTick), so the gaps were empty cycles ...
        assert ecu["cycles"] == plant["frames"]["wheel_speed_produced"]
        # ... and it failed safe on them; the vehicle then braked conventionally, as its report says
        assert ecu["failsafe_entered"] >= 1
        tr = read_trace(tmp_path / "run" / "vehicle", "vehicle_trace.csv")
        assert s["fallback_periods"] == int(np.count_nonzero(tr["fallback_active"] > 0.5)) > 0
        return
    assert plan.injects
    _assert_like_clean(s, clean, path.name)
    ecu, plant, inj = _reports(tmp_path / "run")
    assert ecu["accepted_frames"] == plant["frames"]["wheel_speed_sent"]  # no genuine frame lost, no copy taken
    assert plant["frames"]["command_rx_accepted"] == ecu["cycles"]


# ------------------------------------------------------------------ property: random mixes in lockstep
def _detectable_age(a: int) -> bool:
    return not 1 <= (-a) % 16 <= MAX_DELTA


window = st.tuples(st.floats(0.0, 5.0), st.floats(0.3, 7.0)).map(lambda t: (round(t[0], 3), round(t[0] + t[1], 3)))
rate = st.one_of(st.integers(2, 40).map(lambda n: {"every_n": n}),
                 st.floats(0.02, 0.5).map(lambda p: {"probability": round(p, 3)}))


@st.composite
def corrupt_table(draw):
    kind = draw(st.sampled_from(CORRUPT_KINDS))
    t = {"frame": draw(st.sampled_from(["WheelSpeed", "BrakeCmd"])), "kind": kind, **draw(rate)}
    start, stop = draw(window)
    t["start_s"], t["stop_s"] = start, stop
    if kind == "bit_flip":
        t["bits"] = draw(st.integers(1, 3))
    elif kind == "wrong_dlc":
        t["dlc"] = draw(st.integers(0, 7))
    elif kind == "replay":
        t["age_frames"] = draw(st.integers(1, 40).filter(_detectable_age))
    return t


@st.composite
def fault_plan(draw):
    doc = {"seed": draw(st.integers(0, 2**16)), "corrupt": draw(st.lists(corrupt_table(), min_size=1, max_size=3))}
    if draw(st.booleans()):
        start, stop = draw(window)
        doc["babble"] = [{"frame": "WheelSpeed", "rate_hz": draw(st.sampled_from([300.0, 1000.0, 3000.0])),
                          "payload": draw(st.sampled_from(["random", "zeros", "ones"])), "start_s": start,
                          "stop_s": stop}]
    return doc


def _toml(doc: dict) -> str:
    def val(v):
        return json.dumps(v) if isinstance(v, str) else repr(v)

    lines = [f"seed = {doc['seed']}"]
    for table in ("corrupt", "babble"):
        for item in doc.get(table, []):
            lines.append(f"[[{table}]]")
            lines += [f"{k} = {val(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


def _content(payload: int) -> bytes:
    """What a WheelSpeed frame says (SensorStatus and the signals), without its CRC and counter."""
    b = payload.to_bytes(8, "little", signed=True)
    return bytes([b[1] & 0xF0]) + b[2:]


PROPERTY_RUNS = {"n": 0}


@settings(max_examples=4, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(doc=fault_plan())
def test_random_fault_mixes_never_use_an_invalid_frame_and_keep_the_stop(tmp_path_factory, clean, doc):
    tmp = tmp_path_factory.mktemp("mix")
    f = tmp / "f.toml"
    f.write_text(_toml(doc))
    s = _lockstep(tmp / "run", f, record=True)
    out = tmp / "run"
    ecu = json.loads((out / "ecu" / "ecu_report.json").read_text())["counters"]
    genuine = np.load(out / "vehicle" / "latency.npz")["payload"]
    # The ECU's receive check, replayed over the bus log (every WheelSpeed-ID frame comes from the rig's
    # loop in lockstep, so the log has the ECU's order): what it accepts is what the ECU used.
    safety = SafetyConfig()
    rx = GuardedReceiver(["WheelSpeed"], resync_frames=safety.resync_frames,
                         plausibility={"WheelSpeed": wheel_speed_plausibility(safety)})
    accepted = [int.from_bytes(m.data, "little", signed=True) for m in can.LogReader(str(out / "bus.log"))
                if m.arbitration_id == WHEEL_ID and type(rx.decode(m)) is codec.WheelSpeed]
    assert len(accepted) == ecu["accepted_frames"]
    genuine_content = {_content(int(p)) for p in genuine}
    assert all(_content(p) in genuine_content for p in accepted)  # no invalid content ever used
    stuck = any(t["kind"] == "stuck_counter" and t["frame"] == "WheelSpeed" for t in doc["corrupt"])
    if not stuck:  # exactly the genuine frames, in order, nothing lost
        assert accepted == [int(p) for p in genuine[:len(accepted)]] and len(accepted) == len(genuine)
    if s["fallback_periods"] == 0:
        _assert_like_clean(s, clean, json.dumps(doc))
    else:
        # The vehicle braked conventionally (the ECU stopped answering, or said FailSafe): the report says so.
        tr = read_trace(out / "vehicle", "vehicle_trace.csv")
        assert s["fallback_periods"] == int(np.count_nonzero(tr["fallback_active"] > 0.5))
        assert s["first_fallback_s"] is not None and math.isfinite(s["stop_distance_m"])
    PROPERTY_RUNS["n"] += 1


# ------------------------------------------------------------------------ kill -9 at a random time
@settings(max_examples=2, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(kill_s=st.floats(0.3, 5.5).map(lambda t: round(t, 3)))
def test_kill_9_leaves_a_record_from_what_survives(tmp_path_factory, clean, kill_s):
    from ecu.measurement import read_stream
    from plant_hil.runs.ecu_record import switch_events_from_bus_log

    tmp = tmp_path_factory.mktemp("kill")
    f = tmp / "kill.toml"
    f.write_text(f'[[events]]\nat_s = {kill_s}\naction = "kill_ecu"\n')
    s = _lockstep(tmp / "run", f, record=True)
    out = tmp / "run"
    fired = s["faults"]["events"][0]["sim_s"]
    assert fired >= kill_s
    rec = s["ecu_record"]
    assert rec["source"] == "ecu_trace_stream+bus_log" and rec["stream_agrees_with_bus_log"]
    assert not (out / "ecu" / "ecu_report.json").exists()  # SIGKILL: the ECU said nothing at the end
    bus = switch_events_from_bus_log(out / "bus.log", clean["control_period_s"])
    assert [to for _, to in s["switches"]] == [e["to"] for e in bus]
    assert all(abs(t - e["time_s"]) <= 0.0021 for (t, _), e in zip(s["switches"], bus))
    # the ECU's own trace, up to its last cycle: readable, and it ends where the ECU was killed
    cols, events = read_stream(out / "ecu" / "ecu_trace.stream")
    assert rec["trace_rows"] == len(cols["time_s"]) > 0
    assert fired - 0.05 <= cols["time_s"][-1] <= fired + 0.05
    assert [e["to"] for e in events[:len(bus)]] == [e["to"] for e in bus]
    # before the kill the run is the clean one (lockstep), and trace.csv has the ECU's columns up to there
    assert [sw for sw in s["switches"] if sw[0] < fired - 0.02] == [sw for sw in clean["switches"]
                                                                    if sw[0] < fired - 0.02]
    tr = read_trace(out, "trace.csv")
    has_ecu = np.isfinite(tr["slip_ecu"])
    assert has_ecu.any() and tr["time_s"][has_ecu][-1] == pytest.approx(cols["time_s"][-1], abs=0.002)
