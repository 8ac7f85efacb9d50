"""Machine context stored next to jitter figures: the same loop gives 4 us or 4 ms depending on these.

Everything is read best-effort: a missing file or tool gives None (and never raises), so the same code runs
on a laptop, a CI container and the qemu guest.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
from typing import Any

from ecu.kernels import kernels
from plant_hil.vehicle import model as vehicle_model

__all__ = ["machine_context"]


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read().strip()
    except OSError:
        return None


def _read_int(path: str) -> int | None:
    text = _read(path)
    try:
        return int(text) if text is not None else None
    except ValueError:
        return None


def _cpuinfo() -> tuple[str | None, bool | None]:
    text = _read("/proc/cpuinfo")
    if text is None:
        return None, None
    model = None
    flags: set = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, ("hypervisor" in flags) if flags else None


def _detect_virt(timeout_s: float = 2.0) -> str | None:
    exe = shutil.which("systemd-detect-virt")
    if exe is None:
        return None
    try:
        # Exit status 1 with "none" on bare metal: that is an answer, not an error.
        out = subprocess.run([exe], capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _sched_policy() -> dict:
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}
    try:
        pol = os.sched_getscheduler(0)
        return {"policy": names.get(pol, str(pol)), "priority": os.sched_getparam(0).sched_priority,
                "cpus": sorted(os.sched_getaffinity(0))}
    except (OSError, AttributeError):
        return {"policy": None, "priority": None, "cpus": None}


def machine_context(rt_report: Any = None) -> dict:
    """Describe the machine a timing run happened on (JSON-ready).

    Args:
        rt_report: the ecu.rt.rt_options.RtReport of the run (anything with to_dict()), or None. Without it
            the calling thread's current policy is read back instead.

    Keys: kernel (uname fields), virtualisation (systemd-detect-virt output, /sys/hypervisor/type,
    /proc/cpuinfo "hypervisor" flag), cpu_count, cpus_allowed, cpu_model, loadavg_1_5_15, clocksource
    (current and available), timer_slack_ns (/proc/self/timerslack_ns: the extra sleep a SCHED_OTHER thread
    gets by default; the loops run with their own, ``LoopRecord.timer_slack_ns``), sched_rt_runtime_us / sched_rt_period_us (RT throttling), python, policy.
    """
    uname = platform.uname()
    model, hv_flag = _cpuinfo()
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    try:
        cpus_allowed = len(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        cpus_allowed = None
    cs = "/sys/devices/system/clocksource/clocksource0/"
    if rt_report is not None and hasattr(rt_report, "to_dict"):
        policy = {"source": "RtReport", **rt_report.to_dict()}
    else:
        policy = {"source": "read back", **_sched_policy()}
    return {
        "kernel": {
            "system": uname.system,
            "release": uname.release,
            "version": uname.version,
            "machine": uname.machine,
            "node": uname.node,
            "preempt": _preempt_model(uname.version),
        },
        "virtualisation": {
            "systemd_detect_virt": _detect_virt(),
            "sys_hypervisor_type": _read("/sys/hypervisor/type"),
            "cpuinfo_hypervisor_flag": hv_flag,
        },
        "cpu_count": os.cpu_count(),
        "cpus_allowed": cpus_allowed,
        "cpu_model": model,
        "loadavg_1_5_15": load,
        "clocksource": {
            "current": _read(cs + "current_clocksource"),
            "available": (_read(cs + "available_clocksource") or "").split() or None,
        },
        "timer_slack_ns": _read_int("/proc/self/timerslack_ns"),
        "sched_rt_runtime_us": _read_int("/proc/sys/kernel/sched_rt_runtime_us"),
        "sched_rt_period_us": _read_int("/proc/sys/kernel/sched_rt_period_us"),
        "python": {
            "version": platform.python_version(),
            "implementation": platform.python_implementation(),
            "executable": sys.executable,
            # the compiled kernels in use, else their Python references (setup.py; ABS_HIL_KERNELS=python)
            "kernels": {**kernels(), "quarter_car": vehicle_model.KERNEL},
        },
        "policy": policy,
    }


def _preempt_model(version: str) -> str | None:
    """PREEMPT_RT / PREEMPT_DYNAMIC / PREEMPT from the uname version string, when it says."""
    for tag in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT"):
        if tag in version.split():
            return tag
    return None
