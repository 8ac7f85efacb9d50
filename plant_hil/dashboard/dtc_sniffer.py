"""The dashboard's DTC panel source: DTC lists read off the bus, passively.

The dashboard is no tester (two testers on one physical address would answer each other's flow control): it
listens to the ECU's diagnostic responses (DiagResp; DiagRespFd on a CAN FD bus) with can-isotp in listen mode (no flow control of its own)
and, whenever a tester reads DTCs by status mask (ReadDTCInformation 0x02: ``abs-hil diag dtc``, or
``python -m plant_hil.nodes.diag_poller --dtc-every-s 1``), turns the response into one line of text for the panel.
"""

from __future__ import annotations

import isotp

from ecu.comms import dbc
from ecu.comms.can_fd import on_bus
from ecu.diag.description import Description, load_description
from ecu.diag.transport import fd_params

_BITS = ("TF", "TFTOC", "pending", "confirmed", "TNCSLC", "TFSLC", "TNCTOC", "WIR")


def status_text(status: int) -> str:
    return "|".join(n for i, n in enumerate(_BITS) if status >> i & 1) or "-"


class _Link:
    """One response frame's ISO-TP reassembly, in listen mode (no flow control of its own)."""

    def __init__(self, resp_id: int, req_id: int, fd_frame: str | None):
        self.resp_id = resp_id
        self.fd = fd_frame is not None
        self.frames: list = []
        params: dict = {"listen_mode": True, "max_frame_size": 4095}
        if fd_frame is not None:
            params.update(fd_params(fd_frame))
        self.tl = isotp.TransportLayerLogic(
            rxfn=lambda timeout: self.frames.pop(0) if self.frames else None, txfn=lambda m: None,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=resp_id, txid=req_id), params=params)


class DtcSniffer:
    """Reads the ECU's physical responses on a Classical bus (DiagResp) and, where the DBC has it, on a CAN FD
    bus (DiagRespFd, ``ecu.comms.can_fd``): whichever the ECU answers on."""

    def __init__(self, description: Description | None = None):
        self.d = description or load_description()
        req, resp = self.d.physical_request, self.d.physical_response
        self.resp_id = dbc.frame_id(resp)
        self._links = {self.resp_id: _Link(self.resp_id, dbc.frame_id(req), None)}
        fd_resp = on_bus(resp, True)
        if fd_resp != resp:
            fid = dbc.frame_id(fd_resp)
            self._links[fid] = _Link(fid, dbc.frame_id(on_bus(req, True)), fd_resp)
        self.lists_seen = 0

    @property
    def resp_ids(self) -> tuple[int, ...]:
        """The response frames' IDs this sniffer reads (Classical first)."""
        return tuple(self._links)

    def feed(self, data: bytes, dlc: int, arbitration_id: int | None = None) -> str | None:
        """One response frame's data (``arbitration_id``: which response frame; default DiagResp); the panel text
        when it completes a DTC-by-status-mask response."""
        link = self._links[self.resp_id if arbitration_id is None else arbitration_id]
        link.frames.append(isotp.CanMessage(arbitration_id=link.resp_id, data=bytes(data), dlc=dlc, is_fd=link.fd))
        link.tl.process()
        payload = link.tl.recv()
        if payload is None or len(payload) < 3 or payload[0] != 0x59 or payload[1] != 0x02:
            return None
        self.lists_seen += 1
        rows = []
        for i in range(3, len(payload) - 3, 4):
            number = int.from_bytes(payload[i:i + 3], "big")
            dtc = self.d.dtcs.get(number)
            rows.append(f"0x{number:06X} {dtc.name if dtc else '?'} [{status_text(payload[i + 3])}]")
        return "; ".join(rows) if rows else f"no DTC (mask 0x{payload[2]:02X} availability)"
