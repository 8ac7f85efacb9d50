"""UDS over ISO-TP on CAN FD (``[can] fd = true``): a real ECU process on the rig's default bus answers a stock
udsoncan client (``open_tester(fd=True)``) on the DBC's FD diagnostic frames, a long response in 64-byte FD frames;
a Classical tester gets no answer from it, and a Classical ECU none on the FD frames."""

from __future__ import annotations

import math
import random
import threading

import can
import pytest
from diag_bus_util import EcuProcess, Feeder, cross_process_bus
from diag_util import SteppedEcu, make_client, write_secret
from udsoncan.exceptions import TimeoutException

from ecu.comms import dbc
from ecu.comms.bus import open_bus, shutdown_quietly
from ecu.comms.frame_time import FD_LENGTHS
from ecu.diag.description import load_description
from ecu.diag.security import load_secret
from plant_hil.nodes.diag_tester import isotp_params, open_tester, read_dids, read_dtcs

DESC = load_description()
ECU_TOML = "[safety]\nsensor_timeout_cycles = 200\nrecovery_cycles = 20\n"
FD_TOML = ECU_TOML + "[can]\nfd = true\n"
#: one request whose positive response is 1 + sum(2 + DID size) = 87 bytes: a first frame and consecutive frames
LONG = ("part_number", "software_version", "serial_number", "reject_counts", "loop_timing")
DIAG_IDS = {dbc.frame_id(n) for n in ("DiagReqPhys", "DiagResp", "DiagReqPhysFd", "DiagRespFd")}


class Recorder:
    """Every diagnostic frame on the bus, from a thread (a bus analyser)."""

    def __init__(self, spec: str):
        self.bus = open_bus(spec, can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                               for i in sorted(DIAG_IDS)])
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.frames.append(m)

    def close(self) -> list[can.Message]:
        self._stop.set()
        self._thread.join(5)
        shutdown_quietly(self.bus)
        return self.frames


@pytest.fixture(scope="module")
def fd_rig(tmp_path_factory):
    folder = tmp_path_factory.mktemp("diag_fd")
    secret_file = folder / "secret"
    with cross_process_bus() as spec:
        ecu = EcuProcess(spec, folder, secret_file, FD_TOML)
        ecu.start()
        feeder = Feeder(spec)
        try:
            yield {"spec": spec, "ecu": ecu, "secret_file": secret_file}
        finally:
            feeder.close()
            ecu.stop()


def test_the_fd_link_parameters_follow_the_dbc():
    p = isotp_params(DESC, fd=True)
    assert p["can_fd"] and p["tx_data_length"] == dbc.message("DiagReqPhysFd").length == 64
    assert p["bitrate_switch"] == dbc.bitrate_switch("DiagReqPhysFd")
    assert "can_fd" not in isotp_params(DESC)  # Classical CAN: unchanged


def test_a_stock_udsoncan_client_reads_dids_and_dtcs_over_iso_tp_on_can_fd(fd_rig):
    rec = Recorder(fd_rig["spec"])
    try:
        with open_tester(fd_rig["spec"], secret=load_secret(fd_rig["secret_file"]), fd=True) as t:
            values = read_dids(t.client, DESC, LONG)
            dtcs = read_dtcs(t.client, 0xFF)
    finally:
        frames = rec.close()
    assert set(values) == set(LONG) and len(values["part_number"]) > 0
    assert isinstance(dtcs, list)
    req_id, resp_id = dbc.frame_id("DiagReqPhysFd"), dbc.frame_id("DiagRespFd")
    assert {m.arbitration_id for m in frames} == {req_id, resp_id}  # nothing on the Classical link's frames
    for m in frames:
        assert m.is_fd and m.bitrate_switch and len(m.data) in FD_LENGTHS and 8 <= len(m.data) <= 64, m
    # the long response: a first frame of 64 bytes (2 bytes PCI + 62 payload) and consecutive frames of up to 63
    resp = [bytes(m.data) for m in frames if m.arbitration_id == resp_id]
    size = 1 + sum(2 + DESC.did_by_name(n).size for n in LONG)
    first = [i for i, d in enumerate(resp) if d[0] >> 4 == 1]
    assert len(first) == 1 and len(resp[first[0]]) == 64
    assert ((resp[first[0]][0] & 0x0F) << 8 | resp[first[0]][1]) == size
    cfs = resp[first[0] + 1:first[0] + 1 + math.ceil((size - 62) / 63)]
    assert len(cfs) == math.ceil((size - 62) / 63) and all(d[0] >> 4 == 2 for d in cfs)
    assert resp[first[0]][2] == 0x62  # ReadDataByIdentifier's positive response


def test_a_classical_tester_gets_no_answer_from_an_fd_ecu(fd_rig):
    with open_tester(fd_rig["spec"], secret=None, fd=False, p2_timeout_s=0.3, request_timeout_s=0.6) as t, \
            pytest.raises(TimeoutException):
        read_dids(t.client, DESC, ("slip",))


def test_abs_hil_diag_fd(fd_rig, capsys, monkeypatch):
    from plant_hil.cli.main import main

    monkeypatch.setenv("ABS_DIAG_SECRET_FILE", str(fd_rig["secret_file"]))
    bus = ["diag", "--fd", "--bus", fd_rig["spec"]]
    assert main(bus + ["read", "part_number", "software_version", "0xD104"]) == 0
    out = capsys.readouterr().out
    assert "part_number = ABS-MMAC-0001" in out and "vehicle_speed = " in out
    assert main(bus + ["write", "gamma", "55"]) == 0 and "gamma = 55.0" in capsys.readouterr().out
    assert main(bus + ["--json", "dtc", "--mask", "0xFF"]) == 0
    capsys.readouterr()
    # an FD link on a timed Classical CAN bus: bad input, one line naming the fix
    assert main(["diag", "--fd", "--bus", "unixdgram:nobody?bitrate=500k", "read", "slip"]) == 2
    assert "add a data phase" in capsys.readouterr().err


def test_in_simulated_time_the_long_response_is_two_fd_frames_and_classical_is_unchanged(tmp_path):
    """The ECU's link in one process (udsoncan through can-isotp on both ends, ECU cycles as the clock): the
    same 87-byte response in 2 FD frames (a first frame of 64 bytes, the rest padded to an FD length), and in 13
    Classical frames of 8 without ``[can] fd``."""
    secret = write_secret(tmp_path / "s")
    size = 1 + sum(2 + DESC.did_by_name(n).size for n in LONG)
    for fd, resp_frame, expected in ((True, "DiagRespFd", 1 + math.ceil((size - 62) / 63)),
                                     (False, "DiagResp", 1 + math.ceil((size - 6) / 7))):
        ecu = SteppedEcu(None, secret, can_fd=fd)
        client = make_client(ecu, secret)
        values = read_dids(client, DESC, LONG)
        assert values["part_number"] == "ABS-MMAC-0001"
        frames = client.conn.frames_from_ecu
        assert {m.arbitration_id for m in frames} == {dbc.frame_id(resp_frame)}
        # the 11-byte request is one FD single frame, but a Classical first frame the ECU answers with flow control
        fc = [m for m in frames if m.data[0] >> 4 == 3]
        assert len(fc) == (0 if fd else 1)
        got = [m for m in frames if m.data[0] >> 4 != 3]
        assert len(got) == expected and got[0].data[0] >> 4 == 1, (fd, len(got))
        assert all(m.is_fd == fd and m.bitrate_switch == fd for m in got)
        assert all(len(m.data) == (64 if fd else 8) for m in got[:-1])  # every frame but the last is full
        assert ecu.node.rx_frames[0] == ("DiagReqPhysFd" if fd else "DiagReqPhys")


def test_fuzz_fd_iso_tp_frames_into_the_ecu(tmp_path):
    """Random CAN FD frames (every FD length, random protocol control information) on the FD request identifier
    and random Classical frames on the functional one: the ECU never raises, keeps its control output, and a
    client reads a DID afterwards."""
    rng = random.Random(15765)
    secret = write_secret(tmp_path / "s")
    ecu = SteppedEcu(None, secret, can_fd=True)
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 25.0, 0.1, 1500.0
    req, func, brake = dbc.frame_id("DiagReqPhysFd"), dbc.frame_id("DiagReqFunc"), dbc.frame_id("BrakeCmd")
    for i in range(3000):
        if rng.random() < 0.8:
            n, ident, fd = rng.choice(FD_LENGTHS), req, True
        else:
            n, ident, fd = rng.randint(0, 8), func, False
        pci = rng.choice((0x00, 0x10, 0x20, 0x30, rng.getrandbits(8)))
        data = bytes([pci | rng.getrandbits(4)] + [rng.getrandbits(8) for _ in range(max(0, n - 1))])[:n]
        ecu.app.on_frame(can.Message(arbitration_id=ident, data=data, is_extended_id=False, is_fd=fd,
                                     bitrate_switch=fd and rng.random() < 0.5))
        if i % 3 == 0:
            ecu.step()
            assert any(m.arbitration_id == brake for m in ecu.frames)
            ecu.to_tester.clear()
    ecu.step(1100)  # past any half-received request's ISO-TP timeout (1 s)
    ecu.to_tester.clear()
    client = make_client(ecu, secret)
    assert read_dids(client, DESC, ["part_number"])["part_number"] == "ABS-MMAC-0001"
