"""pyxcp as the master against a real ECU process on the rig's default bus (unixdgram): connect, GET_ID, SHORT_UPLOAD,
seed and key, a DAQ run of the rig's acceptance configuration (2 measurements on the 1 ms event, 8 on the 10 ms
event, on the four-channel ECU) counting lost and late packets, and target_slip written on the working page
changing the torque command on the bus, then persisted by COPY_CAL_PAGE."""

from __future__ import annotations

import json
import os
import struct
import time

import pytest
from diag_bus_util import EcuProcess, wait_until
from xcp_master import Keep, daq_list, feeder_process, lost_and_late, master, write_daq_mf4

from ecu.app import EcuApplication
from ecu.app4w import FourWheelEcuApplication
from ecu.comms import codec, dbc
from ecu.comms.bus import open_bus, shutdown_quietly
from ecu.config import ControllerConfig
from ecu.diag.description import load_description
from ecu.diag.security import load_secret
from ecu.xcp import bus_budget
from ecu.xcp.memory import MemoryImage
from plant_hil.runs.mf4 import read_mf4_channels

DESC = load_description()
DAQ_S = 3.0


def image(app) -> dict:
    img = MemoryImage(app, DESC, {})
    return {q.name: q for q in img.measurements + img.characteristics}


@pytest.fixture(scope="module")
def quarter(tmp_path_factory):
    folder = tmp_path_factory.mktemp("xcp_bus")
    spec = f"unixdgram:xcp-q{os.getpid()}"
    ecu = EcuProcess(spec, folder, folder / "secret")
    ecu.start()
    feeder = feeder_process(spec, 20.0, 0.1, 1500.0)
    try:
        yield {"spec": spec, "ecu": ecu, "folder": folder, "secret": load_secret(folder / "secret")}
    finally:
        feeder.stdin.close()
        feeder.wait(10)
        ecu.stop()


def test_pyxcp_session(quarter):
    q = image(EcuApplication(ControllerConfig(), "acm"))
    with master(quarter["spec"], quarter["secret"]) as x:
        res = x.connect()
        assert res.maxCto == 8 and res.maxDto == 8 and res.resource.daq and res.resource.calpag
        assert x.identifier(1) == "abs_ecu"
        assert x.getStatus().resourceProtectionStatus.calpag
        counts = [struct.unpack("<I", x.shortUpload(4, q["cycle_count"].address))[0] for _ in range(2)]
        assert counts[1] > counts[0]
        address = q["vehicle_speed_mps"].address  # the feeder's 20 m/s, once its frames arrive
        assert wait_until(lambda: struct.unpack("<H", x.shortUpload(2, address))[0] == 2000, 10.0)
        x.cond_unlock()
        status = x.getStatus().resourceProtectionStatus
        assert not status.calpag and not status.daq
        x.disconnect()


def test_working_page_write_changes_the_torque_on_the_bus_and_copy_persists_it(quarter):
    q = image(EcuApplication(ControllerConfig(), "acm"))
    bus = open_bus(quarter["spec"], can_filters=dbc.can_filters("BrakeCmd"))
    try:
        def torque_nm() -> float:
            while bus.recv(0) is not None:  # what queued up meanwhile is old
                pass
            msg = bus.recv(1.0)
            assert msg is not None
            return codec.decode_brake_cmd(msg).brake_torque_cmd_nm

        # the wheel slips 0.1 < target 0.2: the controller holds the driver's demand
        assert wait_until(lambda: torque_nm() == pytest.approx(1500.0, abs=1.0), 10.0)
        with master(quarter["spec"], quarter["secret"]) as x:
            x.connect()
            x.cond_unlock()
            target = q["target_slip"].address
            x.setMta(target)
            x.download(struct.pack("<H", 500))  # 0.05 < the wheel's slip: less torque
            assert struct.unpack("<H", x.shortUpload(2, target))[0] == 500
            assert wait_until(lambda: torque_nm() < 1400.0, 10.0)
            nvm = quarter["folder"] / "nvm" / "calibration.json"
            assert not nvm.exists()  # the working page is RAM
            x.copyCalPage(0, 0, 0, 1)
            assert json.loads(nvm.read_text())["data"] == {"values": {"target_slip": 0.05}}
            x.disconnect()
    finally:
        shutdown_quietly(bus)


def test_daq_of_the_acceptance_configuration_on_the_four_channel_ecu(tmp_path):
    spec = f"unixdgram:xcp-4w{os.getpid()}"
    ecu = EcuProcess(spec, tmp_path, tmp_path / "secret", extra_args=("--vehicle", "four_wheel", "--sync", "free"))
    ecu.start()
    try:
        q = image(FourWheelEcuApplication(ControllerConfig(), "acm"))
        fast = [q["reference_speed_mps"], q["mu_hat_fl"]]
        slow = [q[f"slip_{w}"] for w in ("fl", "fr", "rl", "rr")] + [q[f"pressure_cmd_{w}_bar"]
                                                                      for w in ("fl", "fr", "rl", "rr")]
        assert [[m.size for m in fast], [m.size for m in slow]] == [list(s) for _, s in bus_budget.ISSUE_DAQ]
        lists = [daq_list("fast", 0, fast), daq_list("slow", 1, slow)]
        daq = Keep(lists)
        with master(spec, load_secret(tmp_path / "secret"), policy=daq) as x:
            x.connect()
            x.cond_unlock()
            daq.setup()
            # the ODTs pyxcp packed are the DTOs the bus budget counts
            assert [len(d.measurements_opt) for d in lists] == [bus_budget.odts_needed(s)
                                                                for _, s in bus_budget.ISSUE_DAQ]
            daq.start()
            time.sleep(DAQ_S)
            daq.stop()
            rx = x.transport.can_interface.can_interface.stats()  # the master's python-can bus (unixdgram)
            x.disconnect()
        fast_rows, slow_rows = daq.rows[0], daq.rows[1]
        assert len(fast_rows) > 0.5 * DAQ_S * 1000 and len(slow_rows) > 0.5 * DAQ_S * 100
        # pyxcp's filter (XcpRes only) is applied by the senders: every frame that reached the master's socket was
        # one it takes, so its 10-datagram queue holds its DTOs alone, and nothing was lost on the way
        assert rx["rx_frames"] > len(fast_rows) and rx["rx_filtered"] == 0 and rx["rx_dropped"] == 0, rx
        assert lost_and_late(fast_rows, 1_000_000) == (0, 0)
        assert lost_and_late(slow_rows, 10_000_000) == (0, 0)
        # the recording as MF4 (one group per DAQ list, physical values with units), read back by asammdf
        mf4 = write_daq_mf4(tmp_path / "daq.mf4", ["fast", "slow"], [fast, slow], daq.rows,
                            "XCP DAQ of the four-channel ECU, tests/test_xcp_bus.py")
        for group, (quantities, rows) in enumerate(((fast, fast_rows), (slow, slow_rows))):
            time_s, channels = read_mf4_channels(mf4, group)
            assert list(channels) == [q.name for q in quantities]
            assert time_s.tolist() == [t * 1e-9 for t, _ in rows]
            for j, q in enumerate(quantities):
                values, unit = channels[q.name]
                assert unit == q.unit and values.tolist() == [v[j] * q.scale + q.offset for _, v in rows]
    finally:
        assert ecu.stop() == 0
