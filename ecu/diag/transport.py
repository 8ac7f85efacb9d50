"""ISO-TP (ISO 15765-2) on the ECU side: can-isotp's thread-less core, driven from the ECU cycle.

``isotp.TransportLayerLogic`` with our own rx/tx functions: ``on_frame`` queues a received CAN frame (bounded
deque), ``process`` (once per ECU cycle) feeds the queued frames to the state machine, and transmitted frames
are appended to the cycle's output list, which the runtime sends with the control frames. Nothing here blocks
or starts a thread: can-isotp's threaded ``TransportLayer`` / ``CanStack`` are for the tester.

Work per cycle is bounded: at most ``max_rx_frames`` frames in (the deque drops the oldest beyond that), and
at most about one consecutive frame out per ``isotp_tx_stmin_s`` (the ECU's own STmin, overriding the tester's
flow control), so a long response is spread over cycles instead of bursting 585 frames in one.

Physical requests (DiagReqPhys) are answered on DiagResp; functional requests (DiagReqFunc) are single frames
only (ISO 15765-2), received by a second, receive-only layer, and answered on DiagResp too.

On a CAN FD bus (``fd``) the physical link is DiagReqPhysFd / DiagRespFd (``ecu.comms.can_fd.on_bus``): can-isotp
in its CAN FD mode, frames of up to 64 bytes (TX_DL 64) with bit rate switching as the DBC says, padded to a CAN FD
length of at least 8 bytes. Functional requests stay single Classical frames.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import can
import isotp

from ecu.comms import dbc
from ecu.comms.can_fd import on_bus
from ecu.diag.description import Description

_RX_IDLE = isotp.TransportLayerLogic.RxState.IDLE
_TX_IDLE = isotp.TransportLayerLogic.TxState.IDLE


def _to_isotp(msg: can.Message) -> isotp.CanMessage:
    return isotp.CanMessage(arbitration_id=msg.arbitration_id, data=bytes(msg.data), dlc=msg.dlc,
                            extended_id=msg.is_extended_id, is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch)


def fd_params(response_frame: str) -> dict[str, object]:
    """can-isotp's parameters of an ISO-TP link on CAN FD whose frames are DBC frame ``response_frame`` (its
    length is the link's TX_DL, its ``CANFD_BRS`` the bit rate switch)."""
    return {"can_fd": True, "tx_data_length": dbc.message(response_frame).length,
            "bitrate_switch": dbc.bitrate_switch(response_frame)}


class EcuIsoTpLink:
    def __init__(self, description: Description, *, tx_stmin_s: float = 0.0008, max_rx_frames: int = 32,
                 fd: bool = False):
        #: the physical link's frames on this bus (their FD frames on a CAN FD bus)
        self.request_frame = on_bus(description.physical_request, fd)
        self.response_frame = on_bus(description.physical_response, fd)
        self.fd = fd
        self.req_id = dbc.frame_id(self.request_frame)
        self.resp_id = dbc.frame_id(self.response_frame)
        self.func_id = dbc.frame_id(description.functional_request)
        self.rx_ids = frozenset((self.req_id, self.func_id))
        self._rx_phys: deque[isotp.CanMessage] = deque(maxlen=max_rx_frames)
        self._rx_func: deque[isotp.CanMessage] = deque(maxlen=max_rx_frames)
        self._out: list[can.Message] | None = None
        self.errors = 0
        self.dropped_tx = 0
        params = {"tx_padding": description.padding, "tx_data_min_length": 8, "blocksize": 0, "stmin": 1,
                  "override_receiver_stmin": tx_stmin_s, "rx_flowcontrol_timeout": 1000,
                  "rx_consecutive_frame_timeout": 1000, "max_frame_size": 4095, "blocking_send": False}
        mode = isotp.AddressingMode.Normal_11bits
        self.phys = isotp.TransportLayerLogic(
            rxfn=self._rx_phys_fn, txfn=self._tx_fn, error_handler=self._on_error,
            params={**params, **fd_params(self.response_frame)} if fd else params,
            address=isotp.Address(mode, rxid=self.req_id, txid=self.resp_id))
        self.func = isotp.TransportLayerLogic(
            rxfn=self._rx_func_fn, txfn=self._drop_fn, error_handler=self._on_error, params=params,
            address=isotp.Address(mode, rxid=self.func_id, txid=self.resp_id))

    # can-isotp calls these from process(), in this thread
    def _rx_phys_fn(self, timeout: float) -> isotp.CanMessage | None:
        return self._rx_phys.popleft() if self._rx_phys else None

    def _rx_func_fn(self, timeout: float) -> isotp.CanMessage | None:
        return self._rx_func.popleft() if self._rx_func else None

    def _tx_fn(self, m: isotp.CanMessage) -> None:
        out = self._out
        if out is None:
            self.dropped_tx += 1
            return
        out.append(can.Message(arbitration_id=m.arbitration_id, data=m.data, dlc=len(m.data),
                               is_extended_id=False, is_fd=m.is_fd, bitrate_switch=m.bitrate_switch))

    def _drop_fn(self, m: isotp.CanMessage) -> None:
        # A functional "first frame" asks for flow control: functional requests are single frames only.
        self.dropped_tx += 1

    def _on_error(self, exc: Exception) -> None:
        self.errors += 1

    # ------------------------------------------------------------------ ECU side
    def on_frame(self, msg: can.Message) -> None:
        """A received frame with one of ``rx_ids`` (the caller routed it here)."""
        try:
            if msg.is_remote_frame or msg.is_error_frame or msg.is_extended_id:
                return
            frame = _to_isotp(msg)
        except Exception:  # not a CAN frame we can read: never raise into the ECU cycle
            self.errors += 1
            return
        (self._rx_phys if msg.arbitration_id == self.req_id else self._rx_func).append(frame)

    def service(self, out: list[can.Message], handler: Callable[[bytes, bool], bytes | None]) -> int:
        """One ECU cycle of the link: receive, at most one request through ``handler(payload, functional)``
        (returns the response bytes or None), transmit what is due into ``out``. Returns requests handled."""
        phys = self.phys
        # tx_queue is a queue.Queue: its deque read directly (what empty() reads, without taking the lock)
        if not self._rx_phys and not self._rx_func and phys.rx_state is _RX_IDLE and phys.tx_state is _TX_IDLE \
                and not phys.tx_queue.queue:
            return 0  # nothing in flight: no ISO-TP work this cycle (the common case)
        self._out = out
        try:
            self.phys.process()
            if self._rx_func:  # functional requests are single frames: no timers to run otherwise
                self.func.process(do_tx=False)
            req, functional = self.phys.recv(), False
            if req is None:
                req, functional = self.func.recv(), True
            if req is None:
                return 0
            resp = handler(bytes(req), functional)
            if resp:
                self.send(resp)
                self.phys.process(do_rx=False)
            return 1
        finally:
            self._out = None

    def send(self, payload: bytes) -> None:
        """Queue a response (sent by the next ``service``/``flush``)."""
        self.phys.send(payload)

    def flush(self, out: list[can.Message]) -> None:
        """Transmit what is due into ``out`` without receiving."""
        self._out = out
        try:
            self.phys.process(do_rx=False)
        finally:
            self._out = None

    @property
    def idle(self) -> bool:
        return not self._rx_phys and not self._rx_func and not self.phys.transmitting() and \
            not self.phys.is_rx_active()
