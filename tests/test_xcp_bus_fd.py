"""pyxcp as the master over XCP on CAN FD against a real four-channel ECU process with ``[can] fd = true`` on the
rig's default bus (unixdgram): CONNECT gives MAX_CTO = MAX_DTO = 64, and the DAQ of the acceptance configuration
with all 8 of its 16-bit wheel measurements on the 1 ms event (one 20-byte FD DTO a millisecond) and the other 2
on the 10 ms event loses no packet; a Classical master gets no answer from the FD ECU (as for UDS)."""

from __future__ import annotations

import os
import time

import pytest
from diag_bus_util import EcuProcess
from pyxcp.types import XcpTimeoutError
from xcp_master import Keep, daq_list, lost_and_late, master

from ecu.app4w import FourWheelEcuApplication
from ecu.config import ControllerConfig
from ecu.diag.description import load_description
from ecu.diag.security import load_secret
from ecu.xcp import bus_budget
from ecu.xcp.daq import fd_length
from ecu.xcp.memory import MemoryImage

DESC = load_description()
DAQ_S = 3.0
FD_TOML = "[can]\nfd = true\n"


@pytest.fixture(scope="module")
def fd_ecu(tmp_path_factory):
    folder = tmp_path_factory.mktemp("xcp_fd")
    spec = f"unixdgram:xcp-fd{os.getpid()}"
    ecu = EcuProcess(spec, folder, folder / "secret", FD_TOML, extra_args=("--vehicle", "four_wheel", "--sync", "free"))
    ecu.start()
    try:
        yield {"spec": spec, "ecu": ecu, "secret": load_secret(folder / "secret")}
    finally:
        assert ecu.stop() == 0


def test_all_eight_at_1_ms_over_can_fd_lose_nothing(fd_ecu):
    img = MemoryImage(FourWheelEcuApplication(ControllerConfig(), "acm"), DESC, {})
    q = {m.name: m for m in img.measurements}
    fast = [q[f"slip_{w}"] for w in ("fl", "fr", "rl", "rr")] + [q[f"pressure_cmd_{w}_bar"]
                                                                  for w in ("fl", "fr", "rl", "rr")]
    slow = [q["reference_speed_mps"], q["mu_hat_fl"]]
    assert [[m.size for m in fast], [m.size for m in slow]] == [list(s) for _, s in bus_budget.ISSUE_DAQ_FD]
    lists = [daq_list("fast", 0, fast), daq_list("slow", 1, slow)]
    daq = Keep(lists)
    with master(fd_ecu["spec"], fd_ecu["secret"], policy=daq, fd=True) as x:
        res = x.connect()
        assert (res.maxCto, res.maxDto) == (64, 64)
        assert x.identifier(1) == "abs_ecu_4w"
        x.cond_unlock()
        daq.setup()
        # pyxcp packs the 8 fast measurements into one ODT: one DTO a millisecond, as the bus budget counts
        assert [len(d.measurements_opt) for d in lists] == [
            bus_budget.odts_needed(s, max_dto=64) for _, s in bus_budget.ISSUE_DAQ_FD] == [1, 1]
        daq.start()
        time.sleep(DAQ_S)
        daq.stop()
        rx = x.transport.can_interface.can_interface.stats()
        x.disconnect()
    fast_rows, slow_rows = daq.rows[0], daq.rows[1]
    assert len(fast_rows) > 0.5 * DAQ_S * 1000 and len(slow_rows) > 0.5 * DAQ_S * 100
    assert all(len(v) == 8 for _, v in fast_rows)
    assert rx["rx_frames"] > len(fast_rows) and rx["rx_filtered"] == 0 and rx["rx_dropped"] == 0, rx
    assert lost_and_late(fast_rows, 1_000_000) == (0, 0)
    assert lost_and_late(slow_rows, 10_000_000) == (0, 0)
    assert fd_length(1 + 2 + 16) == 20  # the fast DTO on the bus: PID, timestamp, 8 x 16 bit


def test_a_classical_master_gets_no_answer_from_an_fd_ecu(fd_ecu):
    with master(fd_ecu["spec"], fd_ecu["secret"]) as x:
        with pytest.raises(XcpTimeoutError):
            x.connect()
