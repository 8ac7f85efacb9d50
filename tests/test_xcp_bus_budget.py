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
