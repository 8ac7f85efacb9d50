"""The ECU report (ecu_report.json's "diagnostics") counts what the XCP slave refused as it counts its commands
and errors."""

from __future__ import annotations

import can

from ecu.comms import dbc
from ecu.xcp import protocol as p
from tests.diag_util import SteppedEcu, write_secret
from tests.xcp_util import XcpStepper


def test_the_report_counts_the_frames_the_slave_refused(tmp_path):
    secret = write_secret(tmp_path / "secret")
    rig = XcpStepper(SteppedEcu(tmp_path / "nvm", secret), secret)
    assert rig.ecu.node.report()["xcp"]["rejected"] == 0
    for n in (2, 12, 64):  # FD frames on a Classical CAN bus: no CTO of this bus
        rig.ecu.app.on_frame(can.Message(arbitration_id=dbc.frame_id("XcpCmd"), data=bytes((p.CONNECT, 0)) + bytes(
            n - 2), is_extended_id=False, is_fd=True, bitrate_switch=True))
    rig.ecu.step(5)
    xcp = rig.ecu.node.report()["xcp"]
    assert xcp["rejected"] == 3 and xcp["commands"] == 0
    rig.connect()
    xcp = rig.ecu.node.report()["xcp"]
    assert xcp["rejected"] == 3 and xcp["commands"] == 1
