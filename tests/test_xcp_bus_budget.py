"""The bus budget with XCP DAQ: the acceptance measurement (2 measurements on the 1 ms event, 8 on the 10 ms event,
16-bit fixed point) on top of the worst rig's cyclic frames and a tester transfer stays within 80 % of the DBC's
1 Mbit/s, and the response-time analysis (plant_hil.jitter.can_rta) bounds every cyclic frame and every DTO
within its period wherever the tester link's frames sit (the XCP command identifier or UDS's)."""

from __future__ import annotations

import dataclasses

import pytest

from ecu.comms import dbc
from ecu.xcp import bus_budget
from plant_hil.jitter.can_rta import daq_and_tester_frames, response_times, rig_frames

MAX_LOAD = 0.80


def test_odts_of_a_daq_list():
    assert bus_budget.odts_needed([2, 2]) == 1  # PID + timestamp + 4 bytes
    assert bus_budget.odts_needed([2] * 8) == 3  # 5 + 7 + 7 bytes of room for 16
    assert bus_budget.odts_needed([4] * 8) == 8  # a float per ODT once the first is too full
    assert bus_budget.odts_needed([7]) == 2  # the timestamped first ODT stays empty
    assert bus_budget.odts_needed([7], timestamps=False) == 1
    with pytest.raises(ValueError):
        bus_budget.odts_needed([8])


def test_worst_case_load_with_the_acceptance_daq():
    rig, load = bus_budget.worst_load_with_daq()
    cyclic_rig, cyclic = dbc.worst_rig_load()
    frame = dbc.frame_bits_worst_case(8)
    daq = (1 / 0.001 + 3 / 0.010) * frame / dbc.bitrate_bps()
    assert rig == cyclic_rig == "FourWheel" and load == pytest.approx(cyclic + daq)
    assert load <= MAX_LOAD, bus_budget.format_budget()
    assert "worst case" in bus_budget.format_budget()


def test_response_times_with_daq_and_a_tester_link():
    bitrate = dbc.bitrate_bps()
    untimed = {dbc.frame_id(n) for n in dbc.untimed_frames()}
    added = daq_and_tester_frames(bitrate)
    assert [f.name for f in added][0] == "tester link" and len(added) == 1 + 1 + 3
    for rig in dbc.rig_configurations():
        for link_id in (dbc.frame_id("XcpCmd"), dbc.frame_id("DiagReqPhys")):
            frames = rig_frames(rig, bitrate, untimed) + [
                dataclasses.replace(f, frame_id=link_id) if f.name == "tester link" else f for f in added]
            bounds = response_times(frames, 1e9 / bitrate)
            for f in frames:
                assert bounds[f.name] is not None, (rig, f.name)
                if f.name != "tester link":  # a transfer's frames have no deadline of one interval
                    assert bounds[f.name] <= f.period_ns, (rig, hex(link_id), f.name, bounds[f.name])


def test_the_fd_daq_packs_eight_at_1_ms_in_one_dto_and_costs_less_than_classic():
    """XCP on CAN FD (MAX_DTO 64): the 8 measurements of the 1 ms event in one 19-byte ODT, sent as a 20-byte FD
    frame with BRS, the 2 of the 10 ms event in one of 7; the load counts those frame lengths at the arbitration
    and data bit rates and is below the Classical acceptance DAQ's, which carries a quarter of the 1 ms data."""
    from ecu.comms.frame_time import BitTiming, worst_case_bits

    assert bus_budget.odt_bytes([2] * 8, max_dto=64) == [19] and bus_budget.odt_bytes([2, 2], max_dto=64) == [7]
    assert bus_budget.odts_needed([2] * 31, max_dto=64) == 2  # 61 bytes beside the timestamp, then 63
    assert bus_budget.odt_bytes([2] * 8) == [7, 7, 7]  # Classical: unchanged
    timing = BitTiming(dbc.bitrate_bps(), bus_budget.FD_DATA_BITRATE_BPS)
    want_ns = 1000 * timing.frame_ns(worst_case_bits(20, fd=True, brs=True)) + \
        100 * timing.frame_ns(worst_case_bits(7, fd=True, brs=True))
    assert bus_budget.fd_daq_load() == pytest.approx(want_ns * 1e-9)
    assert bus_budget.fd_daq_load() < bus_budget.daq_load()


def test_the_fd_slaves_dtos_are_within_the_worst_case_frame(tmp_path):
    """The DTOs the FD slave sends for ISSUE_DAQ_FD's 1 ms list take no longer on the wire than the budget's frame."""
    import struct

    from ecu.comms.frame_time import BitTiming, frame_bits, worst_case_bits
    from ecu.xcp import protocol as p
    from tests.test_xcp_fd import _alloc_one_odt, meas, stepper

    rig = stepper(tmp_path, True)
    rig.connect()
    rig.unlock(p.RES_DAQ)
    names = ["slip", "slip_setpoint", "mu_hat", "torque_cmd_nm", "vehicle_speed_mps"]
    qs = [meas(rig, n) for n in names] * 2
    assert [q.size for q in qs[:8]] == [2] * 8
    assert _alloc_one_odt(rig, [(q.address, q.size) for q in qs[:8]]) == bytes((0xFF, 0))
    rig.frames.clear()
    rig.run(20)
    dtos = [m for m in rig.frames if m.data[0] < p.PID_EV]
    assert len(dtos) == 20 and {len(m.data) for m in dtos} == {20}
    timing = BitTiming(dbc.bitrate_bps(), bus_budget.FD_DATA_BITRATE_BPS)
    bound = timing.frame_ns(worst_case_bits(20, fd=True, brs=True))
    for m in dtos:
        assert timing.frame_ns(frame_bits(m.arbitration_id, bytes(m.data), fd=True, brs=True)) <= bound
        assert struct.unpack_from("<H", m.data, 1)[0] > 0


def test_response_times_with_the_fd_daq_and_an_fd_tester_link():
    """On a CAN FD bus (data phase 2 Mbit/s) the rig sends its FD frames, the tester link is a 64-byte FD frame
    (XCP on CAN FD or UDS on FD) and the DTOs are XcpResFd frames of their ODTs' CAN FD lengths (ISSUE_DAQ_FD: all 8
    measurements on the 1 ms event).  Each alone, and on the quarter car both, leave every cyclic frame and every
    DTO bounded within its period; on the four-wheel rig a transfer at one 64-byte frame per ms and that DAQ
    together ask more than the bus has (docs/known-limits.md)."""
    bitrate, data_bitrate = dbc.bitrate_bps(), bus_budget.FD_DATA_BITRATE_BPS
    untimed = {dbc.frame_id(n) for n in dbc.untimed_frames()}
    added = daq_and_tester_frames(bitrate, data_bitrate_bps=data_bitrate, fd=True)
    classic = {f.name: f for f in daq_and_tester_frames(bitrate)}
    assert [f.name for f in added] == ["tester link", "XcpDaq0.0", "XcpDaq1.0"]
    assert {f.frame_id for f in added[1:]} == {dbc.frame_id("XcpResFd")}
    # the 20-byte DTO of 8 measurements with BRS: less than two Classical frames; the 64-byte link frame: more
    assert added[1].tx_ns < 2 * classic["XcpDaq0.0"].tx_ns and added[0].tx_ns > classic["tester link"].tx_ns
    link, daq = added[:1], added[1:]
    for rig in dbc.rig_configurations():
        cyclic = rig_frames(rig, bitrate, untimed, data_bitrate, fd=True)
        cases = [("DAQ", daq)] + [(name, [dataclasses.replace(link[0], frame_id=dbc.frame_id(name))])
                                  for name in ("XcpCmdFd", "DiagReqPhysFd")]
        if rig != "FourWheel":
            cases.append(("both", link + daq))
        else:
            both = cyclic + link + daq
            assert sum(f.tx_ns / f.period_ns for f in both) > 1.0
        for what, extra in cases:
            frames = cyclic + extra
            bounds = response_times(frames, 1e9 / bitrate)
            for f in frames:
                assert bounds[f.name] is not None, (rig, what, f.name)
                if f.name != "tester link":
                    assert bounds[f.name] <= f.period_ns, (rig, what, f.name, bounds[f.name])
