"""Fuzz: 10^5 random and truncated XCP command frames into the slave of a running ECU. Every answer is a positive
response or one of the standard's error codes the slave lists, or silence while not connected (and to a frame
without a byte) (a DOWNLOAD or
page job answers at the next cycle boundary); the ECU keeps its cycle (its BrakeCmd every cycle); afterwards
the link answers CONNECT and GET_STATUS."""

from __future__ import annotations

import os
import random
import struct

from ecu.comms import dbc
from ecu.xcp import protocol as p
from ecu.xcp.memory import CAL_BASE, ID_BASE, MEAS_BASE
from tests.diag_util import SteppedEcu

N_FRAMES = 100_000
CODES = [v for k, v in vars(p).items() if k.isupper() and isinstance(v, int) and 0xC0 <= v <= 0xFF
         and not k.startswith(("PID_", "ERR_", "RES_", "MODE_", "STATUS_", "MAX_"))]


def frame(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.1:  # anything at all
        return bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 9)))
    code = rng.choice(CODES)
    body = bytearray(rng.getrandbits(8) for _ in range(7))
    if rng.random() < 0.5:  # plausible parameters: small counts, addresses in the image
        for i in range(1, 4):
            body[i - 1] = rng.choice((0, 1, 2, 3, 0x10, 0xFF, rng.getrandbits(8)))
        struct.pack_into("<I", body, 3, rng.choice((CAL_BASE, MEAS_BASE, ID_BASE)) + rng.randrange(-4, 64))
    data = bytes((code,)) + bytes(body)
    return data[:rng.randrange(1, 9)] if rng.random() < 0.5 else data  # truncated half of the time


def test_random_and_truncated_commands(tmp_path):
    rng = random.Random(26)
    ecu = SteppedEcu(None, os.urandom(32))
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 25.0, 0.12, 800.0
    ecu.step(10)
    slave = ecu.node.xcp
    brake_id = dbc.frame_id("BrakeCmd")
    answers = {"positive": 0, "error": 0, "silent": 0, "held": 0}
    errors: set[int] = set()
    for i in range(N_FRAMES):
        cmd = frame(rng)
        connected = slave.connected
        resp = slave.handle(cmd)
        if resp is None and slave._job is not None:  # answered at the next cycle boundary
            slave.begin_cycle()
            resp, slave._held = slave._held[0], None
            answers["held"] += 1
        if resp is None:
            # not connected (and no CONNECT), or an empty frame: no packet identifier, no command
            assert not cmd or (not connected and cmd[0] != p.CONNECT), cmd.hex()
            answers["silent"] += 1
            continue
        assert 1 <= len(resp) <= 8, cmd.hex()
        if resp[0] == p.PID_ERR:
            assert len(resp) == 2 and resp[1] in p.ERROR_CODES, (cmd.hex(), resp.hex())
            errors.add(resp[1])
            answers["error"] += 1
        else:
            assert resp[0] == p.PID_RES, (cmd.hex(), resp.hex())
            answers["positive"] += 1
        slave._block.clear()  # block-upload frames go out in the cycles; here only the first one matters
        if i % 500 == 0:  # the ECU cycles on, with whatever DAQ the fuzz started
            ecu.step()
            assert ecu.frames[0].arbitration_id == brake_id
    assert answers["positive"] > 1000 and answers["error"] > 10000 and answers["silent"] > 1000, answers
    assert {p.ERR_CMD_UNKNOWN, p.ERR_CMD_SYNTAX, p.ERR_OUT_OF_RANGE, p.ERR_ACCESS_LOCKED} <= errors, errors
    # the link answers afterwards
    assert slave.handle(bytes((p.CONNECT, 0)))[0] == p.PID_RES
    status = slave.handle(bytes((p.GET_STATUS,)))
    assert status[0] == p.PID_RES and len(status) == 6
    ecu.step(20)
    assert all(c > 0 for c in (ecu.app.cycle_count, ecu.app.samples))
