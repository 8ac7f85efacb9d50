"""The real-time rig's stall probe: a process pinned to one CPU that measures whether that CPU was there when it
was due (``python -m plant_hil.testing.rt_probe --cpu N --fd W``; records: ``plant_hil.testing.rt_link``).

A participant of the rig measures its own lateness only while it is due: a vehicle between its periods, or the
ECU between its cycles, does not see the CPU taken from it (a virtual machine's host preempting the vCPU, an
interrupt storm, a higher-priority task) unless that delays its next wake-up, and then it reports the delay as
its own lateness or not at all (the ECU's cycle follows its sensor frame; the guest's run queue does not see a
preempted vCPU).  The probe is on every CPU of the rig all the time: it wakes at absolute deadlines every
``--period-s`` at a SCHED_FIFO priority above every node of the rig (``--priority``, default 90: ECU 80, vehicle
70, tap 60), so that no node of the rig can delay it, only what takes the CPU from all of them; a wake-up later
than ``rt_link.PROBE_REPORT_S`` is a record ``PROBE_ID`` (the deadline and the wake-up on the bus's clock, the
CPU, the lateness), and so is a wake-up every ``PROBE_PROGRESS_S`` (lateness 0: the CPU was measured up to
there).  An ECU that is late while the probe of every CPU was on time was late by itself.  Where SCHED_FIFO is
not granted the probe measures nothing (it would count the rig's own load as the machine's).

The probe's cost is one wake-up per period (a few microseconds of one CPU; docs/performance.md).
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import time

from ecu.process_guard import StopFlag, die_with_parent
from plant_hil.testing.rt_link import PROBE_ID, PROBE_PERIOD_S, PROBE_PHASE, PROBE_PROGRESS_S, PROBE_REPORT_S, RECORD

#: the wake-up lateness (ns, little endian) in the record's data
_LATE = struct.Struct("<Q")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rt_probe", description="the real-time rig's stall probe of one CPU")
    p.add_argument("--cpu", type=int, required=True)
    p.add_argument("--fd", type=int, required=True, help="write end of the pipe to the test process")
    p.add_argument("--priority", type=int, default=90)
    p.add_argument("--period-s", type=float, default=PROBE_PERIOD_S)
    p.add_argument("--ready-file", default=None)
    args = p.parse_args(argv)
    die_with_parent()
    stop = StopFlag()
    try:
        os.sched_setaffinity(0, {args.cpu})
    except OSError as exc:
        print(f"rt_probe: cannot pin to CPU {args.cpu} ({exc}): it would not measure that CPU", file=sys.stderr)
        return 2
    from ecu.rt.rt_options import apply_rt_options

    granted = apply_rt_options(cpu=None, fifo_priority=args.priority, lock_memory=True, freeze_gc=True).fifo.granted
    if args.ready_file:
        with open(args.ready_file, "w") as f:
            f.write(str(time.time()))
    if not granted:
        # below the rig's own nodes the probe would count their load (a slow ECU's) as the machine's: it reports
        # nothing, and the rig waits for no report of this CPU
        print(f"rt_probe: SCHED_FIFO {args.priority} not granted: CPU {args.cpu} is not measured", file=sys.stderr)
        return 0
    run(args.fd, args.cpu, args.period_s, stop)
    return 0


def run(fd: int, cpu: int, period_s: float, stop) -> None:
    """Wake every ``period_s`` at absolute deadlines (``PROBE_PHASE`` into each whole period of the monotonic
    clock) until ``stop()``; write a record for each late wake-up."""
    period_ns = int(period_s * 1e9)
    report_ns = int(PROBE_REPORT_S * 1e9)
    mono, sleep, write = time.monotonic_ns, time.sleep, os.write
    # the bus's clock is the wall clock (rt_link); the probe's deadlines are on the monotonic one
    wall_minus_mono_s = time.time() - mono() * 1e-9
    rec = bytearray(RECORD.size)
    late = bytearray(8)
    pack, pack_late = RECORD.pack_into, _LATE.pack_into
    progress_ns = int(PROBE_PROGRESS_S * 1e9)
    # on whole periods of the monotonic clock plus PROBE_PHASE: the plant's slots start on whole periods
    deadline = (mono() // period_ns + 1) * period_ns + int(PROBE_PHASE * period_ns)
    reported = 0
    try:
        while not stop():
            left = deadline - mono()
            if left > 0:
                sleep(left * 1e-9)  # CPython: clock_nanosleep to its own absolute deadline, never early
            woke = mono()
            lateness = woke - deadline
            if lateness >= report_ns or woke - reported >= progress_ns:
                reported = woke
                pack_late(late, 0, lateness if lateness >= report_ns else 0)
                pack(rec, 0, deadline * 1e-9 + wall_minus_mono_s, woke * 1e-9 + wall_minus_mono_s, PROBE_ID, 0,
                     cpu, bytes(late))
                write(fd, rec)
            deadline += period_ns
            if woke >= deadline:  # missed whole periods: the next one in the future (the lateness says how long)
                deadline += (woke - deadline) // period_ns * period_ns + period_ns
    except (BrokenPipeError, OSError):
        return  # the test process closed its end: the rig is done


if __name__ == "__main__":
    sys.exit(main())
