"""What the real-time rig's own processes (``rt_tap``, ``rt_plant``) and the test process exchange.

* Frame records, tap -> test process, over a pipe: every frame the tap read, with its bus stamp (the clock of
  the bus: the kernel's receive time on SocketCAN, the sender's ``time.time()`` at send on unixdgram, which for a
  local datagram is the moment it entered the receive queue) and the tap's own read time on the same clock.
  ``read - stamp`` is the tap's lateness.  A heartbeat record (``HEARTBEAT_ID``) every ``HEARTBEAT_S`` when no
  frame comes says how far the record is complete; a drop record (``DROP_ID``) that the bus lost frames to the
  tap (unixdgram counts them); a run-queue record (``RUNQ_ID``) how long the ECU process waited for a CPU.
  The stall probes (``rt_probe``, one per CPU) write probe records (``PROBE_ID``) to the same pipe: a wake-up of
  a probe that came late (its deadline as the stamp, its wake-up as the read time, the CPU as the dlc); they say
  nothing of how far the tap has read.
* Control messages, both ways, over a SOCK_SEQPACKET socket pair: one JSON object per message.  Test process
  -> plant: calls on the plant's frames (``frame``), a new periodic frame (``add``), the driver's demand
  (``demand``), a query (``sent``), each with the rig time it is due (``at_s``) and an ``id`` the plant acks with
  the rig time it took effect.  Plant -> test process: ``t0`` (the wall time of rig time 0), ``ack``, ``late``
  (a period of the plant's loop that ran late: its nominal wall time and how late), ``at`` (its timing is
  reported up to this rig time), ``end``.
"""

from __future__ import annotations

import json
import socket
import struct

#: stamp (bus clock, s), read (tap, s), arbitration id, flags (bit 0 extended), dlc, data
RECORD = struct.Struct("<ddIBB8s")
HEARTBEAT_ID = 0xFFFF_FFFF
DROP_ID = 0xFFFF_FFFE
#: the ECU process waited for a CPU (runnable, not running: the host's preemption, /proc/PID/schedstat) for
#: ``data`` ns (little endian) between ``stamp`` and ``read``
RUNQ_ID = 0xFFFF_FFFD
#: how often the tap samples the ECU's run-queue wait, and the least wait it reports (below any check's tolerance)
RUNQ_SAMPLE_S = 0.001
RUNQ_REPORT_S = 10e-6
HEARTBEAT_S = 0.005
#: a stall probe's wake-up ``data`` ns (little endian) after its deadline ``stamp``, on CPU ``dlc``
PROBE_ID = 0xFFFF_FFFC
#: the probe's period: a CPU taken away for longer than this always delays one of its wake-ups (tuned here: its
#: cost, docs/performance.md, against the 1 ms cycle of the ECU whose stalls it must see)
PROBE_PERIOD_S = 0.001
#: the probe wakes this far into its period, on whole periods of CLOCK_MONOTONIC, where the plant starts its
#: slots (``plant_hil.nodes.vehicle_runtime.run_realtime``): half a period away from the sensor frame and the
#: ECU's answer to it, so that its own wake-up (tens of us at a priority above the ECU's) does not delay them
PROBE_PHASE = 0.5
#: the least lateness a probe reports: below the tightest tolerance of a check (0.1 ms, BrakeCmd at +-10 %)
PROBE_REPORT_S = 50e-6
#: a probe also says how far it has measured its CPU (a record of lateness 0) this often, so that a verdict can
#: wait for a CPU that is gone right now to come back and report it
PROBE_PROGRESS_S = 0.005
FLAG_EXTENDED = 1

#: a plant period that starts later than this after its nominal time is reported (``late``); what a check
#: tolerates is decided by the test process (plant_hil.testing.rt_timing)
REPORT_LATE_S = 200e-6

#: the plant says how far its timing is reported (``at``: every late period before it has been sent) this often
#: in its periods, so that a verdict never waits on a stall the plant has not been able to report yet
PROGRESS_PERIODS = 5

#: the tap's pipe: room for about 30 000 records (several seconds of a loaded bus) while the test process is busy
PIPE_BYTES = 1 << 20


def pack_frame(stamp: float, read: float, arbitration_id: int, extended: bool, dlc: int, data: bytes) -> bytes:
    return RECORD.pack(stamp, read, arbitration_id, FLAG_EXTENDED if extended else 0, dlc, bytes(data[:8]))


def send_msg(sock: socket.socket, **msg) -> None:
    sock.send(json.dumps(msg, separators=(",", ":")).encode())


def recv_msg(sock: socket.socket) -> dict | None:
    """The next control message, None when the peer closed."""
    data = sock.recv(1 << 20)
    if not data:
        return None
    return json.loads(data)
