"""pyxcp as the master on a real SocketCAN vcan0 (python-can's socketcan interface on both sides): the quarter-car
ECU process's XCP slave on Classical CAN (CONNECT, GET_ID, SHORT_UPLOAD, seed and key, a working-page write read
back, DAQ on the 10 ms event), and the four-channel ECU's on CAN FD (``[can] fd = true``, vcan0 at MTU 72:
CONNECT in FD frames with MAX_CTO = MAX_DTO = 64, GET_ID, a Classical master unanswered).

Skipped without vcan0; run in the qemu guest, as CI does:

    python tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan -q tests/test_vcan_xcp.py

Functional only (the TCG guest is 20-50x slower than the host): no timing and no loss count is asserted, only
that DAQ samples arrive in order; every wait is bounded.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

import pytest

pytest.importorskip("pyxcp")

from diag_bus_util import EcuProcess, wait_until  # noqa: E402
from xcp_master import Keep, daq_list, lost_and_late, master  # noqa: E402

from ecu.app import EcuApplication  # noqa: E402
from ecu.comms.can_fd import CANFD_MTU  # noqa: E402
from ecu.config import ControllerConfig  # noqa: E402
from ecu.diag.description import load_description  # noqa: E402
from ecu.diag.security import load_secret  # noqa: E402
from ecu.xcp.memory import MemoryImage  # noqa: E402

CHANNEL = "vcan0"
NET = Path(f"/sys/class/net/{CHANNEL}")
SKIP_REASON = f"no {CHANNEL} on this kernel; run: python tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan"
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not NET.exists(), reason=SKIP_REASON)]

SPEC = f"socketcan:{CHANNEL}"
DESC = load_description()
START_TIMEOUT_S = 300.0  # an ECU process in the guest takes seconds to import python-can and numpy
DAQ_S = 5.0


def quantities(app) -> dict:
    img = MemoryImage(app, DESC, {})
    return {q.name: q for q in img.measurements + img.characteristics}


def test_pyxcp_session_daq_and_a_working_page_write_on_vcan0(tmp_path):
    q = quantities(EcuApplication(ControllerConfig(), "acm"))
    ecu = EcuProcess(SPEC, tmp_path, tmp_path / "secret")
    ecu.start(timeout_s=START_TIMEOUT_S)
    try:
        slow = [q["cycle_count"], q["target_slip"]]
        daq = Keep([daq_list("slow", 1, slow)])
        with master(SPEC, load_secret(tmp_path / "secret"), policy=daq) as x:
            res = x.connect()
            assert (res.maxCto, res.maxDto) == (8, 8) and res.resource.daq and res.resource.calpag
            assert x.identifier(1) == "abs_ecu"
            address = q["cycle_count"].address
            first = struct.unpack("<I", x.shortUpload(4, address))[0]
            assert wait_until(lambda: struct.unpack("<I", x.shortUpload(4, address))[0] > first, 60.0, 0.2)
            x.cond_unlock()
            assert not x.getStatus().resourceProtectionStatus.calpag
            x.setMta(q["target_slip"].address)
            x.download(struct.pack("<H", 1500))  # 0.15 on the working page
            assert struct.unpack("<H", x.shortUpload(2, q["target_slip"].address))[0] == 1500
            daq.setup()
            daq.start()
            time.sleep(DAQ_S)
            daq.stop()
            x.disconnect()
        rows = daq.rows[0]
        assert len(rows) >= 3, rows
        assert lost_and_late(rows, 10_000_000)[1] == 0  # in order
        counts = [v[0] for _, v in rows]
        assert counts == sorted(counts) and counts[-1] > counts[0] and all(v[1] == 1500 for _, v in rows)
    finally:
        assert ecu.stop() == 0


def test_xcp_on_can_fd_on_vcan0(tmp_path):
    """The FD slave on a real FD link, at the protocol level (python-can's socketcan interface with fd=True as the
    master: pyxcp's own FD master on socketcan crashed in the guest, in its DAQ policy's native feed, before
    CONNECT answered): CONNECT answers MAX_CTO = MAX_DTO = 64 in an FD frame on XcpResFd, GET_ID names the
    four-channel A2L, and a Classical CONNECT on XcpCmd gets no answer."""
    import can

    from ecu.comms import dbc
    from ecu.comms.bus import open_bus, shutdown_quietly

    if int((NET / "mtu").read_text()) < CANFD_MTU:
        pytest.skip(f"{CHANNEL} is Classical CAN (MTU < {CANFD_MTU}); tools/vcan_vm.py makes its links FD-capable")
    ecu = EcuProcess(SPEC, tmp_path, tmp_path / "secret", "[can]\nfd = true\n",
                     extra_args=("--vehicle", "four_wheel", "--sync", "free"))
    ecu.start(timeout_s=START_TIMEOUT_S)
    res_ids = [dbc.frame_id("XcpResFd"), dbc.frame_id("XcpRes")]
    bus = open_bus(SPEC, fd=True, can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in res_ids])
    try:
        def ask(name: str, data: bytes, timeout_s: float = 30.0) -> can.Message | None:
            fd = name.endswith("Fd")
            bus.send(can.Message(arbitration_id=dbc.frame_id(name), data=data, is_extended_id=False, is_fd=fd,
                                 bitrate_switch=fd))
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                msg = bus.recv(0.5)
                if msg is not None:
                    return msg
            return None

        assert ask("XcpCmd", bytes([0xFF, 0x00]), timeout_s=5.0) is None  # a Classical master: no answer
        res = ask("XcpCmdFd", bytes([0xFF, 0x00]))  # CONNECT, normal mode
        assert res is not None and res.arbitration_id == dbc.frame_id("XcpResFd") and res.is_fd
        data = bytes(res.data)
        assert data[0] == 0xFF and data[3] == 64 and int.from_bytes(data[4:6], "little") == 64, data.hex()
        res = ask("XcpCmdFd", bytes([0xFA, 0x01]))  # GET_ID 1: the A2L name, uploadable or in the response
        assert res is not None and bytes(res.data)[0] == 0xFF
        n = int.from_bytes(bytes(res.data)[4:8], "little")
        assert n == len("abs_ecu_4w")
        res = ask("XcpCmdFd", bytes([0xFE]))  # DISCONNECT
        assert res is not None and bytes(res.data)[0] == 0xFF
    finally:
        shutdown_quietly(bus)
        assert ecu.stop() == 0
