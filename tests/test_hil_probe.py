"""The real-time rig's stall probes (plant_hil.testing.rt_probe): a CPU taken from the rig is a stall of that CPU
in the rig's timing, and only there; the probe process measures it (provoked here by SIGSTOP, which takes the CPU
from the probe as a host's preemption of the vCPU would)."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

import pytest

from plant_hil.testing import rt_link
from plant_hil.testing.rt_timing import CpuProbes, RigTiming

P = 0.001


def _late(ns: int) -> bytes:
    return ns.to_bytes(8, "little")


def test_a_cpu_taken_from_the_rig_is_a_stall_of_that_cpu_and_only_around_it():
    timing = RigTiming()
    probes = CpuProbes(timing)
    probes.record(0, 0.199, 0.199, _late(0))  # progress: on time, no stall
    probes.record(1, 0.199, 0.199, _late(0))
    assert timing.stalls == [] and probes.behind(0.199) == []
    probes.record(1, 0.200, 0.203, _late(3_000_000))  # CPU 1 gone for 3 ms
    assert probes.behind(0.201) == [0]  # CPU 0 has not been measured that far yet
    why = timing.verdict(0.190, 0.210, 0.001, "BrakeCmd.EcuMode == 1")
    assert why.startswith("inconclusive: the CPU 1 was taken from the rig (its stall probe woke late) for 3.0 ms")
    # a violation of a cycle-time monitor right after it is explained, one later is not: the ECU's own
    assert timing.explains(0.2035, P, 0.0001) is not None
    assert timing.explains(0.210, P, 0.0001) is None
    assert timing.verdict(0.205, 0.300, 0.001, "x") == ""
    # a probe that stopped reporting: its CPU counts as gone from where it was measured up to now
    probes.gone(0, 0.5)
    assert "CPU 0" in timing.verdict(0.3, 0.4, 0.001, "x") and probes.behind(0.5) == [1]


def _start_probe(cpu: int, fd: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "plant_hil.testing.rt_probe", "--cpu", str(cpu), "--fd",
                             str(fd)], pass_fds=(fd,), stderr=subprocess.PIPE)


def _records(r: int, until: float, first: bool = False) -> list[tuple]:
    """The records read up to ``until`` (monotonic), or up to the first one."""
    data = b""
    while time.monotonic() < until and not (first and len(data) >= rt_link.RECORD.size):
        ready, _, _ = select.select([r], [], [], max(0.0, until - time.monotonic()))
        if not ready:
            break
        chunk = os.read(r, 1 << 16)
        if not chunk:
            break
        data += chunk
    n = len(data) // rt_link.RECORD.size * rt_link.RECORD.size
    return list(rt_link.RECORD.iter_unpack(data[:n]))


def test_the_probe_reports_the_time_its_cpu_was_taken_from_it():
    cpu = sorted(os.sched_getaffinity(0))[-1]
    r, w = os.pipe()
    proc = _start_probe(cpu, w)
    os.close(w)
    try:
        first = _records(r, time.monotonic() + 20.0, first=True)  # a bound: Python starts slowly on a busy host
        if not first:
            err = proc.stderr.read().decode() if proc.poll() is not None else ""
            pytest.skip(f"the probe measures nothing here: {err.strip() or 'no record in 20 s'}")
        stopped = time.time()
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.030)
        proc.send_signal(signal.SIGCONT)
        recs = _records(r, time.monotonic() + 0.2)
    finally:
        proc.terminate()
        proc.wait(5.0)
        os.close(r)
    assert all(rec[2] == rt_link.PROBE_ID and rec[4] == cpu for rec in first + recs)
    late = [(rec[0], rec[1], int.from_bytes(rec[5], "little") * 1e-9) for rec in recs]
    stall = [x for x in late if x[2] >= 0.025]
    assert stall, f"no wake-up 25 ms late or more after a 30 ms SIGSTOP: {[round(x[2] * 1e3, 2) for x in late]}"
    deadline, woke, late_s = stall[0]
    assert deadline - P <= stopped + 0.005 and woke >= stopped + 0.025
    assert woke - deadline == pytest.approx(late_s, abs=1e-6)
    # and it says how far it has measured: after the stall a record at least every PROBE_PROGRESS_S (a progress
    # record when on time, a late one otherwise), each one period of the probe and its own lateness at most later
    after = [x for x in late if x[1] > woke]
    assert after, "no record after the stall"
    woken = [woke] + [x[1] for x in after]
    gaps = [b - a - x[2] for a, b, x in zip(woken, woken[1:], after)]
    bound = rt_link.PROBE_PROGRESS_S + P + 0.001  # + 1 ms: the wake-up's own lateness below PROBE_REPORT_S, the VM
    assert max(gaps) <= bound, [(round(g * 1e3, 3), round(x[2] * 1e3, 3)) for g, x in zip(gaps, after)]
    assert woken[-1] >= woke + 0.1, "the records stop within 0.1 s of the stall, in a read window of 0.2 s"
