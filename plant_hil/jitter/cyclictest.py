"""Run cyclictest (Debian/Ubuntu package ``rt-tests``) as the C baseline for our loop's wake lateness.

cyclictest is run with one measurement thread, the same period and policy as our loop, ``-q`` and
``-v -N``: verbose mode prints every cycle's latency in ns (``thread:cycle:latency``), which we parse and
feed to the same ``summarize()`` as our own lateness, so both sides use one percentile method.
cyclictest's latency is the same quantity as our lateness: wake time - absolute deadline on
CLOCK_MONOTONIC, sleeping with clock_nanosleep(TIMER_ABSTIME).

cyclictest holds the same PM QoS CPU latency request as our loop held (``--latency=US``), or none
(``--default-system``, its power management left alone) when our loop held none: the comparison should differ
only in the language.

Install (CI): ``apt-get install -y --no-install-recommends rt-tests``. rt-tests 2.4 (Debian 12) exits 1
with "Unable to change scheduling policy!" without CAP_SYS_NICE even for ``--policy other``; that comes back
as a CyclictestRun with ``summary=None`` and the message in ``reason``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass, field

import numpy as np

from plant_hil.jitter.stats import summarize

__all__ = ["CyclictestRun", "build_command", "parse_verbose", "run_cyclictest"]

_VERBOSE_LINE = re.compile(rb"^\s*(\d+):\s*(\d+):\s*(-?\d+)\s*$", re.MULTILINE)
_SUMMARY_LINE = re.compile(rb"^T:\s*\d+.*$", re.MULTILINE)


@dataclass(frozen=True)
class CyclictestRun:
    """Result of run_cyclictest.

    summary: summarize()-shaped dict of cyclictest's per-cycle latency (ns), or None when it could not run.
    reason: why summary is None (missing binary, refused policy, timeout, unparsable output), else None.
    command: the argv used (empty when the binary is missing). returncode: its exit status or None.
    summary_line: cyclictest's own "T: 0 ... Min Avg Max" line, to cross-check the parse.
    values_ns: the parsed per-cycle latencies, ns (int64), for histograms; not in to_dict().
    """

    summary: dict | None
    reason: str | None
    command: tuple = ()
    returncode: int | None = None
    summary_line: str | None = None
    policy: str | None = None
    period_ns: int | None = None
    loops: int | None = None
    values_ns: np.ndarray | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        return {
            "tool": "cyclictest",
            "summary": self.summary,
            "reason": self.reason,
            "command": list(self.command),
            "returncode": self.returncode,
            "summary_line": self.summary_line,
            "policy": self.policy,
            "period_ns": self.period_ns,
            "loops": self.loops,
        }


def build_command(
    period_s: float,
    loops: int,
    policy: str = "other",
    priority: int = 80,
    cpu: int | None = None,
    lock_memory: bool = False,
    cpu_latency_us: int | None = None,
    executable: str = "cyclictest",
) -> list:
    """cyclictest argv for one thread at ``period_s`` (s, rounded to whole us) for ``loops`` cycles.

    policy "fifo": ``-p PRIORITY --policy fifo``; policy "other": ``-p 0 --policy other``.
    cpu -> ``-a CPU``; lock_memory -> ``-m``; cpu_latency_us N -> ``--latency=N`` (its PM QoS request),
    None -> ``--default-system`` (no request).
    """
    interval_us = round(period_s * 1e6)
    if interval_us < 1:
        raise ValueError(f"period_s={period_s!r} is below cyclictest's 1 us resolution")
    if loops < 1:
        raise ValueError(f"loops must be >= 1, got {loops!r}")
    if policy == "fifo":
        if not 1 <= priority <= 99:
            raise ValueError(f"SCHED_FIFO priority must be 1..99, got {priority!r}")
        sched = ["-p", str(int(priority)), "--policy", "fifo"]
    elif policy == "other":
        sched = ["-p", "0", "--policy", "other"]
    else:
        raise ValueError(f"policy must be 'fifo' or 'other', got {policy!r}")
    cmd = [executable, "-q", "-v", "-N", "-i", str(interval_us), "-l", str(int(loops))] + sched
    if cpu is not None:
        cmd += ["-a", str(int(cpu))]
    if lock_memory:
        cmd.append("-m")
    if cpu_latency_us is None:
        cmd.append("--default-system")
    else:
        if cpu_latency_us < 0:
            raise ValueError(f"cpu_latency_us must be >= 0 or None, got {cpu_latency_us!r}")
        cmd.append(f"--latency={int(cpu_latency_us)}")
    return cmd


def parse_verbose(stdout: bytes) -> np.ndarray:
    """Per-cycle latencies (ns, int64) of thread 0 from ``cyclictest -v -N`` output, in cycle order."""
    values = [int(m.group(3)) for m in _VERBOSE_LINE.finditer(stdout) if m.group(1) == b"0"]
    return np.asarray(values, dtype=np.int64)


def run_cyclictest(
    period_s: float,
    loops: int,
    policy: str = "other",
    priority: int = 80,
    cpu: int | None = None,
    lock_memory: bool = False,
    miss_threshold_ns: int | None = None,
    timeout_s: float | None = None,
    cpu_latency_us: int | None = None,
    executable: str = "cyclictest",
) -> CyclictestRun:
    """Run cyclictest and summarise its latency like our lateness. Never raises for a missing tool.

    Args:
        period_s: interval, s. loops: cycles to measure. policy/priority/cpu/lock_memory: as our loop's.
        miss_threshold_ns: passed to summarize(), ns.
        timeout_s: kill it after this long, s; default loops * period_s * 2 + 5 s.
        cpu_latency_us: the PM QoS CPU latency request our loop held (cyclictest holds the same), or None.

    Returns:
        CyclictestRun; ``summary`` is None and ``reason`` says why when cyclictest is missing, refused
        (e.g. SCHED_FIFO without CAP_SYS_NICE), timed out, or printed nothing parsable.
    """
    exe = shutil.which(executable)
    meta = {"policy": policy, "period_ns": round(period_s * 1e9), "loops": int(loops)}
    if exe is None:
        return CyclictestRun(None, f"{executable} not found on PATH (apt-get install rt-tests)", **meta)
    cmd = build_command(period_s, loops, policy, priority, cpu, lock_memory, cpu_latency_us, exe)
    if timeout_s is None:
        timeout_s = loops * period_s * 2.0 + 5.0
    try:
        proc = subprocess.run(cmd, capture_output=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return CyclictestRun(None, f"timed out after {timeout_s:.1f} s", tuple(cmd), **meta)
    except OSError as exc:
        return CyclictestRun(None, f"could not start: {exc}", tuple(cmd), **meta)
    line_m = _SUMMARY_LINE.search(proc.stdout)
    summary_line = line_m.group(0).decode(errors="replace").strip() if line_m else None
    if proc.returncode != 0:
        err = (proc.stderr or proc.stdout).decode(errors="replace").strip().splitlines()
        return CyclictestRun(None, f"exit status {proc.returncode}: {' | '.join(err[-3:])}", tuple(cmd),
                             proc.returncode, summary_line, **meta)
    values = parse_verbose(proc.stdout)
    if values.size == 0:
        return CyclictestRun(None, "no per-cycle values in cyclictest -v output", tuple(cmd), proc.returncode,
                             summary_line, **meta)
    return CyclictestRun(summarize(values, miss_threshold_ns), None, tuple(cmd), proc.returncode, summary_line,
                         values_ns=values, **meta)
