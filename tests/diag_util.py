"""In-process diagnostics rig for tests: the ECU application + its DiagNode on simulated time, and a udsoncan
client whose connection steps the ECU cycle by cycle through real ISO-TP on both sides (can-isotp's thread-less
layer on the tester side too), so a test is deterministic and fast. The cross-process tests use the bus."""

from __future__ import annotations

import os
from collections import deque
from pathlib import Path

import can
import isotp
from udsoncan.client import Client
from udsoncan.connections import BaseConnection

from ecu.app import EcuApplication
from ecu.comms import codec, dbc
from ecu.config import ControllerConfig
from ecu.diag.config import DiagConfig
from ecu.diag.description import load_description
from ecu.diag.node import DiagNode
from ecu.diag.nvm import NvmStore
from plant_hil.nodes.diag_tester import client_config, isotp_params

DESC = load_description()
WHEEL_RADIUS_M = 0.344


def write_secret(path: Path) -> bytes:
    secret = os.urandom(32)
    path.write_text(secret.hex() + "\n")
    path.chmod(0o600)
    return secret


class SimClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class SteppedEcu:
    """EcuApplication + DiagNode; ``step()`` = one 1 ms ECU cycle with an optional WheelSpeed sample."""

    def __init__(self, nvm_dir: Path | None, secret: bytes, *, diag: DiagConfig | None = None,
                 config: ControllerConfig | None = None, kind: str = "acm", can_fd: bool = False):
        self.clock = SimClock()
        self.app = EcuApplication(config or ControllerConfig(), kind)
        self.node = DiagNode(nvm=NvmStore(nvm_dir), secret=secret, config=diag or DiagConfig(), clock=self.clock,
                             can_fd=can_fd)
        self.app.attach_diagnostics(self.node)
        self.counter = 0
        self.speed_mps = 0.0
        self.slip = 0.0
        self.demand_nm = 0.0
        self.sensor = True  # False: no WheelSpeed frames (dropout)
        self.corrupt_crc = False
        self.to_tester: deque = deque()
        self.frames: list = []  # every non-diag frame the ECU sent in the last step
        self.torques: list[float] = []  # BrakeCmd torque of every cycle
        self.diag_ids = {self.node.link.resp_id}

    def wheel_frame(self) -> can.Message:
        omega = self.speed_mps * (1.0 - self.slip) / WHEEL_RADIUS_M
        msg = codec.encode_wheel_speed(omega, self.speed_mps, self.demand_nm, True, self.counter)
        self.counter = (self.counter + 1) & 0x0F
        if self.corrupt_crc:
            data = bytearray(msg.data)
            data[0] ^= 0xFF
            msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)
        return msg

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            if self.sensor:
                self.app.on_frame(self.wheel_frame())
            out = self.app.cycle()
            self.frames = []
            for m in out:
                (self.to_tester.append(m) if m.arbitration_id in self.diag_ids else self.frames.append(m))
            self.torques.append(codec.decode_brake_cmd(out[0]).brake_torque_cmd_nm)
            self.clock.t += self.app.config.period_s

    def brake_cmd(self):
        for m in self.frames:
            if m.arbitration_id == dbc.frame_id("BrakeCmd"):
                return codec.decode_brake_cmd(m)
        return None


class SteppedConnection(BaseConnection):
    """udsoncan connection whose waits run ECU cycles (simulated time) until the answer arrives."""

    def __init__(self, ecu: SteppedEcu, max_cycles: int = 20000):
        super().__init__("stepped")
        self.ecu = ecu
        self.max_cycles = max_cycles
        self._open = False
        self.frames_to_ecu = 0
        self.frames_from_ecu: list[can.Message] = []
        link = ecu.node.link  # the ECU's physical link: its frames (FD ones with [can] fd) and format
        self.tl = isotp.TransportLayerLogic(
            rxfn=self._rx, txfn=self._tx,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=link.req_id, rxid=link.resp_id),
            params=isotp_params(DESC, link.fd))

    def _rx(self, timeout):
        q = self.ecu.to_tester
        if not q:
            return None
        m = q.popleft()
        self.frames_from_ecu.append(m)
        return isotp.CanMessage(arbitration_id=m.arbitration_id, data=bytes(m.data), dlc=m.dlc, is_fd=m.is_fd,
                                bitrate_switch=m.bitrate_switch)

    def _tx(self, m):
        self.frames_to_ecu += 1
        self.ecu.app.on_frame(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False,
                                          is_fd=m.is_fd, bitrate_switch=m.bitrate_switch))

    def open(self):
        self._open = True
        return self

    def close(self):
        self._open = False

    def is_open(self):
        return self._open

    def empty_rxqueue(self):
        while self.tl.recv() is not None:
            pass

    def specific_send(self, payload, timeout=None):
        self.tl.send(payload)
        for _ in range(self.max_cycles):
            self.tl.process()
            if not self.tl.transmitting():
                return
            self.ecu.step()

    def specific_wait_frame(self, timeout=None):
        for _ in range(self.max_cycles):
            self.tl.process()
            got = self.tl.recv()
            if got is not None:
                return bytes(got)
            self.ecu.step()
        from udsoncan.exceptions import TimeoutException

        raise TimeoutException("no response within max_cycles ECU cycles")


def make_client(ecu: SteppedEcu, secret: bytes | None) -> Client:
    conn = SteppedConnection(ecu)
    client = Client(conn, config=client_config(DESC, secret=secret, p2_timeout_s=30, p2_star_timeout_s=30))
    client.open()
    return client
