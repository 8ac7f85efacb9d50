"""Worst-case response times of CAN frames: the schedulability analysis of Davis, Burns, Bril and Lukkien,
"Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised", Real-Time Systems 35
(2007), sec. 5 (eqs. 12-17), for frames that are queued at most once per period (sporadic, minimum interval
``period_ns``) with queueing jitter ``jitter_ns``, each node sending its highest-priority pending frame.

For frame m (identifier order: lower wins), C its longest transmission (worst-case stuffing, intermission
included: ``ecu.comms.frame_time.worst_case_bits`` at the bus's ``BitTiming``; an FD frame with BRS its
arbitration phase at the nominal rate, its data phase at the data rate), B the longest frame of lower priority
(it may have just started; on a mixed bus a lower-priority FD frame's C), hp(m) the frames of higher priority:

    busy period t = B + sum over hep(m) of ceil((t + J_k) / T_k) C_k            (from t = C_m; eq. 12)
    instances  Q = ceil((t + J_m) / T_m)                                        (eq. 13)
    queueing   w(q) = B + q C_m + sum over hp(m) of ceil((w + J_k + tau) / T_k) C_k   (eq. 15, q = 0..Q-1)
    response   R = max over q of J_m + w(q) - q T_m + C_m                        (eqs. 16, 17)

with tau one bit time. A frame whose busy period does not close (load >= 1 at its level) has no bound (None).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class CanFrame:
    name: str
    frame_id: int  # arbitration order: lower wins (11-bit identifiers here)
    period_ns: int  # minimum interval between two queueings
    tx_ns: int  # longest transmission, intermission included
    jitter_ns: int = 0


def response_times(frames: list[CanFrame], bit_ns: float, horizon_ns: int = 10**12) -> dict[str, int | None]:
    """Worst-case response time of every frame (ns, from its queueing to the end of its intermission), or None
    where the analysis finds no bound within ``horizon_ns``."""
    order = sorted(frames, key=lambda f: f.frame_id)
    out: dict[str, int | None] = {}
    for i, m in enumerate(order):
        hp, lp = order[:i], order[i + 1:]
        blocking = max((f.tx_ns for f in lp), default=0)
        hep = hp + [m]
        t = m.tx_ns
        while True:
            nxt = blocking + sum(math.ceil((t + f.jitter_ns) / f.period_ns) * f.tx_ns for f in hep)
            if nxt == t or nxt > horizon_ns:
                break
            t = nxt
        if t != nxt:
            out[m.name] = None
            continue
        instances = math.ceil((t + m.jitter_ns) / m.period_ns)
        worst = 0
        for q in range(instances):
            w = blocking + q * m.tx_ns
            while True:
                nxt = blocking + q * m.tx_ns + sum(math.ceil((w + f.jitter_ns + bit_ns) / f.period_ns) * f.tx_ns
                                                   for f in hp)
                if nxt == w:
                    break
                w = nxt
            worst = max(worst, m.jitter_ns + w - q * m.period_ns + m.tx_ns)
        out[m.name] = round(worst)
    return out


def rig_frames(rig: str, bitrate_bps: int, untimed: set[int], data_bitrate_bps: int = 0,
               fd: bool = False) -> list[CanFrame]:
    """The frames of DBC rig configuration ``rig`` that take wire time, at their DBC cycle times (an event
    frame's cycle time is its minimum interval), with their worst-case transmission at ``bitrate_bps`` (and
    ``data_bitrate_bps``, the data phase of an FD frame with BRS; 0: a Classical CAN bus). ``fd``: the rig sends
    its CAN FD frames in place of the Classical ones they replace (``[can] fd``, ``ecu.comms.can_fd``). Frames
    sent on request and rig-only frames are not in the schedule (as in ``dbc.bus_load``)."""
    from ecu.comms import dbc
    from ecu.comms.can_fd import replaced_frames
    from ecu.comms.frame_time import BitTiming, worst_case_bits

    timing = BitTiming(bitrate_bps, data_bitrate_bps)
    replaced = replaced_frames(fd)
    frames = []
    for name in dbc.rig_frames(rig, fd=fd):
        msg = dbc.message(name)
        if msg.frame_id in untimed or name in replaced or msg.send_type in (dbc.ON_REQUEST, dbc.RIG_ONLY):
            continue
        brs = dbc.bitrate_switch(name) and timing.fd
        bits = worst_case_bits(msg.length, extended=msg.is_extended_frame, fd=msg.is_fd, brs=brs)
        frames.append(CanFrame(name, msg.frame_id, round(dbc.cycle_time_s(name) * 1e9), timing.frame_ns(bits)))
    return sorted(frames, key=lambda f: f.frame_id)


def daq_and_tester_frames(bitrate_bps: int, daq: object = None, *, data_bitrate_bps: int = 0,
                          fd: bool = False) -> list[CanFrame]:
    """What a tester and XCP DAQ add to a rig's frames: the tester link as one frame per its minimum interval
    at the highest-priority on-request identifier (a UDS transfer or XCP commands, ``ecu.comms.dbc
    .diagnostic_load``), and one frame per DTO of the DAQ configuration ``daq`` (default: the rig's acceptance
    measurement, ``ecu.xcp.bus_budget.ISSUE_DAQ``, or ``ISSUE_DAQ_FD`` with ``fd``) on the XCP response
    identifier at its event's period.  ``fd``: the link and the DTOs are the CAN FD ones (XcpResFd, each DTO its
    ODT's length padded to a CAN FD length, MAX_DTO 64; the tester link a 64-byte FD frame), with bit rate
    switching to ``data_bitrate_bps`` where the DBC says so."""
    from ecu.comms import dbc
    from ecu.comms.frame_time import BitTiming, worst_case_bits
    from ecu.xcp import bus_budget
    from ecu.xcp.daq import fd_length

    timing = BitTiming(bitrate_bps, data_bitrate_bps)

    def tx_ns(name: str, length: int) -> int:
        brs = dbc.bitrate_switch(name) and timing.fd
        return round(timing.frame_ns(worst_case_bits(length, fd=dbc.message(name).is_fd, brs=brs)))

    links = [n for n in dbc.on_request_frames(fd=fd) if dbc.message(n).is_fd == fd]
    link = min(links, key=dbc.frame_id)
    interval_s = min(dbc.cycle_time_s(n) for n in links if dbc.message(n).length)
    frames = [CanFrame("tester link", dbc.frame_id(link), round(interval_s * 1e9), tx_ns(link, dbc.message(link).length))]
    res = "XcpResFd" if fd else "XcpRes"
    config = (bus_budget.ISSUE_DAQ_FD if fd else bus_budget.ISSUE_DAQ) if daq is None else daq
    max_dto = 64 if fd else bus_budget.MAX_DTO
    for k, (period_s, sizes) in enumerate(config):  # type: ignore[attr-defined]
        for j, n in enumerate(bus_budget.odt_bytes(sizes, True, max_dto)):
            frames.append(CanFrame(f"XcpDaq{k}.{j}", dbc.frame_id(res), round(period_s * 1e9),
                                   tx_ns(res, fd_length(n) if fd else dbc.message(res).length)))
    return frames
