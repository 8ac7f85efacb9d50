"""Codes of ASAM MCD-1 XCP 1.x (part 2, protocol layer) that the slave uses; XCP on CAN transport (part 3).

Command codes (PIDs of the CTOs a master sends), the PIDs of what the slave sends (RES 0xFF, ERR 0xFE, EV 0xFD,
DAQ 0x00..0xFB), the error codes of the standard's error table and the resource bits of CONNECT / GET_STATUS /
GET_SEED / UNLOCK. Pure constants: no I/O.
"""

from __future__ import annotations

from ecu.errors import AbsHilError

# ---------------------------------------------------------------- command codes (part 2, table "command codes")
CONNECT = 0xFF
DISCONNECT = 0xFE
GET_STATUS = 0xFD
SYNCH = 0xFC
GET_COMM_MODE_INFO = 0xFB
GET_ID = 0xFA
GET_SEED = 0xF8
UNLOCK = 0xF7
SET_MTA = 0xF6
UPLOAD = 0xF5
SHORT_UPLOAD = 0xF4
BUILD_CHECKSUM = 0xF3
DOWNLOAD = 0xF0
SHORT_DOWNLOAD = 0xED
SET_CAL_PAGE = 0xEB
GET_CAL_PAGE = 0xEA
COPY_CAL_PAGE = 0xE4
SET_DAQ_PTR = 0xE2
WRITE_DAQ = 0xE1
SET_DAQ_LIST_MODE = 0xE0
GET_DAQ_LIST_MODE = 0xDF
START_STOP_DAQ_LIST = 0xDE
START_STOP_SYNCH = 0xDD
GET_DAQ_CLOCK = 0xDC
GET_DAQ_PROCESSOR_INFO = 0xDA
GET_DAQ_RESOLUTION_INFO = 0xD9
GET_DAQ_EVENT_INFO = 0xD7
FREE_DAQ = 0xD6
ALLOC_DAQ = 0xD5
ALLOC_ODT = 0xD4
ALLOC_ODT_ENTRY = 0xD3

# ---------------------------------------------------------------- slave -> master packet identifiers
PID_RES = 0xFF
PID_ERR = 0xFE
PID_EV = 0xFD
MAX_DAQ_PID = 0xFB  # DTO identifiers (absolute ODT numbers) are 0x00..0xFB

# ---------------------------------------------------------------- error codes (part 2, "error codes" table)
ERR_CMD_SYNCH = 0x00
ERR_CMD_BUSY = 0x10
ERR_DAQ_ACTIVE = 0x11
ERR_CMD_UNKNOWN = 0x20
ERR_CMD_SYNTAX = 0x21
ERR_OUT_OF_RANGE = 0x22
ERR_WRITE_PROTECTED = 0x23
ERR_ACCESS_DENIED = 0x24
ERR_ACCESS_LOCKED = 0x25
ERR_PAGE_NOT_VALID = 0x26
ERR_MODE_NOT_VALID = 0x27
ERR_SEGMENT_NOT_VALID = 0x28
ERR_SEQUENCE = 0x29
ERR_DAQ_CONFIG = 0x2A
ERR_MEMORY_OVERFLOW = 0x30
ERR_GENERIC = 0x31
ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE = 0x33

#: Every error code the slave can send (tests: an answer is a positive response or one of these).
ERROR_CODES = frozenset({ERR_CMD_SYNCH, ERR_CMD_BUSY, ERR_DAQ_ACTIVE, ERR_CMD_UNKNOWN, ERR_CMD_SYNTAX,
                         ERR_OUT_OF_RANGE, ERR_WRITE_PROTECTED, ERR_ACCESS_DENIED, ERR_ACCESS_LOCKED,
                         ERR_PAGE_NOT_VALID, ERR_MODE_NOT_VALID, ERR_SEGMENT_NOT_VALID, ERR_SEQUENCE,
                         ERR_DAQ_CONFIG, ERR_MEMORY_OVERFLOW, ERR_GENERIC, ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE})

# ---------------------------------------------------------------- resources (CONNECT, GET_STATUS, GET_SEED, UNLOCK)
RES_CAL_PAG = 0x01
RES_DAQ = 0x04
RES_STIM = 0x08
RES_PGM = 0x10

# ---------------------------------------------------------------- DAQ list mode bits (SET/GET_DAQ_LIST_MODE)
MODE_SELECTED = 0x01
MODE_DIRECTION_STIM = 0x02
MODE_TIMESTAMP = 0x10
MODE_PID_OFF = 0x20
MODE_RUNNING = 0x40

# ---------------------------------------------------------------- GET_STATUS session status bits
STATUS_DAQ_RUNNING = 0x40

# ---------------------------------------------------------------- BUILD_CHECKSUM types
CHECKSUM_CRC_32 = 0x09

#: EVENT_CHANNEL_TIME_UNIT of GET_DAQ_EVENT_INFO: 10^(unit - 9) s; 6 = 1 ms
TIME_UNIT_1MS = 6
#: DAQ timestamp unit of GET_DAQ_RESOLUTION_INFO (upper nibble of TIMESTAMP_MODE): 3 = 1 us
TIMESTAMP_UNIT_1US = 3

#: Protocol and transport layer versions in CONNECT (XCP 1.x, XCP on CAN 1.x)
PROTOCOL_LAYER_VERSION = 1
TRANSPORT_LAYER_VERSION = 1


class XcpError(AbsHilError, ValueError):
    """A command the slave answers with ERR: ``code`` is the standard's error code (``ERR_*``)."""

    def __init__(self, code: int, why: str = ""):
        super().__init__(f"XCP error 0x{code:02X}{': ' + why if why else ''}")
        self.code = code
