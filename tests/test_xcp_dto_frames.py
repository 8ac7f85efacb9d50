"""DTO frames reused per ODT (what the ECU process runs, ``DaqProcessor.reuse_frames``) reach a receiver as frames
of their own cycle: a receiver on a unixdgram bus that keeps every frame across cycles holds each DTO's bytes as
they were when sent. The slave's default, a fresh frame per DTO, lets a caller keep the frames of ``cycle()``."""

from __future__ import annotations

import random
import struct
import time

from ecu.build4w import four_wheel_ecu
from ecu.comms import dbc
from ecu.comms.bus import open_bus, shutdown_quietly
from ecu.diag.config import DiagConfig
from ecu.diag.description import load_description
from ecu.diag.node import DiagNode
from ecu.diag.nvm import NvmStore
from ecu.xcp.memory import MemoryImage
from plant_hil.testing.xcp_daq import program_daq
from plant_hil.vehicle.scenario import resolve_scenario_path

CYCLES = 40


def _ecu(tmp_path):
    app = four_wheel_ecu(resolve_scenario_path("paper_4w"), "acm")
    app.attach_diagnostics(DiagNode(nvm=NvmStore(tmp_path / "nvm"), secret=b"t" * 16, config=DiagConfig(),
                                    clock=time.monotonic))
    return app


def _start(app, reuse: bool) -> None:
    """The acceptance DAQ: reference speed and mu-hat FL on the 1 ms event, slip and pressure command of the four
    wheels on the 10 ms event (3 ODTs), timestamps on."""
    q = {m.name: m for m in MemoryImage(app, load_description(), {}).measurements}
    wheels = ("fl", "fr", "rl", "rr")
    slow = [q[f"slip_{w}"] for w in wheels] + [q[f"pressure_cmd_{w}_bar"] for w in wheels]
    odts = [[[q["reference_speed_mps"], q["mu_hat_fl"]]], [slow[:2], slow[2:5], slow[5:]]]
    daq = app.diag.xcp.daq
    daq.reuse_frames = reuse
    program_daq(daq, odts)


def _vary(app, rng: random.Random) -> None:
    a = app.abs4
    for seq in (a.slip, a.mu_hat, app.pressure_cmd_bar):
        for i in range(4):
            seq[i] = rng.uniform(0.0, 1.0)


def test_reused_dto_frames_kept_by_a_receiver_across_cycles(tmp_path):
    app = _ecu(tmp_path)
    _start(app, reuse=True)
    spec = f"unixdgram:{tmp_path / 'bus'}"
    res_id = dbc.frame_id("XcpRes")
    rx = open_bus(spec, can_filters=dbc.can_filters("XcpRes"))
    tx = open_bus(spec)
    sent: list[bytes] = []
    kept = []
    rng = random.Random(1)
    frames = set()

    def send(msg):
        if msg.arbitration_id == res_id:
            sent.append(bytes(msg.data))  # what the frame holds when it is sent
            frames.add(id(msg))
        tx.send(msg)

    try:
        for _ in range(CYCLES):
            _vary(app, rng)
            app.run_cycle(send)
            for _ in range(100):  # bounded: this cycle's frames are 1 or 4
                m = rx.recv(0.2 if len(kept) < len(sent) else 0.0)
                if m is None:
                    break
                kept.append(m)
    finally:
        shutdown_quietly(tx)
        shutdown_quietly(rx)
    assert len(frames) == 4  # one frame per ODT, refilled at each event
    assert len(sent) == CYCLES + 3 * (CYCLES // 10) == len(kept)
    assert [bytes(m.data) for m in kept] == sent  # each kept frame holds its own cycle's bytes
    stamps = [struct.unpack_from("<H", d, 1)[0] for d in sent if d[0] == 0]
    assert stamps == list(range(CYCLES))  # the 1 ms list's timestamps: one DTO per cycle, in order
    assert len({d for d in sent if d[0] == 0}) == CYCLES


def test_the_default_gives_a_fresh_frame_per_dto(tmp_path):
    """The slave as built (no owner said its consumers copy): the frames of ``cycle()`` kept across cycles stay
    those of their cycle."""
    app = _ecu(tmp_path)
    assert app.diag.xcp.daq.reuse_frames is False
    _start(app, reuse=False)
    res_id = dbc.frame_id("XcpRes")
    kept = [m for _ in range(CYCLES) for m in app.cycle() if m.arbitration_id == res_id]
    stamps = [struct.unpack_from("<H", m.data, 1)[0] for m in kept if m.data[0] == 0]
    assert stamps == list(range(CYCLES))
    assert len({id(m) for m in kept}) == len(kept) == CYCLES + 3 * (CYCLES // 10)
