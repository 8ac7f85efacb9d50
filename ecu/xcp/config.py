"""Settings of the ECU's XCP slave, an ``[xcp]`` table of the ECU's TOML (typed, with sources)."""

from __future__ import annotations

import dataclasses

from ecu.typed_config import param


@dataclasses.dataclass(frozen=True)
class XcpConfig:
    """Seed length, command pacing and the DAQ processor's limits of the XCP-on-CAN slave."""

    enabled: bool = dataclasses.field(default=True, metadata={
        "source": "on like the UDS server: a calibration tool attaches to any running ECU"})
    seed_bytes: int = param(12, ge=1, le=255, unit="bytes",
                            source="two GET_SEED frames of 6 seed bytes each on classic CAN (MAX_CTO 8); pyxcp "
                                   "0.29's cond_unlock collects at most two parts correctly")
    command_interval_cycles: int = param(2, ge=1, le=100, unit="ECU cycles",
                                         source="the DBC's tester-link budget of one frame per ms "
                                                "(ecu.comms.dbc.diagnostic_load): a command and its response "
                                                "every 2 ms")
    max_daq_lists: int = param(8, ge=1, le=255,
                               source="bounded DAQ memory; CANape/INCA need one list per event and rate")
    max_odts: int = param(32, ge=1, le=252,
                          source="absolute ODT numbers are DTO PIDs 0x00..0xFB (XCP part 2); 32 bounds the DTOs "
                                 "one cycle can send")
    max_odt_entries: int = param(256, ge=1, le=65535,
                                 source="bounded DAQ memory: 7 one-byte entries in each of 32 ODTs, rounded up")
