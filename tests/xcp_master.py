"""pyxcp as the master of the ECU's XCP slave in tests: its configuration for a rig bus, seed and key from the
ECU's secret, and a DAQ policy that keeps what arrives (the ECU's DAQ timestamps, to count lost packets)."""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys

import can
from diag_bus_util import REPO
from pyxcp.config import create_application_from_config, set_application
from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
from pyxcp.master import Master

from ecu.comms import dbc
from ecu.comms.can_fd import on_bus
from ecu.diag.security import compute_key
from ecu.xcp.memory import Quantity

#: A2L data type -> pyxcp's DAQ measurement type
PYXCP_TYPES = {"UBYTE": "U8", "SBYTE": "I8", "UWORD": "U16", "SWORD": "I16", "ULONG": "U32", "SLONG": "I32",
               "FLOAT32_IEEE": "F32"}


def master(spec: str, secret: bytes, policy=None, rx_poll_s: float = 0.0, fd: bool = False) -> Master:
    """A pyxcp master on ``spec`` (``unixdgram:NAME``, or ``socketcan:vcan0``): a unixdgram channel gets a user-space receive queue, as a CAN
    adapter's receive buffer (the kernel queue of a Unix datagram socket holds 10 frames). pyxcp opens its
    python-can bus with ``can_filters`` for CAN_ID_SLAVE (XcpRes) itself; the unixdgram senders apply them, so
    that queue holds the slave's packets only. ``rx_poll_s`` > 0: its reader thread empties the socket that often
    instead of waking for each packet (unixdgram ``rx_poll_s``, as a USB CAN adapter's poll). ``fd``: XCP on CAN
    FD, pyxcp's ``fd`` on the DBC's FD frames (XcpCmdFd / XcpResFd), as an ECU with ``[can] fd = true`` speaks it."""
    interface, _, channel = spec.partition(":")
    if interface == "unixdgram":  # (a SocketCAN link is the kernel's: its socket buffer is the adapter's)
        channel += ("&" if "?" in channel else "?") + "rx_queue_size=100000"  # a timed bus has ?bitrate= already
        if rx_poll_s > 0:
            channel += f"&rx_poll_s={rx_poll_s}"
    cmd, res = on_bus("XcpCmd", fd), on_bus("XcpRes", fd)
    app = create_application_from_config({
        "Transport": {"CAN": {"interface": interface, "channel": channel, "fd": fd,
                              "can_id_master": dbc.frame_id(cmd), "can_id_slave": dbc.frame_id(res)}},
        "General": {"seed_n_key_function": lambda resource, seed: compute_key(secret, resource, seed, 16)},
    }, log_level=logging.WARNING)
    set_application(app)  # pyxcp's DAQ processor asks for the application: else it parses sys.argv for one
    if interface != "socketcan":
        return Master("can", config=app, policy=policy)
    # python-can's SocketCAN bus binds its socket before it sets the kernel filter, so a frame of another node
    # can enter the queue in between, and pyxcp takes whatever it reads for its slave's: a foreign frame whose
    # first byte is below 0xFC is a DAQ packet to it, fed to the DAQ policy before setup() gave it its decoder
    # (a segmentation fault in pyxcp 0.29). Handed a bus of ours, pyxcp filters what it reads in software too.
    bus = can.Bus(interface="socketcan", channel=channel, fd=fd,
                  can_filters=[{"can_id": dbc.frame_id(res), "can_mask": 0x7FF, "extended": False}])
    return _OwnBusMaster(bus, app, policy)


class _OwnBusMaster(Master):
    """A pyxcp master on a python-can bus it was handed (pyxcp leaves such a bus open): shut down with it."""

    def __init__(self, bus: can.BusABC, app, policy):
        self._own_bus = bus
        try:
            super().__init__("can", config=app, policy=policy, transport_layer_interface=bus)
        except BaseException:
            bus.shutdown()
            raise

    def close(self):
        try:
            super().close()
        finally:
            self._own_bus.shutdown()


@contextlib.contextmanager
def yielding_cpu(enabled: bool = True):
    """The calling thread, and the threads it starts meanwhile (pyxcp's, the bus's reader), at SCHED_BATCH, restored
    on exit (bench/xcp_daq_master.py --policy batch). Linux's fair scheduler wakes a batch task without preempting
    the running one: a DTO the ECU sends then does not stop the ECU's cycle to run the master, but the master's
    reader also waits for a CPU hog's time slice to end, longer than the 10 frames of its socket queue last: under
    a foreign load it loses DTOs. So the tests' master keeps its normal policy. No privilege needed; where the
    policy is missing or refused, nothing."""
    prev = None
    if enabled and hasattr(os, "SCHED_BATCH"):
        try:
            prev = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        except OSError:
            prev = None
    try:
        yield
    finally:
        if prev is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, *prev)


def daq_list(name: str, event: int, quantities: list[Quantity]) -> DaqList:
    return DaqList(name, event, False, True, [(q.name, q.address, 0, PYXCP_TYPES[q.dtype]) for q in quantities],
                   0, 1)


class Keep(DaqOnlinePolicy):
    """Every decoded DAQ sample: rows[list] = [(ECU timestamp in ns, values)]."""

    def __init__(self, lists):
        # with a logger pyxcp does not look for its global application (which would parse sys.argv)
        super().__init__(lists, logger=logging.getLogger("pyxcp.daq"))
        self.pid_off = False  # what pyxcp reads from the application otherwise
        self.rows: dict[int, list] = {i: [] for i in range(len(lists))}

    def initialize(self):
        pass

    def finalize(self):
        pass

    def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
        self.rows[daq_list].append((timestamp1, list(payload)))


def lost_and_late(rows, period_ns: int) -> tuple[int, int]:
    """Samples missing between the first and the last (ECU timestamps one event period apart), and samples out
    of order (a timestamp not after the one before)."""
    stamps = [t for t, _ in rows]
    late = sum(1 for a, b in zip(stamps, stamps[1:]) if b <= a)
    lost = sum(round((b - a) / period_ns) - 1 for a, b in zip(stamps, stamps[1:]) if b > a)
    return lost, late


def feeder_process(spec: str, speed_mps: float, slip: float, demand_nm: float) -> subprocess.Popen:
    """The quarter car's WheelSpeed frames at 1 kHz from a process of their own (tests/diag_bus_util.Feeder),
    so that they share no interpreter lock with the master; stops when its stdin closes."""
    code = (f"import sys; sys.path[:0] = [{str(REPO / 'tests')!r}, {str(REPO)!r}]\n"
            "from diag_bus_util import Feeder\n"
            f"f = Feeder({spec!r}, 1000.0)\n"
            f"f.speed_mps, f.slip, f.demand_nm = {speed_mps}, {slip}, {demand_nm}\n"
            "sys.stdin.read()\nf.close()\n")
    return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, cwd=REPO)


def write_daq_mf4(path, names: list[str], lists: list[list[Quantity]], rows: dict[int, list], comment: str):
    """A DAQ recording as MF4: one channel group per DAQ list (``names``), its master the ECU's DAQ timestamps
    [s], each measurement in physical units (raw * scale + offset, the A2L's conversion) with its unit."""
    import numpy as np

    from plant_hil.runs.mf4 import Mf4Group, write_mf4_groups

    groups = []
    for i, (name, quantities) in enumerate(zip(names, lists)):
        stamps = np.array([t for t, _ in rows[i]], dtype=np.float64) * 1e-9
        raw = np.array([v for _, v in rows[i]], dtype=np.float64).reshape(len(rows[i]), len(quantities))
        columns = {q.name: (raw[:, j] * q.scale + q.offset, q.unit) for j, q in enumerate(quantities)}
        groups.append(Mf4Group(stamps, columns, name, f"XCP DAQ list {i} ({name})",
                               {q.name: q.comment for q in quantities}))
    return write_mf4_groups(path, groups, comment)
