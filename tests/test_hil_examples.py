"""examples/hil_tests against the ECU as built (all pass) and against deliberately broken builds (each example
fails, with a message naming the signal, the expected condition, the time window and what was seen).

The broken builds are calibrations (`tests/hil_broken/*.toml`, [controller] / [safety]) or ECU application
subclasses (`tests/hil_broken/builds.py`, [ecu] build = ...), handed to the plugin with --abs-ecu-override; the
examples run as a user runs them (`pytest examples/hil_tests ...`) in a subprocess, with JUnit XML.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "hil_tests"
BROKEN = Path(__file__).resolve().parent / "hil_broken"
WINDOW = r"\d+\.\d{3}\.\.\d+\.\d{3} s \(simulated time, lockstep\)"


def _dead(what: str) -> str:
    """The failure of a test whose ECU died 20 ms in: the ECU, what happened, the rig time."""
    return r"ParticipantFailure: ECU " + what + r".*\(at 0\.020 s, simulated time, lockstep\)"

# build -> {example test: regular expressions its failure message must match}
#: the slow build's worst cycle: its 3 ms busy loop, and whatever the machine adds while it is preempted
AT_LEAST_3MS = r"(?:[3-9]\d{3}|\d{5,})"
EXPECTED = {
    "weak_torque_limit": {
        "test_full_driver_pressure_on_dry_before_the_patch": [
            r"BrakeCmd\.BrakeTorqueCmd_Nm >= 599\.5: expected always during " + WINDOW,
            r"violated: BrakeCmd\.BrakeTorqueCmd_Nm = 400 at 0\.0\d\d s"],
        "test_full_pressure_back_after_the_patch": [
            r"BrakeCmd\.BrakeTorqueCmd_Nm >= 599\.5: expected within 0\.100 s, window 1\.500\.\.1\.600 s",
            r"not seen: BrakeCmd\.BrakeTorqueCmd_Nm ranged [\d.]+\.\.400 "],
    },
    "target_slip": {
        "test_modulates_within_50_ms_on_the_ice_patch": [
            r"BrakeCmd\.BrakeTorqueCmd_Nm < 590: expected within 0\.050 s, window 0\.300\.\.0\.350 s",
            r"not seen: BrakeCmd\.BrakeTorqueCmd_Nm was 600 throughout"],
        "test_slip_held_near_target_on_the_patch": [
            r"0\.15 <= EcuStatus\.Slip <= 0\.25: expected always during 0\.600\.\.1\.490 s",
            r"violated: EcuStatus\.Slip = [\d.]+ at \d\.\d{3} s"],
        "test_true_slip_stays_below_lock_on_the_patch": [
            r"VehicleTruth\.SlipTrue >= 0\.5: expected never during 0\.300\.\.1\.500 s",
            r"seen: VehicleTruth\.SlipTrue = 0\.[5-9]\d* at \d\.\d{3} s"],
        "test_replayed_regression": [
            r"BrakeCmd stream differs; \d+ frame\(s\) outside tolerance \(BrakeTorqueCmd_Nm 0\)",
            r"frame \d+ at \d\.\d{3} s: BrakeTorqueCmd_Nm recorded [\d.]+, replayed [\d.]+"],
        "test_no_wheel_regulated_towards_lock": [
            r"AbsWheelStatus\.Slip\[RR\] >= 0\.5\): expected never during 1\.200\.\.3\.200 s",
            r"seen: .*AbsWheelStatus\.Slip\[R[LR]\] = 0\.[5-9]\d*"],
    },
    # the four-channel ECU's builds
    "high_side_unmodulated": {
        "test_split_mu_steering_correction_within_r13h": [
            r"steering correction 2[4-9]\d\.\d deg at the steering wheel .* R13-H allows 240 deg"],
        "test_no_wheel_regulated_towards_lock": [r"seen: AbsWheelStatus\.Slip\[FL\] = 0\.[5-9]\d*"],
    },
    "split_mu_select_low": {
        "test_split_mu_adhesion_utilisation_within_r13h": [
            r"VehicleTruth4W\.VehicleSpeed_mps <= 5: expected within 9\.994 s, window 1\.000\.\.10\.994 s",
            r"not seen: VehicleTruth4W\.VehicleSpeed_mps ranged"],
    },
    "wrong_tyre_radius": {
        "test_reference_speed_tracks_the_vehicle_within_2_percent": [
            r"AbsVehicleState\.RefSpeed_mps = [\d.]+ m/s at \d+\.\d{3} s against the vehicle's [\d.]+ m/s "
            r"\(-\d+\.\d\d%, allowed \+-2%"],
    },
    "touchy_zero_sensor": {
        "test_a_dead_wheel_sensor_is_reported_but_not_a_short_dropout": [
            r"AbsVehicleState\.SensorFault != 0: expected never during 1\.1\d\d\.\.1\.5\d\d s",
            r"seen: AbsVehicleState\.SensorFault = 1 at 1\.2\d\d s"],
    },
    "pedal_stuck": {
        "test_no_activation_without_braking": [
            r"\(BrakeCmd\.AbsActive == 1\) or \(BrakeCmd\.EcuMode != PASSIVE \(0\)\): expected never during "
            r"0\.000\.\.0\.500 s", r"seen: BrakeCmd\.AbsActive = 1, BrakeCmd\.EcuMode = 1 at 0\.000 s"],
        "test_no_brake_torque_without_braking": [
            r"VehicleTruth\.TorqueApplied_Nm == 0: expected always during 0\.000\.\.0\.500 s",
            r"violated: VehicleTruth\.TorqueApplied_Nm = \d+ at 0\.0\d\d s"],
    },
    "no_failsafe": {
        "test_failsafe_within_15_ms_of_sensor_loss": [
            r"BrakeCmd\.EcuMode == FAIL_SAFE \(2\): expected within 0\.015 s, window 0\.200\.\.0\.215 s",
            r"not seen: BrakeCmd\.EcuMode was 1 throughout"],
        "test_frozen_alive_counter_fails_safe": [
            r"BrakeCmd\.EcuMode == FAIL_SAFE \(2\): expected within 0\.015 s, window 0\.200\.\.0\.215 s",
            r"not seen: BrakeCmd\.EcuMode was 1 throughout"],
    },
    "failsafe_holds_torque": {
        "test_failsafe_brakes_conventionally": [
            r"\(BrakeCmd\.AbsActive == 0\) and \(BrakeCmd\.BrakeTorqueCmd_Nm == 2000\): expected always during "
            + WINDOW, r"violated: BrakeCmd\.AbsActive = 0, BrakeCmd\.BrakeTorqueCmd_Nm = [\d.]+ at 0\.2\d\d s"],
    },
    "slow_recovery": {
        "test_recovery_after_the_fault_clears": [
            r"BrakeCmd\.EcuMode == ACTIVE \(1\): expected within 0\.030 s, window " + WINDOW,
            r"not seen: BrakeCmd\.EcuMode was 2 throughout"],
    },
    "hasty_recovery": {
        "test_no_recovery_before_the_hysteresis": [
            r"BrakeCmd\.EcuMode == FAIL_SAFE \(2\): expected always during " + WINDOW,
            r"violated: BrakeCmd\.EcuMode = 1 at 0\.2\d\d s"],
    },
    "touchy_failsafe": {
        "test_short_crc_burst_is_rejected_without_failsafe": [
            r"BrakeCmd\.EcuMode == FAIL_SAFE \(2\): expected never during 0\.200\.\.0\.300 s",
            r"seen: BrakeCmd\.EcuMode = 2 at 0\.20\d s"],
    },
    "wrong_period": {
        "test_command_cycle_time_under_load": [
            r"cycle time of EcuStatus \(0x300, period 10 ms, allowed 9\.000\.\.11\.000 ms\): \d+ violation\(s\)",
            r"at 0\.\d{3} s \(interval 5\.000 ms < 9\.000 ms\)"],
    },
    "exits_at_20ms": {
        "test_no_activation_without_braking": [_dead(r"exited with status 3 in its cycle 20")],
        "test_ecu_frames_e2e_protected": [_dead(r"exited with status 3 in its cycle 20")],
    },
    "hung_at_20ms": {
        "test_no_brake_torque_without_braking": [
            _dead(r"hung: its cycle 20 \(period 20, 0\.020 s\) had not returned after 0\.8 s of wall time")],
    },
    "silent_after_20_cycles": {
        "test_no_activation_without_braking": [
            _dead(r"fell silent: it ran its cycle of period 20 \(0\.020 s\) but sent no BrakeCmd"),
            r"vehicle brakes conventionally \(fallback\): no valid BrakeCmd"],
        "test_ecu_frames_e2e_protected": [
            _dead(r"fell silent: it ran its cycle of period 20 \(0\.020 s\) but sent no BrakeCmd")],
    },
    "slow_3ms_cycle": {
        "test_ecu_cycle_fits_its_period": [
            r"EcuTiming\.ExecTimeMax_us > 1000 us \(the control period\) in 10\d of 10\d 10 ms windows: "
            + AT_LEAST_3MS + r" us at 0\.0\d\d s"],
    },
    "frozen_tx_counter": {
        "test_ecu_frames_e2e_protected": [
            r"E2E errors on BrakeCmd \(0x0C8\): \d+ in \d+ frames \(COUNTER_REPEATED \d+\)",
            r"at 0\.\d{3} s \(COUNTER_REPEATED\)"],
    },
}
EVERY_EXAMPLE = {
    "test_full_driver_pressure_on_dry_before_the_patch", "test_modulates_within_50_ms_on_the_ice_patch",
    "test_slip_held_near_target_on_the_patch", "test_true_slip_stays_below_lock_on_the_patch",
    "test_full_pressure_back_after_the_patch", "test_no_activation_without_braking",
    "test_no_brake_torque_without_braking", "test_failsafe_within_15_ms_of_sensor_loss",
    "test_failsafe_brakes_conventionally", "test_recovery_after_the_fault_clears",
    "test_no_recovery_before_the_hysteresis", "test_short_crc_burst_is_rejected_without_failsafe",
    "test_frozen_alive_counter_fails_safe", "test_command_cycle_time_under_load", "test_ecu_frames_e2e_protected",
    "test_replayed_regression", "test_ecu_cycle_fits_its_period",
    "test_reference_speed_tracks_the_vehicle_within_2_percent", "test_no_wheel_regulated_towards_lock",
    "test_split_mu_steering_correction_within_r13h", "test_split_mu_adhesion_utilisation_within_r13h",
    "test_a_dead_wheel_sensor_is_reported_but_not_a_short_dropout",
}


def start_examples(tmp_path: Path, *args: str, select: list[str] | None = None):
    """Start `pytest examples/hil_tests` in a subprocess (from ``tmp_path``, with JUnit XML)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    xml = tmp_path / "junit.xml"
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(EXAMPLES), "--junitxml", str(xml),
           "--basetemp", str(tmp_path / "base"), *args]
    if select:
        cmd += ["-k", " or ".join(select)]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    log = open(tmp_path / "pytest.out", "wb")
    return subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, env=env), xml


def finish_examples(proc, xml: Path, timeout_s: float = 300) -> dict[str, tuple[str, str]]:
    """{test name: (outcome, failure text)} from the run's JUnit XML."""
    try:
        proc.wait(timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert xml.exists(), (xml.parent / "pytest.out").read_text()[-3000:]
    out = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        name = case.get("name")
        bad = case.find("failure")
        if bad is None:
            bad = case.find("error")
        if bad is not None:
            out[name] = (bad.tag, (bad.get("message") or "") + "\n" + (bad.text or ""))
        elif case.find("skipped") is not None:
            out[name] = ("skipped", "")
        else:
            out[name] = ("passed", "")
    return out


def run_examples(tmp_path: Path, *args: str, select: list[str] | None = None) -> dict[str, tuple[str, str]]:
    return finish_examples(*start_examples(tmp_path, *args, select=select))


#: example runs at once: one more than the cores, so that a core does not idle while a run starts up; not all of
#: them at once, where a lockstep ECU waits for the CPU longer than the rig's hung-ECU bound (0.8 s of wall time)
PARALLEL_RUNS = (os.cpu_count() or 1) + 1


def run_examples_parallel(runs: dict[str, tuple[Path, tuple[str, ...], list[str] | None]],
                          timeout_s: float = 900) -> dict[str, dict[str, tuple[str, str]]]:
    """{key: run_examples(folder, *args, select=...)} for each of ``runs``, PARALLEL_RUNS at a time."""
    deadline = time.monotonic() + timeout_s
    todo, running, done = list(runs.items()), {}, {}
    try:
        while todo or running:
            while todo and len(running) < PARALLEL_RUNS:
                key, (folder, args, select) = todo.pop(0)
                running[key] = start_examples(folder, *args, select=select)
            finished = [k for k, (proc, _) in running.items() if proc.poll() is not None]
            for key in finished:
                done[key] = finish_examples(*running.pop(key))
            if not finished:
                assert time.monotonic() < deadline, f"example runs not done in {timeout_s} s: {sorted(running)}"
                time.sleep(0.1)
    finally:
        for proc, _ in running.values():
            proc.kill()
            proc.wait(5)
    return done


@pytest.fixture(scope="module")
def broken_runs(tmp_path_factory):
    """Every broken build's examples, and two whole-suite runs: the ECU as built, and one broken calibration."""
    base = tmp_path_factory.mktemp("broken")
    # the two longest first, so that the short ones fill the cores around them
    runs = {"(as built)": (base / "as_built", ("--abs-bus", "virtual"), None),
            "(target_slip, all)": (base / "target_slip_all", ("--abs-bus", "virtual", "--abs-ecu-override",
                                                             str(BROKEN / "target_slip.toml")), None)}
    runs.update({b: (base / b, ("--abs-bus", "virtual", "--abs-ecu-override", str(BROKEN / f"{b}.toml")),
                     sorted(EXPECTED[b])) for b in sorted(EXPECTED)})
    return run_examples_parallel(runs)


def test_every_example_is_broken_by_some_build():
    assert set().union(*EXPECTED.values()) == EVERY_EXAMPLE


def test_examples_pass_on_the_ecu_as_built(broken_runs):
    """Plain `pytest examples/hil_tests` from another folder (nothing but the installed plugin), virtual bus."""
    res = broken_runs["(as built)"]
    assert {n for n, (o, _) in res.items() if o == "passed"} == EVERY_EXAMPLE, res
    assert {n for n, (o, _) in res.items() if o == "skipped"} == {
        "test_vcan_modulates_on_the_ice_patch", "test_vcan_failsafe_on_sensor_loss", "test_vcan_replayed_regression"}


@pytest.mark.parametrize("build", sorted(EXPECTED))
def test_broken_build_fails_the_right_examples(broken_runs, build):
    expected = EXPECTED[build]
    res = broken_runs[build]
    for name, patterns in expected.items():
        outcome, text = res[name]
        assert outcome in ("failure", "error"), f"{build}: {name} {outcome}, expected to fail"
        for pat in patterns:
            assert re.search(pat, text), f"{build}: {name}: {pat!r} not in:\n{text[:1500]}"


def test_a_broken_build_fails_only_its_examples(broken_runs):
    """The whole suite against one broken calibration: exactly the examples it breaks fail, the rest pass."""
    res = broken_runs["(target_slip, all)"]
    failed = {n for n, (o, _) in res.items() if o in ("failure", "error")}
    assert failed == set(EXPECTED["target_slip"])


# ---------------------------------------------------------------------------------------------- real time
_RT_DEAD = r"ParticipantFailure: ECU "
# build -> {example test: patterns its failure must match}, in real time (the ECU, the vehicle and the tap each
# their own process): a broken build fails as itself, never as an inconclusive verdict
EXPECTED_RT = {
    "exits_at_20ms": {"test_no_activation_without_braking": [_RT_DEAD + r"process \(pid \d+\) exited with status 3"]},
    "hung_at_20ms": {"test_no_brake_torque_without_braking": [
        _RT_DEAD + r"stopped answering \(hung or silent\): no BrakeCmd for \d+ ms .*still running"]},
    "silent_after_20_cycles": {"test_no_activation_without_braking": [
        _RT_DEAD + r"stopped answering \(hung or silent\): no BrakeCmd for \d+ ms"]},
    "slow_3ms_cycle": {"test_ecu_cycle_fits_its_period": [
        r"EcuTiming\.ExecTimeMax_us > 1000 us \(the control period\) in \d+ of \d+ 10 ms windows: "
        + AT_LEAST_3MS + " us"]},
}


@pytest.fixture(scope="module")
def broken_runs_rt(tmp_path_factory):
    """Each broken build's examples in real time, one run after the other (two real-time rigs at once would
    share the ECU's CPU)."""
    base = tmp_path_factory.mktemp("broken_rt")
    return {b: run_examples(base / b, "--abs-mode", "realtime", "--abs-ecu-override", str(BROKEN / f"{b}.toml"),
                            select=sorted(EXPECTED_RT[b])) for b in sorted(EXPECTED_RT)}


@pytest.mark.slow
@pytest.mark.parametrize("build", sorted(EXPECTED_RT))
def test_broken_build_fails_its_examples_in_real_time(broken_runs_rt, build):
    res = broken_runs_rt[build]
    for name, patterns in EXPECTED_RT[build].items():
        outcome, text = res[name]
        assert outcome in ("failure", "error"), f"{build}: {name} {outcome} in real time, expected to fail"
        for pat in patterns:
            assert re.search(pat, text), f"{build}: {name}: {pat!r} not in:\n{text[:1500]}"
