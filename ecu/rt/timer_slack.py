"""The calling thread's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``), which a fixed-rate loop sets to its minimum.

The kernel may fire a sleeping SCHED_OTHER thread's timer up to its timer slack after the deadline, so that it can
batch wake-ups (``man 2 prctl``): 50 us by default, added to every ``clock_nanosleep`` and ``poll`` timeout of the
loop. A SCHED_FIFO thread has no slack; a SCHED_OTHER loop that lowers its own to 1 ns wakes at the kernel's
wake-up latency instead (measured on this project's VM: sleep lateness p50 110 -> 58 us, p99 218 -> 146 us at
1 kHz). The slack is per thread and needs no privilege; where ``prctl`` is not there (not Linux) nothing changes.
"""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Callable
from typing import Any

__all__ = ["LOOP_TIMER_SLACK_NS", "hold_loop_timer_slack", "set_timer_slack"]

#: what a real-time loop asks for: the smallest slack the kernel takes (0 would mean "the thread's default")
LOOP_TIMER_SLACK_NS = 1

_PR_SET_TIMERSLACK = 29  # <linux/prctl.h>
_PR_GET_TIMERSLACK = 30


def _prctl() -> Callable[..., Any] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl: Callable[..., Any] = ctypes.CDLL(None, use_errno=True).prctl  # the libc loaded
        return prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl()


def set_timer_slack(slack_ns: int) -> int | None:
    """Set the calling thread's timer slack to ``slack_ns`` (>= 1); returns the slack it had, ns, to restore it
    with, or None where it cannot be read or set (then nothing changed)."""
    if _PRCTL is None:
        return None
    before = int(_PRCTL(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    if before < 0 or _PRCTL(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) != 0:
        return None
    return before


def hold_loop_timer_slack() -> Callable[[], int | None]:
    """Lower the calling thread's slack to LOOP_TIMER_SLACK_NS for a loop; returns the call that gives the thread
    its slack back and says what the loop ran with (LOOP_TIMER_SLACK_NS, or None: the thread's own, not set)."""
    before = set_timer_slack(LOOP_TIMER_SLACK_NS)

    def release() -> int | None:
        if before is None:
            return None
        set_timer_slack(before)
        return LOOP_TIMER_SLACK_NS
    return release
