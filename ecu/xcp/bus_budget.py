"""What XCP DAQ adds to the bus: DTOs per event of a DAQ configuration and the worst-case load with them.

A DAQ list is packed into ODTs as pyxcp packs it (first fit, largest measurement first): the first ODT of a list
with timestamps holds ``MAX_DTO - 1 - 2`` data bytes (PID, 2-byte timestamp), every further one ``MAX_DTO - 1``.
Each ODT is one classic-CAN frame (8 bytes at worst-case stuffing: ``ecu.comms.dbc.frame_bits_worst_case``)
per event. The command link (XcpCmd / XcpRes responses) is already in the DBC's load as a transfer on request
(``ecu.comms.dbc.diagnostic_load``: one tester frame per ms, UDS or XCP), so the DTOs count on top of
``ecu.comms.dbc.worst_rig_load``.

``ISSUE_DAQ`` is the measurement of the rig's acceptance test: 2 measurements on the 1 ms event and 8 on the
10 ms event, 16-bit fixed point (the ECU's integer MEASUREMENTs, ``ecu.xcp.memory``). On CAN FD (XCP on CAN FD,
MAX_DTO 64) all 8 go on the 1 ms event (``ISSUE_DAQ_FD``): one DTO of 1 + 2 + 16 bytes, padded to the CAN FD
length 20, whose time on the wire ``fd_daq_load`` counts at the arbitration and data bit rates (BRS).
"""

from __future__ import annotations

from collections.abc import Sequence

from ecu.comms import dbc
from ecu.comms.frame_time import BitTiming, worst_case_bits
from ecu.xcp.daq import MAX_DTO, TIMESTAMP_BYTES, fd_length

#: (event period in s, byte sizes of the measurements on it)
DaqConfig = Sequence[tuple[float, Sequence[int]]]
ISSUE_DAQ: DaqConfig = ((0.001, (2, 2)), (0.010, (2,) * 8))
ISSUE_DAQ_FD: DaqConfig = ((0.001, (2,) * 8), (0.010, (2, 2)))
#: the data phase of the rig's CAN FD bus when it is timed (docs/bus.md: ``unixdgram:?bitrate=..&data_bitrate=2M``)
FD_DATA_BITRATE_BPS = 2_000_000


def odts_needed(sizes: Sequence[int], timestamps: bool = True, max_dto: int = MAX_DTO) -> int:
    """ODTs (= DTO frames per event) for measurements of ``sizes`` bytes, first fit decreasing."""
    return len(odt_bytes(sizes, timestamps, max_dto))


def odt_bytes(sizes: Sequence[int], timestamps: bool = True, max_dto: int = MAX_DTO) -> list[int]:
    """The packet length of each ODT (PID, timestamp in the first, its entries) for measurements of ``sizes``
    bytes packed first fit decreasing into DTOs of ``max_dto`` bytes."""
    free: list[int] = []
    for size in sorted(sizes, reverse=True):
        for i, room in enumerate(free):
            if room >= size:
                free[i] -= size
                break
        else:
            room = max_dto - 1 - (TIMESTAMP_BYTES if timestamps and not free else 0)
            if size > max_dto - 1:
                raise ValueError(f"a {size}-byte measurement does not fit a {max_dto}-byte DTO")
            if size > room:  # the timestamped first ODT cannot take it: it stays as small as it is
                free.append(room)
                room = max_dto - 1
            free.append(room - size)
    return [max_dto - room for room in free]


def daq_frames(config: DaqConfig = ISSUE_DAQ) -> list[tuple[str, float]]:
    """(name, period in s) of every DTO the configuration sends: one per ODT per event."""
    out = []
    for k, (period_s, sizes) in enumerate(config):
        out += [(f"XcpDaq{k}.{j}", period_s) for j in range(odts_needed(sizes))]
    return out


def daq_load(config: DaqConfig = ISSUE_DAQ, bitrate: int | None = None) -> float:
    """Load (0..1) of the configuration's DTOs at ``bitrate`` (default: the DBC's)."""
    rate = bitrate or dbc.bitrate_bps()
    bits = dbc.frame_bits_worst_case(MAX_DTO)
    return sum(bits / period_s for _, period_s in daq_frames(config)) / rate


def fd_daq_load(config: DaqConfig = ISSUE_DAQ_FD, bitrate: int | None = None,
                data_bitrate: int = FD_DATA_BITRATE_BPS, max_dto: int = 64) -> float:
    """Load (0..1) of the configuration's DTOs as CAN FD frames with BRS (XcpResFd), each padded to its CAN FD
    length, at worst-case stuffing: arbitration phase at ``bitrate`` (the DBC's), data phase at ``data_bitrate``."""
    timing = BitTiming(bitrate or dbc.bitrate_bps(), data_bitrate)
    busy_ns = 0.0
    for period_s, sizes in config:
        for n in odt_bytes(sizes, True, max_dto):
            busy_ns += timing.frame_ns(worst_case_bits(fd_length(n), fd=True, brs=True)) / period_s
    return busy_ns * 1e-9


def worst_load_with_daq(config: DaqConfig = ISSUE_DAQ, bitrate: int | None = None) -> tuple[str, float]:
    """The worst rig configuration and its worst-case load (0..1): cyclic frames, a tester transfer running
    (UDS or XCP commands) and the DAQ of ``config``."""
    rig, load = dbc.worst_rig_load(bitrate)
    return rig, load + daq_load(config, bitrate)


def format_budget(config: DaqConfig = ISSUE_DAQ, bitrate: int | None = None) -> str:
    rate = bitrate or dbc.bitrate_bps()
    rig, worst = worst_load_with_daq(config, bitrate)
    lines = [f"XCP DAQ on classic CAN at {rate / 1000:g} kbit/s (DTO = one 8-byte frame, 2-byte timestamps):"]
    for period_s, sizes in config:
        n = odts_needed(sizes)
        lines.append(f"  {len(sizes)} measurements ({sum(sizes)} bytes) every {period_s * 1e3:g} ms: {n} DTO(s) = "
                     f"{100 * n * dbc.frame_bits_worst_case(MAX_DTO) / period_s / rate:.2f} %")
    lines.append(f"  worst case: the {rig} rig with a tester transfer and this DAQ = {100 * worst:.2f} %")
    return "\n".join(lines)
