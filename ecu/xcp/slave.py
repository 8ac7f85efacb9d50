"""The ECU's XCP-on-CAN slave: one command at most per ECU cycle, its response, and the DTOs of the due events.

Driven like the UDS server (``ecu.diag.node.DiagNode`` calls it; no thread, no clock of its own, no I/O):

* ``on_frame(msg)``: a CMD frame is queued (bounded);
* ``begin_cycle()``: a queued calibration job runs here, between two ECU cycles (a DOWNLOAD to the working page,
  a page switch, COPY_CAL_PAGE), through the same range check as a UDS write
  (``ecu.diag.calibration.check_value``) and the same NVM path (``CalibrationPort.commit_calibration``);
* ``end_cycle(app, out, lateness_ns)``: a held response once its job is done, else one block-upload frame, else
  at most one command (every ``command_interval_cycles``), then the DAQ lists' DTOs of this cycle into ``out``.

Not connected, the slave is silent to every command but CONNECT (XCP part 2); a frame without a byte carries
no command and is ignored; an FD frame on a Classical CAN bus is refused (``rejected``), as every FD frame is there. On a CAN FD bus (``fd``) it is XCP on CAN FD on the DBC's FD frames (XcpCmdFd /
XcpResFd, ``ecu.comms.can_fd.on_bus``): MAX_CTO = MAX_DTO = 64, a packet longer than 8 bytes padded with 0x00 to
the next CAN FD length, the same commands and errors. Memory: ``ecu.xcp.memory``;
DAQ: ``ecu.xcp.daq``; seed and key: ``ecu.xcp.seed_key``; the standard's byte layouts are in ``_handle_*``.
"""

from __future__ import annotations

import dataclasses
import functools
import struct
import zlib
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import can

from ecu.comms.can_fd import on_bus
from ecu.comms.codec import _fd_message_factory, _new_message  # can.Message constructors without argument checks
from ecu.config import ControllerConfig
from ecu.diag.calibration import CalibrationRejected, CalibrationStore, check_value
from ecu.diag.description import Description
from ecu.diag.nvm import NvmStore
from ecu.xcp import protocol as p
from ecu.xcp.config import XcpConfig
from ecu.xcp.daq import MAX_DTO, MAX_DTO_FD, TIMESTAMP_BYTES, DaqProcessor, fd_length
from ecu.xcp.memory import MemoryImage
from ecu.xcp.protocol import XcpError
from ecu.xcp.seed_key import PROTECTED, SeedKey

MAX_CTO = 8  # XCP on CAN, classic CAN: one CTO per 8-byte frame
MAX_CTO_FD = 64  # XCP on CAN FD: one CTO per frame of up to 64 bytes
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
#: DAQ events (name, period in s): what the A2L lists and GET_DAQ_EVENT_INFO answers
EVENTS = (("1 ms cycle", 0.001), ("10 ms", 0.010))
_CAL_CMDS = frozenset({p.DOWNLOAD, p.SHORT_DOWNLOAD, p.SET_CAL_PAGE, p.GET_CAL_PAGE, p.COPY_CAL_PAGE})
_DAQ_CMDS = frozenset({p.SET_DAQ_PTR, p.WRITE_DAQ, p.SET_DAQ_LIST_MODE, p.GET_DAQ_LIST_MODE,
                       p.START_STOP_DAQ_LIST, p.START_STOP_SYNCH, p.GET_DAQ_CLOCK, p.GET_DAQ_PROCESSOR_INFO,
                       p.GET_DAQ_RESOLUTION_INFO, p.GET_DAQ_EVENT_INFO, p.FREE_DAQ, p.ALLOC_DAQ, p.ALLOC_ODT,
                       p.ALLOC_ODT_ENTRY})
#: minimum CTO length of each command (shorter: ERR_CMD_SYNTAX)
_MIN_LEN = {p.CONNECT: 2, p.DISCONNECT: 1, p.GET_STATUS: 1, p.SYNCH: 1, p.GET_COMM_MODE_INFO: 1, p.GET_ID: 2,
            p.GET_SEED: 3, p.UNLOCK: 2, p.SET_MTA: 8, p.UPLOAD: 2, p.SHORT_UPLOAD: 8, p.BUILD_CHECKSUM: 8,
            p.DOWNLOAD: 2, p.SHORT_DOWNLOAD: 8, p.SET_CAL_PAGE: 4, p.GET_CAL_PAGE: 3, p.COPY_CAL_PAGE: 5,
            p.SET_DAQ_PTR: 6, p.WRITE_DAQ: 8, p.SET_DAQ_LIST_MODE: 8, p.GET_DAQ_LIST_MODE: 4,
            p.START_STOP_DAQ_LIST: 4, p.START_STOP_SYNCH: 2, p.GET_DAQ_CLOCK: 1, p.GET_DAQ_PROCESSOR_INFO: 1,
            p.GET_DAQ_RESOLUTION_INFO: 1, p.GET_DAQ_EVENT_INFO: 4, p.FREE_DAQ: 1, p.ALLOC_DAQ: 4, p.ALLOC_ODT: 5,
            p.ALLOC_ODT_ENTRY: 6}


class CalibrationPort(Protocol):
    """What the slave needs of the diagnostic node (``ecu.diag.node.DiagNode`` implements it)."""

    calibration: CalibrationStore
    nvm: NvmStore

    def apply_working(self, config: ControllerConfig) -> None: ...  # run on it from the next cycle, not persisted
    def commit_calibration(self, field: str, value: float) -> None: ...  # persist, as a UDS write does


def a2l_name(app: Any) -> str:
    """The A2L file name (GET_ID type 1: without path and extension) of this ECU kind."""
    return "abs_ecu_4w" if hasattr(app, "abs4") else "abs_ecu"


def image_texts(description: Description, app: Any) -> dict[str, str]:
    """The constant strings of the memory image: GET_ID type 0 (ASCII) and 1 (A2L name), the event names."""
    ident = (description.did_by_name("part_number").value, description.did_by_name("software_version").value)
    texts = {"ascii": " ".join(ident), "a2l": a2l_name(app)}
    texts.update({f"event{i}": name for i, (name, _) in enumerate(EVENTS)})
    return texts


class XcpSlave:
    def __init__(self, description: Description, secret: bytes, *, config: XcpConfig | None = None,
                 max_attempts: int = 3, delay_s: float = 10.0, clock: Callable[[], float] = lambda: 0.0,
                 fd: bool = False):
        from ecu.comms import dbc

        self.cfg = config or XcpConfig()
        self.d = description
        self.clock = clock
        self.fd = fd
        self.max_cto, self.max_dto = (MAX_CTO_FD, MAX_DTO_FD) if fd else (MAX_CTO, MAX_DTO)
        self.cmd_frame, self.res_frame = on_bus("XcpCmd", fd), on_bus("XcpRes", fd)
        self.cmd_id, self.res_id = dbc.frame_id(self.cmd_frame), dbc.frame_id(self.res_frame)
        self.rx_ids = frozenset({self.cmd_id})
        self._new = _fd_message_factory(dbc.bitrate_switch(self.res_frame)) if fd else _new_message
        self.security = SeedKey(secret, self.cfg.seed_bytes, description.key_bytes, max_attempts, delay_s,
                                part_bytes=self.max_cto - 2)
        self._queue: deque[bytes] = deque(maxlen=4)  # a master waits for each response: 4 is plenty
        self.connected = False
        self.ecu_page = self.xcp_page = 0
        self._mta = 0
        self._next_cmd_cycle = 0
        self._block: deque[bytes] = deque()  # block-mode UPLOAD frames still to send
        self._job: Callable[[], bytes] | None = None  # a calibration job for begin_cycle; returns the response
        self._held: tuple[bytes, int, int] | None = None  # response, NVM writes before / after its job
        self._app: Any = None
        self._port: CalibrationPort | None = None
        self._boot: ControllerConfig | None = None
        self._parked: ControllerConfig | None = None  # the working page while the ECU runs on the reference
        self.image: MemoryImage | None = None
        self.daq: DaqProcessor | None = None
        self._cycle = 0
        self.commands = 0
        self.rejected = 0  # frames refused before any command: FD on a Classical bus, longer than MAX_CTO
        self.errors: dict[int, int] = {}

    # ------------------------------------------------------------------ attach
    def attach(self, app: Any, port: CalibrationPort) -> None:
        """Build the memory image of ``app`` (quarter-car or four-channel ECU) once its calibration is applied."""
        self._app, self._port = app, port
        self._boot = app.config
        period = float(app.config.period_s)
        self.image = MemoryImage(app, self.d, image_texts(self.d, app))
        self.events = [(name, max(1, round(t / period))) for name, t in EVENTS]
        self.daq = DaqProcessor(self.image, self.cfg, self.events, functools.partial(self._new, self.res_id, False, False),
                                self.max_dto)
        self.ticks_us = max(1, round(period * 1e6))

    @property
    def idle(self) -> bool:
        return not (self._queue or self._block or self._job or self._held or (self.daq and self.daq.running))

    def reference_config(self) -> ControllerConfig:
        """The reference (flash) page: the configuration at power-up with the NVM calibration block over it."""
        assert self._boot is not None and self._port is not None
        values: dict[str, Any] = dict(self._port.calibration.values)
        return dataclasses.replace(self._boot, **values)

    def working_config(self) -> ControllerConfig:
        return self._parked if self._parked is not None else self._app.config

    def on_reset(self) -> None:
        """ECU reset: RAM re-initialised from flash, so the working page is the reference page again."""
        if self._app is not None and self._port is not None:
            self._parked = None
            self.ecu_page = self.xcp_page = 0
            self._port.apply_working(self.reference_config())

    # ------------------------------------------------------------------ hooks from the ECU cycle
    def on_frame(self, msg: can.Message) -> None:
        if (msg.is_fd and not self.fd) or len(msg.data) > self.max_cto:
            self.rejected += 1  # an FD frame on a Classical CAN bus, or longer than MAX_CTO: no CTO of this bus
            return
        self._queue.append(bytes(msg.data))

    def begin_cycle(self) -> None:
        job = self._job
        if job is not None:
            self._job = None
            nvm = self._port.nvm if self._port is not None else None
            before = nvm.writes if nvm is not None else 0
            try:
                resp = job()
            except XcpError as exc:
                resp = bytes((p.PID_ERR, exc.code))
            self._held = (resp, before, nvm.writes if nvm is not None else 0)

    def end_cycle(self, app: Any, out: list[can.Message], lateness_ns: int = 0) -> None:
        cycle = self._cycle = app.cycle_count
        held = self._held
        if held is not None:
            nvm = self._port.nvm if self._port is not None else None
            if nvm is None or nvm.persisted >= held[2]:
                self._held = None
                failed = nvm is not None and nvm.failed_between(held[1], held[2])
                out.append(self._msg(bytes((p.PID_ERR, p.ERR_GENERIC)) if failed else held[0]))
        elif self._block:
            out.append(self._msg(self._block.popleft()))
        elif self._queue and self._job is None and cycle >= self._next_cmd_cycle:
            self._next_cmd_cycle = cycle + self.cfg.command_interval_cycles
            resp = self.handle(self._queue.popleft())
            if resp is not None:
                out.append(self._msg(resp))
        daq = self.daq
        if daq is not None and daq.running:
            daq.cycle_sampler(cycle, out)

    def _msg(self, payload: bytes) -> can.Message:
        n = fd_length(len(payload))  # the same on classic CAN (at most 8 bytes); padding 0x00 on CAN FD
        return self._new(self.res_id, False, False, n, bytearray(payload) + bytearray(n - len(payload)))

    # ------------------------------------------------------------------ one command
    def handle(self, cmd: bytes) -> bytes | None:
        """The response to one CTO (None: silence, or held until its job ran). Never raises."""
        if not cmd or (not self.connected and cmd[0] != p.CONNECT):
            return None
        self.commands += 1
        try:
            need = _MIN_LEN.get(cmd[0])
            if need is None:
                raise XcpError(p.ERR_CMD_UNKNOWN)
            if len(cmd) < need:
                raise XcpError(p.ERR_CMD_SYNTAX, f"{len(cmd)} bytes, command 0x{cmd[0]:02X} needs {need}")
            if (cmd[0] in _CAL_CMDS and self.security.locked & p.RES_CAL_PAG) or (
                    cmd[0] in _DAQ_CMDS and self.security.locked & p.RES_DAQ):
                raise XcpError(p.ERR_ACCESS_LOCKED, "GET_SEED / UNLOCK first")
            return self._dispatch(cmd)
        except XcpError as exc:
            self.errors[exc.code] = self.errors.get(exc.code, 0) + 1
            if exc.code == p.ERR_ACCESS_LOCKED and cmd[0] == p.UNLOCK:
                self._disconnect()  # a wrong key ends the session
            return bytes((p.PID_ERR, exc.code))
        except Exception:  # a bug must not take the ECU down: ERR_GENERIC
            self.errors[p.ERR_GENERIC] = self.errors.get(p.ERR_GENERIC, 0) + 1
            return bytes((p.PID_ERR, p.ERR_GENERIC))

    def _dispatch(self, c: bytes) -> bytes | None:
        code = c[0]
        ok = bytes((p.PID_RES,))
        if code == p.CONNECT:
            if not self.connected:
                self.connected = True
                self.security.relock()
            resource = p.RES_CAL_PAG | p.RES_DAQ
            comm_mode = 0x80 | 0x40  # OPTIONAL (GET_COMM_MODE_INFO), SLAVE_BLOCK_MODE; Intel, byte granularity
            return bytes((p.PID_RES, resource, comm_mode, self.max_cto)) + _U16.pack(self.max_dto) + bytes(
                (p.PROTOCOL_LAYER_VERSION, p.TRANSPORT_LAYER_VERSION))
        if code == p.DISCONNECT:
            self._disconnect()
            return ok
        if code == p.GET_STATUS:
            status = p.STATUS_DAQ_RUNNING if self.daq is not None and self.daq.running else 0
            return bytes((p.PID_RES, status, self.security.locked & PROTECTED, 0)) + _U16.pack(0)
        if code == p.SYNCH:
            return bytes((p.PID_ERR, p.ERR_CMD_SYNCH))
        if code == p.GET_COMM_MODE_INFO:  # no master block mode, no interleaving; driver version 1.0
            return bytes((p.PID_RES, 0, 0, 0, 0, 0, 0, 0x10))
        if code == p.GET_ID:
            key = {0: "ascii", 1: "a2l"}.get(c[1])
            address, length = self._image().texts[key] if key else (0, 0)
            if key:
                self._mta = address
            return bytes((p.PID_RES, 0, 0, 0)) + _U32.pack(length)
        if code == p.GET_SEED:
            return bytes((p.PID_RES,)) + self.security.get_seed(c[1], c[2], self.clock())
        if code == p.UNLOCK:
            status, _ = self.security.unlock(c[1], c[2:], self.clock())
            return bytes((p.PID_RES, status))
        if code == p.SET_MTA:
            self._check_ext(c[3])
            self._mta = _U32.unpack_from(c, 4)[0]
            return ok
        if code == p.UPLOAD:
            return self._upload(self._mta, c[1], block=True)
        if code == p.SHORT_UPLOAD:
            self._check_ext(c[3])
            return self._upload(_U32.unpack_from(c, 4)[0], c[1], block=False)
        if code == p.BUILD_CHECKSUM:
            size = _U32.unpack_from(c, 4)[0]
            if size == 0:
                raise XcpError(p.ERR_OUT_OF_RANGE, "BUILD_CHECKSUM of 0 bytes")
            self._refresh_pages()
            image = self._image()
            image.refresh_all()
            data = image.read(self._mta, size, self.xcp_page)
            self._mta += size
            return bytes((p.PID_RES, p.CHECKSUM_CRC_32, 0, 0)) + _U32.pack(zlib.crc32(data))
        if code == p.DOWNLOAD:
            n = c[1]
            if n > self.max_cto - 2:
                raise XcpError(p.ERR_OUT_OF_RANGE, f"DOWNLOAD of {n} bytes: at most {self.max_cto - 2} per CTO")
            if len(c) < 2 + n:
                raise XcpError(p.ERR_CMD_SYNTAX, f"DOWNLOAD of {n} bytes in a {len(c)}-byte CTO")
            return self._download(self._mta, bytes(c[2:2 + n]), advance=True)
        if code == p.SHORT_DOWNLOAD:
            n = c[1]
            self._check_ext(c[3])
            if n == 0 or len(c) < 8 + n:
                raise XcpError(p.ERR_OUT_OF_RANGE, f"SHORT_DOWNLOAD of {n} bytes: needs a {8 + n}-byte CTO, "
                                                   f"MAX_CTO is {self.max_cto}")
            return self._download(_U32.unpack_from(c, 4)[0], bytes(c[8:8 + n]), advance=False)
        if code in (p.SET_CAL_PAGE, p.GET_CAL_PAGE, p.COPY_CAL_PAGE):
            return self._pages(c)
        return self._daq_command(c)

    # ------------------------------------------------------------------ helpers
    def _image(self) -> MemoryImage:
        if self.image is None:
            raise XcpError(p.ERR_GENERIC, "slave not attached to an ECU")
        return self.image

    @staticmethod
    def _check_ext(ext: int) -> None:
        if ext != 0:
            raise XcpError(p.ERR_OUT_OF_RANGE, f"address extension {ext}: only 0")

    def _disconnect(self) -> None:
        self.connected = False
        self.security.relock()
        self._block.clear()
        self.xcp_page = 0
        if self.daq is not None:
            self.daq.free()

    def _refresh_pages(self) -> None:
        image = self._image()
        image.set_page(0, self.working_config())
        image.set_page(1, self.reference_config())

    def _upload(self, address: int, n: int, *, block: bool) -> bytes:
        step = self.max_cto - 1
        if n == 0 or (not block and n > step):
            raise XcpError(p.ERR_OUT_OF_RANGE, f"upload of {n} bytes")
        image = self._image()
        self._refresh_pages()
        for r in image.refreshers_for(((address, n),)):
            r()
        data = image.read(address, n, self.xcp_page)
        if block:
            self._mta = address + n
        first, rest = data[:step], data[step:]
        for i in range(0, len(rest), step):  # slave block mode: the rest in frames of their own
            self._block.append(bytes((p.PID_RES,)) + rest[i:i + step])
        return bytes((p.PID_RES,)) + first

    def _download(self, address: int, data: bytes, *, advance: bool) -> bytes | None:
        if self.xcp_page != 0:
            raise XcpError(p.ERR_WRITE_PROTECTED, "the reference page (1) is flash: SET_CAL_PAGE to page 0")
        image = self._image()
        self._refresh_pages()
        changes = image.decode_write(address, data)
        self._checked(self.working_config(), changes)  # refused now, before anything is queued
        if advance:
            self._mta = address + len(data)

        def job() -> bytes:  # between two cycles: checked again on what the ECU runs now (a UDS write may
            cfg = self._checked(self.working_config(), changes)  # have come in between)
            self._run_working(cfg)
            return bytes((p.PID_RES,))

        self._job = job
        return None

    def _checked(self, cfg: ControllerConfig, changes: dict[str, float]) -> ControllerConfig:
        try:
            for field, value in changes.items():
                cfg = check_value(cfg, self.d, field, value)
        except CalibrationRejected as exc:
            raise XcpError(p.ERR_OUT_OF_RANGE, str(exc)) from None
        return cfg

    def _run_working(self, cfg: ControllerConfig) -> None:
        assert self._port is not None
        if self.ecu_page == 0:
            self._port.apply_working(cfg)
        else:
            self._parked = cfg

    def _pages(self, c: bytes) -> bytes | None:
        code = c[0]
        if code == p.GET_CAL_PAGE:
            if c[1] not in (0x01, 0x02):
                raise XcpError(p.ERR_MODE_NOT_VALID, f"GET_CAL_PAGE mode 0x{c[1]:02X}")
            if c[2] != 0:
                raise XcpError(p.ERR_SEGMENT_NOT_VALID, f"segment {c[2]}: only 0")
            return bytes((p.PID_RES, 0, 0, self.ecu_page if c[1] == 0x01 else self.xcp_page))
        if code == p.SET_CAL_PAGE:
            mode, segment, page = c[1], c[2], c[3]
            if not mode & 0x03 or mode & ~0x83:
                raise XcpError(p.ERR_MODE_NOT_VALID, f"SET_CAL_PAGE mode 0x{mode:02X}")
            if segment != 0 and not mode & 0x80:
                raise XcpError(p.ERR_SEGMENT_NOT_VALID, f"segment {segment}: only 0")
            if page > 1:
                raise XcpError(p.ERR_PAGE_NOT_VALID, f"page {page}: 0 working, 1 reference")
            if mode & 0x02:
                self.xcp_page = page
            if not mode & 0x01 or page == self.ecu_page:
                return bytes((p.PID_RES,))

            def switch() -> bytes:  # the ECU runs on the other page from the next cycle on
                assert self._port is not None
                if page == 1:
                    self._parked = self._app.config
                    self.ecu_page = 1
                    self._port.apply_working(self.reference_config())
                else:
                    parked, self._parked = self._parked, None
                    self.ecu_page = 0
                    self._port.apply_working(parked if parked is not None else self.reference_config())
                return bytes((p.PID_RES,))

            self._job = switch
            return None
        src_seg, src, dst_seg, dst = c[1], c[2], c[3], c[4]
        if src_seg != 0 or dst_seg != 0:
            raise XcpError(p.ERR_SEGMENT_NOT_VALID, "only segment 0")
        if src > 1 or dst > 1:
            raise XcpError(p.ERR_PAGE_NOT_VALID, f"pages {src} -> {dst}: 0 working, 1 reference")
        if src == dst:
            return bytes((p.PID_RES,))
        self._job = self._persist if src == 0 else self._restore
        return None

    def _restore(self) -> bytes:
        """COPY_CAL_PAGE reference -> working: the working page gets the reference values back."""
        self._run_working(self.reference_config())
        return bytes((p.PID_RES,))

    def _persist(self) -> bytes:
        """COPY_CAL_PAGE working -> reference: each value that differs goes to NVM as a UDS write's does."""
        assert self._port is not None
        working, reference = self.working_config(), self.reference_config()
        for q in self._image().characteristics:
            value = float(getattr(working, q.name))
            if value != float(getattr(reference, q.name)):
                self._port.commit_calibration(q.name, value)
        if self.ecu_page == 1:  # the ECU runs on the reference page: on the new one from the next cycle on
            self._port.apply_working(self.reference_config())
        return bytes((p.PID_RES,))

    # ------------------------------------------------------------------ DAQ
    def _daq_command(self, c: bytes) -> bytes:
        daq = self.daq
        if daq is None:
            raise XcpError(p.ERR_GENERIC, "slave not attached to an ECU")
        code, ok = c[0], bytes((p.PID_RES,))
        if code == p.FREE_DAQ:
            daq.free()
            return ok
        if code == p.ALLOC_DAQ:
            daq.alloc_daq(_U16.unpack_from(c, 2)[0])
            return ok
        if code == p.ALLOC_ODT:
            daq.alloc_odt(_U16.unpack_from(c, 2)[0], c[4])
            return ok
        if code == p.ALLOC_ODT_ENTRY:
            daq.alloc_entries(_U16.unpack_from(c, 2)[0], c[4], c[5])
            return ok
        if code == p.SET_DAQ_PTR:
            daq.set_ptr(_U16.unpack_from(c, 2)[0], c[4], c[5])
            return ok
        if code == p.WRITE_DAQ:
            daq.write(c[1], c[2], c[3], _U32.unpack_from(c, 4)[0])
            return ok
        if code == p.SET_DAQ_LIST_MODE:
            daq.set_mode(c[1], _U16.unpack_from(c, 2)[0], _U16.unpack_from(c, 4)[0], c[6], c[7])
            return ok
        if code == p.GET_DAQ_LIST_MODE:
            mode, event, prescaler, priority = daq.get_mode(_U16.unpack_from(c, 2)[0])
            return bytes((p.PID_RES, mode, 0, 0)) + _U16.pack(event) + bytes((prescaler, priority))
        if code == p.START_STOP_DAQ_LIST:
            return bytes((p.PID_RES, daq.start_stop(c[1], _U16.unpack_from(c, 2)[0])))
        if code == p.START_STOP_SYNCH:
            daq.synch(c[1])
            return ok
        if code == p.GET_DAQ_CLOCK:  # legacy format: reserved, trigger info, payload format, timestamp
            return bytes((p.PID_RES, 0, 0, 0)) + _U32.pack(self._cycle & 0xFFFFFFFF)
        if code == p.GET_DAQ_PROCESSOR_INFO:  # dynamic, prescaler and timestamps; absolute ODT numbers, ext 0
            return bytes((p.PID_RES, 0x13)) + _U16.pack(self.cfg.max_daq_lists) + _U16.pack(len(self.events)) \
                + bytes((0, 0x30))
        if code == p.GET_DAQ_RESOLUTION_INFO:  # timestamps: 2 bytes, not fixed, unit 1 us x ticks = one cycle
            ts_mode = (p.TIMESTAMP_UNIT_1US << 4) | TIMESTAMP_BYTES
            return bytes((p.PID_RES, 1, daq.max_entry_size, 1, 0, ts_mode)) + _U16.pack(self.ticks_us)
        if code == p.GET_DAQ_EVENT_INFO:
            event = _U16.unpack_from(c, 2)[0]
            if event >= len(self.events):
                raise XcpError(p.ERR_OUT_OF_RANGE, f"event {event}: {len(self.events)} events")
            address, length = self._image().texts[f"event{event}"]
            self._mta = address
            cycle_ms = round(self.events[event][1] * self.ticks_us / 1000)
            # consistency per DAQ list, DAQ supported; unlimited lists; priority: the faster event higher
            return bytes((p.PID_RES, 0x44, 0xFF, length, cycle_ms, p.TIME_UNIT_1MS, len(self.events) - 1 - event))
        raise XcpError(p.ERR_CMD_UNKNOWN)
