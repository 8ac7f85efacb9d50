"""Real-time verdicts (plant_hil.testing.rt_rig, rt_timing): the rig's own timing decides between a verdict and
"inconclusive", a dead or hung ECU fails within its window plus 1 s of wall time, and the plugin reports an
inconclusive check as a skip (or, --abs-inconclusive fail, a failure).

The timed tests here provoke what they time (a stall of the rig by SIGSTOP, a broken ECU build): none of them
asserts how well this machine keeps time.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from plant_hil.testing import EcuMode, Rig, RigConfig, RigError, sig
from plant_hil.testing.rt_timing import Inconclusive, RigTiming, SensorSlots
from plant_hil.testing.watch import ParticipantFailure

REPO = Path(__file__).resolve().parents[1]
BUILDS = REPO / "tests" / "hil_broken" / "builds.py"
PANIC = REPO / "examples" / "hil_tests" / "scenarios" / "panic_dry.toml"
P = 0.001


# ---------------------------------------------------------------------------------------------- the rule
def test_a_sensor_frame_late_by_more_than_half_a_period_keeps_its_slot():
    """Slot by alive counter: 0.7 periods late is 0.7 late (the nearest slot would make it 0.3 early), and after
    a stall that skipped 3 slots (the counter skips them too) the frame is late against its own slot."""
    slots = SensorSlots(P, gain=0.125)
    for k in range(5):
        slots.frame(k * P + 50e-6, k)
    slots.frame(5 * P + 0.7 * P, 5)
    assert slots.late_s[5] == pytest.approx(0.7 * P)
    slots.frame(9 * P + 2.5 * P, 9)  # slots 6..8 missed, this one (slot 9) sent 2.5 periods late
    assert slots.late_s[9] == pytest.approx(2.5 * P)
    # a frozen counter (a disturbance of the test) counts no slots: each frame in the latest slot not after it
    for k in range(12, 20):
        slots.frame(k * P + 100e-6, 9)
        assert slots.late_s[9] == pytest.approx(100e-6)


def test_a_sensor_frame_is_judged_against_the_phase_the_ecu_expects_it_at():
    """The vehicle's frames come steadily 0.4 periods into their slot (its integration): that is their phase,
    not a stall; one 0.4 periods beyond it is."""
    slots = SensorSlots(P, gain=0.125)
    for k in range(200):
        over = slots.frame(k * P + 0.4 * P, k & 0x0F)
    assert abs(over) < 1e-9
    assert slots.frame(200 * P + 0.8 * P, 200 & 0x0F) == pytest.approx(0.4 * P, abs=1e-9)


def test_a_command_that_repeats_its_echo_names_the_sensor_frame_its_cycle_missed():
    """The ECU's echo is its own record of which frame each cycle took: a cycle that ran at its deadline without
    the new frame repeats the previous echo, and the frame that came after it is the sensor's stall (its
    lateness beyond the usual phase), whatever the rig estimates the ECU's deadline to be; a command answering a
    new frame, or a frame on its phase that the ECU did not take (rejected), makes no stall beyond ~0."""
    slots = SensorSlots(P, gain=0.125)
    for k in range(50):
        slots.frame(k * P + 0.05 * P, k & 0x0F)
        assert slots.answer(k & 0x0F) is None  # each command answers its own frame
        assert slots.missed_by_newest() is None
    # cycle 50 runs at the ECU's deadline without frame 50 (the echo repeats 49), which comes 0.25 P late
    assert slots.answer(49 & 0x0F) is None  # the frame has not come yet
    slots.frame(50 * P + 0.30 * P, 50 & 0x0F)
    phase_point, over = slots.missed_by_newest()
    assert over == pytest.approx(0.25 * P, abs=1e-9) and phase_point == pytest.approx(50 * P + 0.05 * P, abs=1e-9)
    assert slots.answer(50 & 0x0F) is None  # the next command answers it: a new frame
    slots.frame(51 * P + 0.05 * P, 51 & 0x0F)
    assert slots.missed_by_newest() is None  # reported once
    assert slots.answer(51 & 0x0F) is None
    # the frame came before the command that repeated the echo (the ECU did not take it in time): named at once
    phase_s = slots.phase_s  # (it tracked the late frame 50 a little)
    slots.frame(52 * P + 0.28 * P, 52 & 0x0F)
    phase_point, over = slots.answer(51 & 0x0F)
    assert over == pytest.approx(0.28 * P - phase_s, abs=1e-9) and phase_point + over == pytest.approx(52.28 * P)
    assert slots.answer(51 & 0x0F) is None  # a second repeat: that frame was named already, wait for the next

def test_a_command_is_timed_net_of_its_frames_lateness_only_where_the_frame_released_its_cycle():
    """A frame that released the cycle (the command left within the ECU's deadline span of it) moved the command
    by its lateness: timed net of it. A command of a cycle the frame did not release (it waited in the socket for
    a schedule a cycle behind, or the cycle ran at the ECU's deadline) keeps the frame's jitter out: timed net of
    the usual phase only, so its interval is the ECU's own (~1 ms), not 1 ms minus the frame's jitter."""
    slots = SensorSlots(P, gain=0.125)
    for k in range(100):
        slots.frame(k * P + 0.1 * P, k & 0x0F)
    phase = slots.phase_s
    assert phase == pytest.approx(0.1 * P, abs=1e-9)
    # released: frame 100 comes 0.2 P into its slot, the command 0.08 P after it
    slots.frame(100 * P + 0.2 * P, 100 & 0x0F)
    assert slots.command_time(100.28 * P, 100 & 0x0F, 0.3 * P) == pytest.approx(100.08 * P, abs=1e-12)
    # not released: the ECU's schedule is half a period behind; frames 101 (on phase) and 102 (0.1 P later than
    # usual) wait for it, and the two commands 1.0 P apart stay 1.0 P apart
    slots.frame(101 * P + 0.1 * P, 101 & 0x0F)
    a = slots.command_time(101.6 * P, 101 & 0x0F, 0.3 * P)
    slots.frame(102 * P + 0.2 * P, 102 & 0x0F)
    b = slots.command_time(102.6 * P, 102 & 0x0F, 0.3 * P)
    assert b - a == pytest.approx(P, abs=0.02 * P)  # (the usual phase tracks the later frame a little)
    assert a == pytest.approx(101.6 * P - slots.phase_s, abs=0.02 * P)


def test_a_vehicle_stall_that_jumps_the_alive_counter_explains_the_ecus_resynchronisation_after_it():
    """The stall is the rig's; so are the frames the ECU refuses after it (the counter jumped beyond its max
    delta) until it follows the new sequence: a violation there follows the stall, one after it does not."""
    timing = RigTiming()
    timing.plant_late("vehicle", 0.050, 0.002, refused_s=4 * P)
    assert timing.explains(0.0551, P, 0.0001) is not None  # 3 periods after the stall ended
    assert timing.explains(0.0585, P, 0.0001) is None  # beyond the refusal (and the 2 periods up to a violation)
    assert str(timing.stalls[0]).startswith("the vehicle ran late by 2.0 ms at 0.050 s, then the ECU refused")
    assert "until 0.056 s" in str(timing.stalls[0])
    plain = RigTiming()
    plain.plant_late("vehicle", 0.050, 0.002)
    assert plain.explains(0.0551, P, 0.0001) is None


def test_a_stall_beyond_the_tolerance_inside_the_window_and_only_there_is_inconclusive():
    timing = RigTiming()
    timing.plant_late("vehicle", 0.200, 0.004)
    timing.plant_late("vehicle", 0.500, 0.0005)
    assert timing.verdict(0.0, 0.150, 0.001, "x") == ""  # before the stall
    assert timing.verdict(0.3, 0.6, 0.001, "x") == ""  # a stall shorter than the tolerance
    why = timing.verdict(0.1, 0.3, 0.001, "BrakeCmd.EcuMode == 1")
    assert why.startswith("inconclusive: the vehicle ran late by 4.0 ms at 0.200 s, beyond the 1 ms")
    assert "window 0.100..0.300 s of BrakeCmd.EcuMode == 1" in why
    timing.tap_lost(0.40, 0.41, 3)  # frames lost are never tolerated: the window's data is incomplete
    assert "lost 3 frame(s)" in timing.verdict(0.35, 0.45, 0.001, "x")


def test_a_replay_difference_after_a_frame_answered_late_is_inconclusive_and_a_stopped_ecu_fails():
    """Real-time replay: an unanswered frame followed by answers (one ECU cycle found two frames) makes the rest
    another input sequence; an ECU that stops answering is a difference the ECU owns."""
    import can

    from plant_hil.testing.replay import Difference, ReplayResult, Tolerances, _replay_verdict

    class Log:
        answers = [0, 1, 2, 3, 4, 5]
    ans = can.Message(arbitration_id=0xC8, data=bytes(8))

    def result(replayed):
        diffs = [Difference(i, i * P, "BrakeCmd", 1.0, None) for i, r in enumerate(replayed) if r is None]
        return ReplayResult(Path("x"), "realtime", 6, 6, sum(r is not None for r in replayed), False, diffs,
                            len(diffs), Tolerances(), 0.0, replayed)
    on_time = [50e-6] * 6
    skipped = result([ans, ans, None, ans, ans, ans])
    assert _replay_verdict(skipped, Log, on_time, P).startswith("inconclusive: the replayed run left frame 2 "
                                                                "unanswered and answered later frames")
    stopped = result([ans, ans, None, None, None, None])
    assert _replay_verdict(stopped, Log, on_time, P) == ""
    late = on_time[:2] + [0.8 * P] + on_time[3:]  # frame 2 sent 0.8 periods late: beyond the ECU's 0.3
    assert "the replayer sent frame 2 0.75 ms later than its usual phase" in _replay_verdict(stopped, Log, late, P)


# ---------------------------------------------------------------------------------------------- the rig
def test_mu_hat_follows_the_papers_road_change_within_100_ms_in_real_time(tmp_path):
    """The paper's road turns wet-icy (peak 0.9 -> 0.2) 1 s after braking starts: the ECU's estimate falls below
    0.3 within 100 ms in real time as in lockstep (or the rig says it cannot tell)."""
    for mode in ("lockstep", "realtime"):
        with Rig(RigConfig("paper", mode=mode), workdir=tmp_path / mode) as rig:
            rig.run_until(1.0)
            try:
                rig.wait_for(sig("EcuStatus.MuHat") < 0.3, within_s=0.1)
            except Inconclusive as exc:
                pytest.skip(str(exc))
def _stall(pid: int, after_s: float, for_s: float) -> threading.Thread:
    """SIGSTOP ``pid`` after ``after_s`` for ``for_s`` (wall): a stall of the rig, as a preemption would be."""
    def run():
        time.sleep(after_s)
        th.stopped_wall = time.time()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(for_s)
        os.kill(pid, signal.SIGCONT)
    th = threading.Thread(target=run, daemon=True)
    th.stopped_wall = None
    th.start()
    return th


def test_a_stalled_vehicle_makes_the_check_inconclusive_never_failed(tmp_path):
    """The vehicle process stopped for 60 ms inside a window (the longest stall, named first): the ECU's sensor timeout (10 ms) puts it in
    fail-safe, which a check that the ECU stays out of fail-safe would blame on the ECU; the rig measured its
    own stall, so the check is inconclusive, naming the stall and the window."""
    with Rig(RigConfig(PANIC, mode="realtime"), workdir=tmp_path) as rig:
        rig.wait_for(sig("BrakeCmd.EcuMode") == EcuMode.ACTIVE, within_s=0.5)
        th = _stall(rig.plant_child.proc.pid, 0.02, 0.06)
        th.join()
        # the window from the rig's cursor past the stall's end (a loaded test process reads the record behind the
        # wall clock the stall was timed on)
        until_s = th.stopped_wall + 0.06 - rig._t0_wall + 0.1
        assert until_s < 1.3, f"the test process lagged the rig by {until_s - rig.now_s:.2f} s: the stop is over"
        with pytest.raises(Inconclusive, match=r"^inconclusive: the vehicle ran late by (\d\d|1\d\d)\.\d ms at "
                                               r"\d\.\d{3} s.*beyond the 1 ms this check tolerates, in the window "
                                               r"\d\.\d{3}\.\.\d\.\d{3} s of BrakeCmd\.EcuMode != FAIL_SAFE"):
            rig.assert_always(sig("BrakeCmd.EcuMode") != EcuMode.FAIL_SAFE, for_s=max(0.4, until_s - rig.now_s))
        # what the check saw was the ECU's fail-safe on the missing frames: without the rule, a false failure
        assert any(s.value == EcuMode.FAIL_SAFE for s in rig.history("BrakeCmd.EcuMode", start_s=0.0))


@pytest.mark.parametrize("build, cause", [
    ("ExitsEcu", r"ECU process \(pid \d+\) exited with status 3"),
    ("HungEcu", r"ECU stopped answering \(hung or silent\): no BrakeCmd for \d+ ms"),
])
def test_a_dead_or_hung_ecu_fails_within_its_window_and_a_second(tmp_path, build, cause):
    """Real time: an ECU build that exits or stops cycling 20 ms after it starts fails the running check as
    the ECU's failure (never inconclusive, never a pass on the vehicle's fallback), within the window plus 1 s
    of wall time."""
    cfg = RigConfig(PANIC, mode="realtime", ecu_build=f"{BUILDS}:{build}")
    with Rig(cfg, workdir=tmp_path) as rig:
        t0 = time.monotonic()
        with pytest.raises(ParticipantFailure, match=cause):
            rig.assert_always(sig("BrakeCmd.EcuMode") != EcuMode.FAIL_SAFE, for_s=0.5)
        assert time.monotonic() - t0 < 0.5 + 1.0
        t_close = time.monotonic()
    if build == "HungEcu":  # the rig kills the ECU it lost at once, not after the SIGTERM grace of 3 s that a hung
        # loop would let run out (it never reads the signal's flag)
        assert rig.ecu_child.proc.returncode == -signal.SIGKILL
        assert time.monotonic() - t_close < 3.0


def test_an_ecu_that_dies_while_the_rig_starts_is_named_and_nothing_is_left_running(tmp_path):
    """Real time: the ECU process starts beside the rig's tap, stall probes and plant; one that dies before it is
    ready (its application's constructor raises) stops the rig's start with the ECU's own error, the plant's loop
    never starts (it waited for the rig's go and leaves when the rig closes its end), and the rig's processes are
    gone."""
    build = tmp_path / "no_start.py"
    build.write_text("from ecu.app import EcuApplication\n\n\nclass NoStart(EcuApplication):\n"
                     "    def __init__(self, *args, **kwargs):\n"
                     "        raise RuntimeError('calibration block unreadable')\n")
    rig = Rig(RigConfig(PANIC, mode="realtime", ecu_build=f"{build}:NoStart"), workdir=tmp_path / "rig")
    with pytest.raises(RigError, match=r"ECU did not start on .*calibration block unreadable"):
        rig.start()
    assert rig._t0_wall is None  # no rig time 0: the plant never ran a period
    assert rig.plant_child.proc.returncode == 0
    assert rig.pids()
    for pid in rig.pids():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


# ---------------------------------------------------------------------------------------------- the plugin
INNER = '''
import os, signal, threading, time
import pytest
from plant_hil.testing import EcuMode, sig


def test_stalled(abs_rig):
    rig = abs_rig({scen!r})
    rig.wait_for(sig("BrakeCmd.EcuMode") == EcuMode.ACTIVE, within_s=0.5)
    pid = rig.plant_child.proc.pid

    def stall():
        time.sleep(0.02)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.06)
        os.kill(pid, signal.SIGCONT)
    threading.Thread(target=stall, daemon=True).start()
    # the window is long: the test process may read the record well behind the wall clock on a loaded machine,
    # and the stall must still fall inside it (the panic stop lasts about 1.7 s)
    rig.assert_always(sig("BrakeCmd.EcuMode") != EcuMode.FAIL_SAFE, for_s=1.2)
'''


@pytest.mark.parametrize("policy", ["skip", "fail"])
def test_the_plugin_reports_inconclusive_as_a_skip_or_a_failure(tmp_path, policy):
    """An inconclusive check: a skip whose reason starts with "inconclusive:", listed in the terminal summary
    and marked in the JUnit report (abs_verdict); with --abs-inconclusive fail a failure with the same reason."""
    (tmp_path / "test_inner.py").write_text(textwrap.dedent(INNER.format(scen=str(PANIC))))
    xml = tmp_path / "junit.xml"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_inner.py",
                           "--abs-mode", "realtime", "--abs-inconclusive", policy, "--junitxml", str(xml),
                           "--basetemp", str(tmp_path / "base")], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1"))
    case = next(ET.parse(xml).getroot().iter("testcase"))
    props = {(p.get("name"), p.get("value")) for p in case.iter("property")}
    assert ("abs_verdict", "inconclusive") in props, proc.stdout[-2000:]
    if policy == "skip":
        assert proc.returncode == 0, proc.stdout[-2000:]
        assert case.find("skipped").get("message", "").startswith("inconclusive: the vehicle ran late by")
        assert "abs-hil: 1 inconclusive" in proc.stdout and "INCONCLUSIVE test_inner.py::test_stalled" in proc.stdout
    else:
        assert proc.returncode == 1, proc.stdout[-2000:]
        assert "inconclusive: the vehicle ran late by" in case.find("failure").get("message", "")
