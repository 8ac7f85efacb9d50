"""Dynamic DAQ lists of the XCP slave: allocation, ODT entries, modes, start/stop and the DTOs of an event.

The master builds the configuration with FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY (in that order, the
standard's allocation sequence), SET_DAQ_PTR / WRITE_DAQ and SET_DAQ_LIST_MODE, then starts lists with
START_STOP_DAQ_LIST / START_STOP_SYNCH. Identification field: absolute ODT numbers (one PID byte); the first ODT
of a list with timestamps carries a 2-byte timestamp after its PID, in ECU cycles (GET_DAQ_RESOLUTION_INFO:
unit 1 us, ticks = the cycle period in us). Every ODT is one DTO of at most ``max_dto`` bytes (``MAX_DTO`` on
classic CAN, ``MAX_DTO_FD`` on CAN FD), padded to a CAN FD length (``fd_length``) when longer than 8.

``sample(cycle, out)`` defines what a cycle sends: for each running list whose event is due (and whose
prescaler count is reached) it refreshes the measurements that list copies from the memory image (only those)
and runs the list's sampler, compiled at START (``ecu.xcp.daq_plan``: an entry that is one whole measurement is
packed straight from the ECU's state, any other copied from the image), which appends ``make(dlc, data)`` of
each DTO to ``out``. The ECU cycle runs ``cycle_sampler(cycle, out)``, the same steps of all running lists in
one function compiled at each start and stop (no method call, loop or list attribute read per cycle: cold after
the loop's sleep, each costs the cycle microseconds); tests/test_xcp_daq_plan.py: the same DTOs, byte for byte,
cycle after cycle. The work is bounded by the allocation limits (``XcpConfig``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ecu.xcp.config import XcpConfig
from ecu.xcp.daq_plan import Copied, Due, ListCode, OdtPlan, Packed, Sampler, compile_cycle, list_code, sampler_of
from ecu.xcp.memory import MemoryImage
from ecu.xcp.protocol import (
    ERR_ACCESS_DENIED,
    ERR_DAQ_ACTIVE,
    ERR_DAQ_CONFIG,
    ERR_MEMORY_OVERFLOW,
    ERR_MODE_NOT_VALID,
    ERR_OUT_OF_RANGE,
    ERR_SEQUENCE,
    MAX_DAQ_PID,
    MODE_DIRECTION_STIM,
    MODE_PID_OFF,
    MODE_RUNNING,
    MODE_SELECTED,
    MODE_TIMESTAMP,
    XcpError,
)

MAX_DTO = 8  # XCP on CAN, classic CAN: one DTO per 8-byte frame
MAX_DTO_FD = 64  # XCP on CAN FD: one DTO per frame of up to 64 bytes
TIMESTAMP_BYTES = 2
MAX_ODT_ENTRY_SIZE = MAX_DTO - 1  # an entry fits one ODT after its PID
#: ISO 11898-1 CAN FD data lengths above 8 bytes (DLC 9..15)
FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)


def fd_length(n: int) -> int:
    """The frame length of an ``n``-byte XCP packet: ``n`` up to 8, else the next CAN FD length (the rest is
    padding, XCP on CAN FD)."""
    if n <= 8:
        return n
    for length in FD_LENGTHS:
        if n <= length:
            return length
    raise ValueError(f"an XCP packet of {n} bytes: a CAN FD frame holds 64")
_TS_FMT = "H"  # TIMESTAMP_BYTES

# allocation states: the standard's sequence FREE_DAQ -> ALLOC_DAQ -> ALLOC_ODT -> ALLOC_ODT_ENTRY
_FREED, _DAQ, _ODT, _ENTRY = range(4)


class DaqList:
    def __init__(self) -> None:
        self.odts: list[list[tuple[int, int]]] = []  # per ODT: (address, size) entries
        self.mode = 0  # MODE_TIMESTAMP only (the other bits are state)
        self.event = -1  # none assigned yet
        self.prescaler = 1
        self.priority = 0
        self.selected = False
        self.running = False
        self.first_pid = 0
        self.count = 0  # prescaler counter
        self.every = 1  # cycles between two events of the list's event channel
        # built at start: the compiled sampler of its ODTs, the refreshers of what its copied entries read
        self.code: ListCode | None = None
        self.sampler: Sampler | None = None
        self.refresh: tuple[Callable[[], None], ...] = ()


class DaqProcessor:
    def __init__(self, image: MemoryImage, config: XcpConfig, events: list[tuple[str, int]],
                 make: Callable[[int, bytearray], Any], max_dto: int = MAX_DTO):
        self.image = image
        self.make = make  # (frame length, data) -> the DTO's frame
        self.max_dto = max_dto
        self.max_entry_size = max_dto - 1  # an entry fits one ODT after its PID
        self.cfg = config
        self.events = events  # (name, every n cycles)
        self.lists: list[DaqList] = []
        self._state = _FREED
        self._odts = self._entries = 0
        self._ptr: tuple[DaqList, list[tuple[int, int]], int] | None = None
        self.running: list[DaqList] = []
        self.dtos_sent = 0
        #: each ODT's DTO frame made once at START and refilled at each event (``ecu.xcp.daq_plan``, reuse): set
        #: only by an owner whose every consumer of the frames copies or reads them within the cycle (the ECU
        #: process: a python-can bus copies in ``send``); off, a fresh frame per DTO (a list a caller may keep)
        self.reuse_frames = False
        #: what the ECU cycle runs: the DTOs of the running lists due in a cycle (``sample``), compiled into one
        #: function at each start and stop (``ecu.xcp.daq_plan.compile_cycle``), per set of running lists once
        self.cycle_sampler: Callable[[int, list[Any]], None] = _nothing
        #: how the lists' ODTs are packed (``ecu.xcp.daq_plan.list_code``): None where dto_kernel.c is built, by
        #: it; False by the generated Python, its reference (tests compare the two)
        self.kernel: bool | None = None
        self._cycle_samplers: dict[tuple[DaqList, ...], Callable[[int, list[Any]], None]] = {}

    # ------------------------------------------------------------------ allocation
    def _check_idle(self) -> None:
        if self.running:
            raise XcpError(ERR_DAQ_ACTIVE, "stop the running DAQ lists first")

    def free(self) -> None:
        self.stop_all()
        self.lists = []
        self._cycle_samplers.clear()
        self._state = _FREED
        self._odts = self._entries = 0
        self._ptr = None

    def alloc_daq(self, count: int) -> None:
        self._check_idle()
        if self._state != _FREED:
            raise XcpError(ERR_SEQUENCE, "ALLOC_DAQ: FREE_DAQ first")
        if count > self.cfg.max_daq_lists:
            raise XcpError(ERR_MEMORY_OVERFLOW, f"{count} DAQ lists: at most {self.cfg.max_daq_lists}")
        self.lists = [DaqList() for _ in range(count)]
        self._state = _DAQ

    def _list(self, number: int) -> DaqList:
        if not 0 <= number < len(self.lists):
            raise XcpError(ERR_OUT_OF_RANGE, f"DAQ list {number}: {len(self.lists)} allocated")
        return self.lists[number]

    def alloc_odt(self, daq: int, count: int) -> None:
        self._check_idle()
        if self._state not in (_DAQ, _ODT):
            raise XcpError(ERR_SEQUENCE, "ALLOC_ODT: after ALLOC_DAQ, before ALLOC_ODT_ENTRY")
        lst = self._list(daq)
        if lst.odts or self._odts + count > self.cfg.max_odts:
            raise XcpError(ERR_MEMORY_OVERFLOW, f"ODTs: at most {self.cfg.max_odts} in all")
        lst.odts = [[] for _ in range(count)]
        self._odts += count
        self._state = _ODT

    def alloc_entries(self, daq: int, odt: int, count: int) -> None:
        self._check_idle()
        if self._state not in (_ODT, _ENTRY):
            raise XcpError(ERR_SEQUENCE, "ALLOC_ODT_ENTRY: after ALLOC_ODT")
        lst = self._list(daq)
        if not 0 <= odt < len(lst.odts):
            raise XcpError(ERR_OUT_OF_RANGE, f"ODT {odt} of DAQ list {daq}: {len(lst.odts)} allocated")
        if lst.odts[odt] or self._entries + count > self.cfg.max_odt_entries:
            raise XcpError(ERR_MEMORY_OVERFLOW, f"ODT entries: at most {self.cfg.max_odt_entries} in all")
        lst.odts[odt] = [(0, 0)] * count
        self._entries += count
        self._state = _ENTRY

    def set_ptr(self, daq: int, odt: int, entry: int) -> None:
        self._check_idle()
        lst = self._list(daq)
        if not 0 <= odt < len(lst.odts) or not 0 <= entry < len(lst.odts[odt]):
            raise XcpError(ERR_OUT_OF_RANGE, f"DAQ pointer {daq}/{odt}/{entry} not allocated")
        self._ptr = (lst, lst.odts[odt], entry)

    def write(self, bit_offset: int, size: int, ext: int, address: int) -> None:
        self._check_idle()
        if self._ptr is None:
            raise XcpError(ERR_SEQUENCE, "WRITE_DAQ: SET_DAQ_PTR first")
        lst, entries, i = self._ptr
        if i >= len(entries):
            raise XcpError(ERR_OUT_OF_RANGE, "WRITE_DAQ: past the last entry of the ODT")
        if bit_offset != 0xFF or ext != 0 or not 1 <= size <= self.max_entry_size:
            raise XcpError(ERR_OUT_OF_RANGE, f"WRITE_DAQ bit {bit_offset} size {size} ext {ext}")
        try:
            self.image.region(address, size, 0)
        except XcpError:
            raise XcpError(ERR_ACCESS_DENIED, f"WRITE_DAQ 0x{address:08X}+{size}") from None
        entries[i] = (address, size)
        self._ptr = (lst, entries, i + 1)

    # ------------------------------------------------------------------ modes, start / stop
    def set_mode(self, mode: int, daq: int, event: int, prescaler: int, priority: int) -> None:
        lst = self._list(daq)
        if lst.running:
            raise XcpError(ERR_DAQ_ACTIVE, f"DAQ list {daq} is running")
        if mode & (MODE_DIRECTION_STIM | MODE_PID_OFF):
            raise XcpError(ERR_MODE_NOT_VALID, "STIM and PID_OFF are not supported")
        if not 0 <= event < len(self.events) or prescaler < 1:
            raise XcpError(ERR_OUT_OF_RANGE, f"event {event} (of {len(self.events)}), prescaler {prescaler}")
        lst.mode = mode & MODE_TIMESTAMP
        lst.event, lst.prescaler, lst.priority = event, prescaler, priority

    def get_mode(self, daq: int) -> tuple[int, int, int, int]:
        lst = self._list(daq)
        mode = lst.mode | (MODE_SELECTED if lst.selected else 0) | (MODE_RUNNING if lst.running else 0)
        return mode, max(lst.event, 0), lst.prescaler, lst.priority

    def _first_pid(self, lst: DaqList) -> int:
        pid = 0
        for other in self.lists:
            if other is lst:
                return pid
            pid += len(other.odts)
        return pid

    def _prepare(self, lst: DaqList) -> None:
        if lst.event < 0 or not lst.odts or any(size == 0 for odt in lst.odts for _, size in odt):
            raise XcpError(ERR_DAQ_CONFIG, "DAQ list without event, ODTs or written entries")
        first = self._first_pid(lst)
        if first + len(lst.odts) - 1 > MAX_DAQ_PID:
            raise XcpError(ERR_DAQ_CONFIG, "more ODTs than DTO identifiers")
        plans = []
        ranges = []
        for j, odt in enumerate(lst.odts):
            pos = 1 + (TIMESTAMP_BYTES if j == 0 and lst.mode & MODE_TIMESTAMP else 0)
            entries: list[Packed | Copied] = []
            for address, size in odt:
                conv = self.image.conversion_at(address, size)
                if conv is not None:
                    entries.append(Packed(pos, conv))
                else:
                    buf, at = self.image.region(address, size, 0)
                    entries.append(Copied(pos, buf, at, size))
                    ranges.append((address, size))
                pos += size
            if pos > self.max_dto:
                raise XcpError(ERR_DAQ_CONFIG, f"ODT {j}: {pos} bytes, a DTO holds {self.max_dto}")
            plans.append(OdtPlan(first + j, fd_length(pos), entries))  # padded with 0x00 past the entries
        lst.first_pid = first
        lst.every = self.events[lst.event][1]
        number = self.lists.index(lst)
        lst.code = list_code(plans, bool(lst.mode & MODE_TIMESTAMP), self.make, _TS_FMT, self.reuse_frames,
                             prefix=f"L{number}_", kernel=self.kernel)
        lst.sampler = sampler_of(lst.code)
        self._cycle_samplers.clear()  # those of this list hold its old code
        lst.refresh = self.image.refreshers_for(ranges)

    def start_stop(self, mode: int, daq: int) -> int:
        """START_STOP_DAQ_LIST: 0 stop, 1 start, 2 select; returns the list's first PID."""
        lst = self._list(daq)
        if mode not in (0, 1, 2):
            raise XcpError(ERR_MODE_NOT_VALID, f"START_STOP_DAQ_LIST mode {mode}")
        if mode == 0:
            self._stop(lst)
            return self._first_pid(lst)
        if not lst.running:
            self._prepare(lst)
        if mode == 1:
            self._start(lst)
        else:
            lst.selected = True
        return lst.first_pid

    def synch(self, mode: int) -> None:
        """START_STOP_SYNCH: 0 stop all, 1 start the selected lists, 2 stop the selected lists."""
        if mode not in (0, 1, 2):
            raise XcpError(ERR_MODE_NOT_VALID, f"START_STOP_SYNCH mode {mode}")
        if mode == 0:
            self.stop_all()
            return
        for lst in self.lists:
            if lst.selected:
                lst.selected = False
                if mode == 1:
                    self._start(lst)
                else:
                    self._stop(lst)

    def _start(self, lst: DaqList) -> None:
        lst.selected = False
        if not lst.running:
            lst.running = True
            lst.count = 0
            self.running.append(lst)
            self._running_changed()

    def _stop(self, lst: DaqList) -> None:
        lst.selected = False
        if lst.running:
            lst.running = False
            self.running.remove(lst)
            self._running_changed()

    def _running_changed(self) -> None:
        key = tuple(self.running)
        fn = self._cycle_samplers.get(key)
        if fn is None:
            fn = self._cycle_samplers[key] = compile_cycle(
                [Due(lst.code, lst.every, lst.prescaler, lst, lst.refresh) for lst in self.running
                 if lst.code is not None], self)
        self.cycle_sampler = fn

    def stop_all(self) -> None:
        for lst in list(self.running):
            self._stop(lst)

    # ------------------------------------------------------------------ the ECU cycle
    def sample(self, cycle: int, out: list[Any]) -> None:
        """Append the DTOs of the lists whose event is due in ``cycle`` to ``out`` (timestamp: the cycle,
        mod 2^16): the definition, list by list, of what ``cycle_sampler`` does in one compiled function."""
        for lst in self.running:
            if cycle % lst.every:
                continue
            if lst.prescaler > 1:
                lst.count += 1
                if lst.count < lst.prescaler:
                    continue
                lst.count = 0
            for r in lst.refresh:
                r()
            self.dtos_sent += lst.sampler(cycle, out)  # type: ignore[misc]  # set at START


def _nothing(cycle: int, out: list[Any]) -> None:
    """The cycle sampler while no list runs."""
