"""XCP calibration against UDS calibration: a value written on the working page and copied to the reference page
leaves the ECU in the same state, with the same NVM block (on disk), as the same value written by UDS
WriteDataByIdentifier; both survive a restart of the ECU from that NVM. A UDS write while the slave is
connected shows on both XCP pages (it writes flash)."""

from __future__ import annotations

import dataclasses
import struct

from ecu.app import EcuApplication
from ecu.config import ControllerConfig
from ecu.diag.node import DiagNode
from ecu.diag.nvm import NvmStore
from ecu.xcp import protocol as p
from plant_hil.nodes.diag_tester import write_calibration
from tests.diag_util import DESC, SteppedEcu, make_client, write_secret
from tests.xcp_util import XcpStepper

WRITES = {"target_slip": 0.15, "gamma": 45.5, "torque_max_nm": 1800.0}


def drive(ecu: SteppedEcu) -> None:
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 25.0, 0.12, 800.0
    ecu.step(50)


def by_xcp(tmp_path, secret):
    ecu = SteppedEcu(tmp_path / "xcp_nvm", secret)
    drive(ecu)
    m = XcpStepper(ecu, secret)
    m.connect()
    m.unlock(p.RES_CAL_PAG)
    chars = {q.name: q for q in ecu.node.xcp.image.characteristics}
    for name, value in WRITES.items():
        q = chars[name]
        assert m.cmd(bytes((p.SET_MTA, 0, 0, 0)) + struct.pack("<I", q.address)) == b"\xff"
        raw = round((value - q.offset) / q.scale)
        assert m.cmd(bytes((p.DOWNLOAD, 2)) + struct.pack("<H", raw)) == b"\xff"
    assert ecu.node.nvm.read("calibration") is None
    assert m.cmd(bytes((p.COPY_CAL_PAGE, 0, 0, 0, 1))) == b"\xff"
    return ecu


def by_uds(tmp_path, secret):
    ecu = SteppedEcu(tmp_path / "uds_nvm", secret)
    drive(ecu)
    client = make_client(ecu, secret)
    for name, value in WRITES.items():
        assert write_calibration(client, DESC, DESC.calibration_dids()[name].name, value) == value
    return ecu


def test_xcp_page_copy_and_uds_write_give_the_same_state_and_nvm_block(tmp_path):
    secret = write_secret(tmp_path / "secret")
    x, u = by_xcp(tmp_path, secret), by_uds(tmp_path, secret)
    assert x.app.config == u.app.config
    assert {f: getattr(x.app.config, f) for f in WRITES} == WRITES
    assert x.node.nvm.read("calibration") == u.node.nvm.read("calibration") == {"values": WRITES}
    assert (tmp_path / "xcp_nvm" / "calibration.json").read_text() == (
        tmp_path / "uds_nvm" / "calibration.json").read_text()
    # a power cycle: both ECUs come up on the same calibration from their NVM
    configs = []
    for folder in ("xcp_nvm", "uds_nvm"):
        app = EcuApplication(ControllerConfig(), "acm")
        app.attach_diagnostics(DiagNode(nvm=NvmStore(tmp_path / folder), secret=secret))
        configs.append(app.config)
    assert configs[0] == configs[1] == dataclasses.replace(ControllerConfig(), **WRITES)


def test_a_uds_write_shows_on_both_xcp_pages(tmp_path):
    secret = write_secret(tmp_path / "secret")
    ecu = SteppedEcu(tmp_path / "nvm", secret)
    drive(ecu)
    m = XcpStepper(ecu, secret)
    m.connect()
    m.unlock(p.RES_CAL_PAG)
    q = next(c for c in ecu.node.xcp.image.characteristics if c.name == "target_slip")
    write_calibration(make_client(ecu, secret), DESC, "target_slip", 0.12)
    for page in (0, 1):
        assert m.cmd(bytes((p.SET_CAL_PAGE, 0x02, 0, page))) == b"\xff"
        assert struct.unpack("<H", m.short_upload(q.address, 2))[0] == 1200, page
