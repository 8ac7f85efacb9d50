"""In-process XCP rig for tests: the stepped ECU of tests/diag_util.py with its XCP slave, and a master that
sends one CTO and runs ECU cycles until the answer arrives (simulated time, deterministic). On an ECU with
``can_fd`` it is the CAN FD master: XcpCmdFd / XcpResFd, FD frames, seed and key in parts of MAX_CTO - 2."""

from __future__ import annotations

import struct

import can

from ecu.comms import dbc
from ecu.diag.security import compute_key
from ecu.xcp import protocol as p
from tests.diag_util import SteppedEcu

CMD_ID, RES_ID = dbc.frame_id("XcpCmd"), dbc.frame_id("XcpRes")


class XcpStepper:
    """``cmd(data)`` -> the response packet (bytes) or None (no answer within ``max_cycles``)."""

    def __init__(self, ecu: SteppedEcu, secret: bytes, max_cycles: int = 50):
        self.ecu = ecu
        slave = ecu.node.xcp
        self.fd = slave is not None and slave.fd
        self.cmd_id = dbc.frame_id("XcpCmdFd") if self.fd else CMD_ID
        self.res_id = dbc.frame_id("XcpResFd") if self.fd else RES_ID
        self.part = 62 if self.fd else 6  # seed / key bytes per CTO: MAX_CTO - 2
        self.frames: list[can.Message] = []  # every XCP frame the slave sent
        self.secret = secret
        self.max_cycles = max_cycles
        self.dtos: list[tuple[int, bytes]] = []  # (ECU cycle, packet) of every DAQ packet seen
        self.responses: list[bytes] = []

    def _collect(self) -> list[bytes]:
        got = []
        for m in self.ecu.frames:
            if m.arbitration_id == self.res_id:
                data = bytes(m.data)
                assert len(data) == m.dlc <= (64 if self.fd else 8)
                assert m.is_fd == m.bitrate_switch == self.fd
                self.frames.append(m)
                if data[0] >= p.PID_EV:
                    got.append(data)
                else:
                    self.dtos.append((self.ecu.app.cycle_count - 1, data))
        return got

    def send(self, data: bytes) -> None:
        self.ecu.app.on_frame(can.Message(arbitration_id=self.cmd_id, data=data, is_extended_id=False,
                                          is_fd=self.fd, bitrate_switch=self.fd))

    def cmd(self, data: bytes, *, frames: int = 1) -> bytes | None:
        """Send one CTO; the response (block mode: ``frames`` response packets joined after their PIDs)."""
        self.send(data)
        got: list[bytes] = []
        for _ in range(self.max_cycles):
            self.ecu.step()
            got += self._collect()
            if len(got) >= frames:
                break
        self.responses += got
        if not got:
            return None
        return got[0] + b"".join(g[1:] for g in got[1:])

    def run(self, cycles: int) -> None:
        for _ in range(cycles):
            self.ecu.step()
            self.responses += self._collect()

    # ------------------------------------------------------------------ sessions
    def connect(self) -> bytes:
        r = self.cmd(bytes((p.CONNECT, 0)))
        assert r is not None and r[0] == p.PID_RES, r
        return r

    def unlock(self, resource: int) -> int:
        """GET_SEED (both parts) + UNLOCK (in parts); the protection status after it."""
        r = self.cmd(bytes((p.GET_SEED, 0, resource)))
        assert r is not None and r[0] == p.PID_RES, r
        total, seed = r[1], r[2:2 + min(r[1], self.part)]
        while len(seed) < total:
            r = self.cmd(bytes((p.GET_SEED, 1, resource)))
            assert r is not None and r[0] == p.PID_RES, r
            seed += r[2:2 + min(r[1], self.part)]
        key = compute_key(self.secret, resource, seed, 16)
        left = len(key)
        status = -1
        while key:
            r = self.cmd(bytes((p.UNLOCK, left)) + key[:self.part])
            assert r is not None and r[0] == p.PID_RES, r
            status = r[1]
            left -= len(key[:self.part])
            key = key[self.part:]
        return status

    def short_upload(self, address: int, n: int) -> bytes:
        r = self.cmd(bytes((p.SHORT_UPLOAD, n, 0, 0)) + struct.pack("<I", address))
        assert r is not None and r[0] == p.PID_RES, r
        return r[1:1 + n]
