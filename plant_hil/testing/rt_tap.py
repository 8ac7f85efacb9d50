"""The real-time rig's tap: a process of its own that reads every frame on the bus and hands it, stamped, to the
test process (``python -m plant_hil.testing.rt_tap --bus SPEC --fd N``; records: ``plant_hil.testing.rt_link``).

A frame's time is the bus's stamp, one clock for every frame and every sender (see rt_link), never the moment a
thread of the test process got round to it; the tap adds its own read time, so the test process sees how late
the tap was.  With ``--rt`` the tap runs SCHED_FIFO (below the ECU and the vehicle: it must not delay them, only
keep up with them), its memory locked and its collector frozen, where the system grants it.  With
``--watch-pid`` it also samples how long the ECU process waited for a CPU (``RunQueue``).
"""

from __future__ import annotations

import argparse
import fcntl
import os
import sys
import time
from pathlib import Path

from ecu import lean_can  # noqa: F401 - first: python-can without asammdf (its doc: ~0.5 s a start)
from ecu.comms.bus import open_bus, shutdown_quietly
from ecu.process_guard import StopFlag, die_with_parent
from plant_hil.testing.rt_link import (
    DROP_ID,
    HEARTBEAT_ID,
    HEARTBEAT_S,
    PIPE_BYTES,
    RUNQ_ID,
    RUNQ_REPORT_S,
    RUNQ_SAMPLE_S,
    pack_frame,
)

F_SETPIPE_SZ = 1031  # <linux/fcntl.h>


class RunQueue:
    """How long a process's main thread waited on a run queue (runnable, not running), from /proc/PID/schedstat
    (its second field, ns): the host's preemption of it, which no figure the process reports of itself can tell
    from its own work."""

    def __init__(self, pid: int):
        self.fd: int | None
        try:
            self.fd = os.open(f"/proc/{pid}/schedstat", os.O_RDONLY)
        except OSError:
            self.fd = None  # no schedstat on this kernel: nothing to report
        self.sampled = time.time()
        self.wait_ns = self._read()

    def _read(self) -> int:
        if self.fd is None:
            return 0
        try:
            return int(os.pread(self.fd, 128, 0).split()[1])
        except (OSError, IndexError, ValueError):
            return self.wait_ns if hasattr(self, "wait_ns") else 0

    def sample(self, t: float) -> tuple[float, int]:
        """(the previous sample's time, ns waited since then)."""
        w = self._read()
        since, self.sampled = self.sampled, t
        waited, self.wait_ns = w - self.wait_ns, w
        return since, max(0, waited)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rt_tap", description="the real-time rig's tap")
    p.add_argument("--bus", required=True)
    p.add_argument("--fd", type=int, required=True, help="write end of the pipe to the test process")
    p.add_argument("--rt", action="store_true")
    p.add_argument("--priority", type=int, default=60)
    p.add_argument("--ready-file", type=Path, default=None)
    p.add_argument("--watch-pid", type=int, default=None,
                   help="report how long this process (the ECU) waits for a CPU (/proc/PID/schedstat)")
    args = p.parse_args(argv)
    die_with_parent()
    stop = StopFlag()
    fd = args.fd
    try:
        fcntl.fcntl(fd, F_SETPIPE_SZ, PIPE_BYTES)
    except OSError:
        pass  # the default pipe (64 KiB) still works, with less room while the test process is busy
    bus = open_bus(args.bus)
    if args.rt:
        from ecu.rt.rt_options import apply_rt_options

        apply_rt_options(cpu=None, fifo_priority=args.priority, lock_memory=True, freeze_gc=True)
    if args.ready_file:
        args.ready_file.write_text(str(time.time()))
    stats = getattr(bus, "stats", None)
    dropped = 0
    last_read = time.time()
    now = time.time
    write = os.write

    def lost(t: float) -> None:
        """A drop record when the bus counted frames lost to the tap since the last look: they were lost
        between the tap's previous read (its stamp) and this one (its read time)."""
        nonlocal dropped
        n = getattr(bus, "rx_dropped", None)
        if n is None and callable(stats):
            n = stats().get("rx_dropped", 0)
        n = int(n or 0)
        if n > dropped:
            write(fd, pack_frame(last_read, t, DROP_ID, False, 0, (n - dropped).to_bytes(8, "little")))
            dropped = n
    runq = RunQueue(args.watch_pid) if args.watch_pid else None
    try:
        while not stop():
            msg = bus.recv(HEARTBEAT_S)
            t = now()
            lost(t)  # before the frame that revealed the loss: the record stays in order
            if runq is not None and t - runq.sampled >= RUNQ_SAMPLE_S:
                since, waited_ns = runq.sample(t)
                if waited_ns >= RUNQ_REPORT_S * 1e9:
                    write(fd, pack_frame(since, t, RUNQ_ID, False, 0, waited_ns.to_bytes(8, "little")))
            if msg is None:
                write(fd, pack_frame(t, t, HEARTBEAT_ID, False, 0, b""))
            else:
                write(fd, pack_frame(msg.timestamp or t, t, msg.arbitration_id, msg.is_extended_id, msg.dlc,
                                     bytes(msg.data)))
            last_read = t
    except (BrokenPipeError, OSError):
        return 0  # the test process closed its end: the rig is done
    finally:
        shutdown_quietly(bus)
    return 0


if __name__ == "__main__":
    sys.exit(main())
