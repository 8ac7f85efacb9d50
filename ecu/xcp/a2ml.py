"""The A2ML block of the generated A2L (``ecu.xcp.a2l``): the schema of its ``IF_DATA XCP`` sections, so that a
tool reads them from the file itself rather than from an A2ML of its own.

It declares what the A2L uses, with the layout, nesting and enumeration values of the XCP 1.x protocol and XCP
on CAN A2ML (ASAM MCD-1 XCP, part 2 and the CAN transport layer part): the common parameters (SEGMENT with
CHECKSUM and PAGE at a memory segment; PROTOCOL_LAYER, DAQ with timestamps and events, PAG at the module) and
XCP_ON_CAN with its own overriding common parameters and its CAN_FD block, so that a tool reads the same values as with the standard's
full A2ML. The OPTIONAL_CMD values are the
command codes of ``ecu.xcp.protocol``, the commands the slave answers.
"""

from __future__ import annotations

from ecu.xcp import protocol as p


def _enum(names: dict[str, int], indent: str) -> str:
    return ",\n".join(f'{indent}"{n}" = {v}' for n, v in names.items())


def a2ml(optional_cmds: tuple[str, ...]) -> list[str]:
    """The ``/begin A2ML ... /end A2ML`` lines (for the start of a MODULE) declaring the IF_DATA XCP the A2L
    writes; ``optional_cmds``: the OPTIONAL_CMD names (each a command code of ``ecu.xcp.protocol``)."""
    cmds = _enum({n: int(getattr(p, n)) for n in optional_cmds}, "          ")
    text = f'''/begin A2ML
  struct Checksum {{
    enum {{ "XCP_ADD_11" = 1, "XCP_ADD_12" = 2, "XCP_ADD_14" = 3, "XCP_ADD_22" = 4, "XCP_ADD_24" = 5,
           "XCP_ADD_44" = 6, "XCP_CRC_16" = 7, "XCP_CRC_16_CITT" = 8, "XCP_CRC_32" = {p.CHECKSUM_CRC_32},
           "XCP_USER_DEFINED" = 255 }};
    taggedstruct {{ "MAX_BLOCK_SIZE" ulong; "EXTERNAL_FUNCTION" char[256]; }};
  }};
  struct Page {{
    uchar;  /* PAGE_NUMBER */
    enum {{ "ECU_ACCESS_NOT_ALLOWED" = 0, "ECU_ACCESS_WITHOUT_XCP_ONLY" = 1, "ECU_ACCESS_WITH_XCP_ONLY" = 2,
           "ECU_ACCESS_DONT_CARE" = 3 }};
    enum {{ "XCP_READ_ACCESS_NOT_ALLOWED" = 0, "XCP_READ_ACCESS_WITHOUT_ECU_ONLY" = 1,
           "XCP_READ_ACCESS_WITH_ECU_ONLY" = 2, "XCP_READ_ACCESS_DONT_CARE" = 3 }};
    enum {{ "XCP_WRITE_ACCESS_NOT_ALLOWED" = 0, "XCP_WRITE_ACCESS_WITHOUT_ECU_ONLY" = 1,
           "XCP_WRITE_ACCESS_WITH_ECU_ONLY" = 2, "XCP_WRITE_ACCESS_DONT_CARE" = 3 }};
    taggedstruct {{ ("INIT_SEGMENT" uchar)*; }};
  }};
  struct Segment {{
    uchar;  /* SEGMENT_NUMBER */
    uchar;  /* number of pages */
    uchar;  /* ADDRESS_EXTENSION */
    uchar;  /* COMPRESSION_METHOD */
    uchar;  /* ENCRYPTION_METHOD */
    taggedstruct {{ block "CHECKSUM" struct Checksum; (block "PAGE" struct Page)*; }};
  }};
  struct Protocol_Layer {{
    uint;  /* XCP protocol layer version */
    uint; uint; uint; uint; uint; uint; uint;  /* T1 .. T7 [ms] */
    uchar;  /* MAX_CTO */
    uint;  /* MAX_DTO */
    enum {{ "BYTE_ORDER_MSB_LAST" = 0, "BYTE_ORDER_MSB_FIRST" = 1 }};
    enum {{ "ADDRESS_GRANULARITY_BYTE" = 1, "ADDRESS_GRANULARITY_WORD" = 2, "ADDRESS_GRANULARITY_DWORD" = 4 }};
    taggedstruct {{
      ("OPTIONAL_CMD" enum {{
{cmds}
      }})*;
      "COMMUNICATION_MODE_SUPPORTED" taggedunion {{
        "BLOCK" taggedstruct {{ "SLAVE"; "MASTER" struct {{ uchar; uchar; }}; }};
        "INTERLEAVED" uchar;
      }};
    }};
  }};
  struct Event {{
    char[101];  /* EVENT_CHANNEL_NAME */
    char[9];  /* EVENT_CHANNEL_SHORT_NAME */
    uint;  /* EVENT_CHANNEL_NUMBER */
    enum {{ "DAQ" = 1, "STIM" = 2, "DAQ_STIM" = 3 }};
    uchar;  /* MAX_DAQ_LIST */
    uchar;  /* EVENT_CHANNEL_TIME_CYCLE */
    uchar;  /* EVENT_CHANNEL_TIME_UNIT */
    uchar;  /* EVENT_CHANNEL_PRIORITY */
  }};
  struct Daq {{
    enum {{ "STATIC" = 0, "DYNAMIC" = 1 }};
    uint;  /* MAX_DAQ */
    uint;  /* MAX_EVENT_CHANNEL */
    uchar;  /* MIN_DAQ */
    enum {{ "OPTIMISATION_TYPE_DEFAULT" = 0, "OPTIMISATION_TYPE_ODT_TYPE_16" = 1,
           "OPTIMISATION_TYPE_ODT_TYPE_32" = 2, "OPTIMISATION_TYPE_ODT_TYPE_64" = 3,
           "OPTIMISATION_TYPE_ODT_TYPE_ALIGNMENT" = 4, "OPTIMISATION_TYPE_MAX_ENTRY_SIZE" = 5 }};
    enum {{ "ADDRESS_EXTENSION_FREE" = 0, "ADDRESS_EXTENSION_ODT" = 1, "ADDRESS_EXTENSION_DAQ" = 3 }};
    enum {{ "IDENTIFICATION_FIELD_TYPE_ABSOLUTE" = 0, "IDENTIFICATION_FIELD_TYPE_RELATIVE_BYTE" = 1,
           "IDENTIFICATION_FIELD_TYPE_RELATIVE_WORD" = 2, "IDENTIFICATION_FIELD_TYPE_RELATIVE_WORD_ALIGNED" = 3 }};
    enum {{ "GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE" = 1, "GRANULARITY_ODT_ENTRY_SIZE_DAQ_WORD" = 2,
           "GRANULARITY_ODT_ENTRY_SIZE_DAQ_DWORD" = 4, "GRANULARITY_ODT_ENTRY_SIZE_DAQ_DLONG" = 8 }};
    uchar;  /* MAX_ODT_ENTRY_SIZE_DAQ */
    enum {{ "NO_OVERLOAD_INDICATION" = 0, "OVERLOAD_INDICATION_PID" = 1, "OVERLOAD_INDICATION_EVENT" = 2 }};
    taggedstruct {{
      "PRESCALER_SUPPORTED";
      block "TIMESTAMP_SUPPORTED" struct {{
        uint;  /* TIMESTAMP_TICKS */
        enum {{ "NO_TIME_STAMP" = 0, "SIZE_BYTE" = 1, "SIZE_WORD" = 2, "SIZE_DWORD" = 4 }};
        enum {{ "UNIT_1NS" = 0, "UNIT_10NS" = 1, "UNIT_100NS" = 2, "UNIT_1US" = 3, "UNIT_10US" = 4,
               "UNIT_100US" = 5, "UNIT_1MS" = 6, "UNIT_10MS" = 7, "UNIT_100MS" = 8, "UNIT_1S" = 9 }};
        taggedstruct {{ "TIMESTAMP_FIXED"; }};
      }};
      (block "EVENT" struct Event)*;
    }};
  }};
  struct Pag {{
    uchar;  /* MAX_SEGMENTS */
    taggedstruct {{ "FREEZE_SUPPORTED"; }};
  }};
  taggedstruct Common_Parameters {{
    block "PROTOCOL_LAYER" struct Protocol_Layer;
    block "SEGMENT" struct Segment;
    block "DAQ" struct Daq;
    block "PAG" struct Pag;
  }};
  struct Can_Parameters {{
    uint;  /* XCP on CAN version */
    taggedstruct {{
      "CAN_ID_BROADCAST" ulong;
      "CAN_ID_MASTER" ulong;
      "CAN_ID_SLAVE" ulong;
      "BAUDRATE" ulong;
      "SAMPLE_POINT" uchar;
      "MAX_DLC_REQUIRED";
      "MAX_BUS_LOAD" ulong;
      block "CAN_FD" struct {{
        taggedstruct {{
          "MAX_DLC" uint;  /* 8, 12, 16, 20, 24, 32, 48 or 64 */
          "CAN_FD_DATA_TRANSFER_BAUDRATE" ulong;  /* [Hz] */
          "SAMPLE_POINT" uchar;
          "BTL_CYCLES" uchar;
          "SJW" uchar;
          "SYNC_EDGE" enum {{ "SINGLE" = 1, "DUAL" = 2 }};
          "MAX_DLC_REQUIRED";
          "SECONDARY_SAMPLE_POINT" uchar;
          "TRANSCEIVER_DELAY_COMPENSATION" enum {{ "OFF" = 0, "ON" = 1 }};
        }};
      }};
    }};
  }};
  block "IF_DATA" taggedunion if_data {{
    "XCP" struct {{
      taggedstruct Common_Parameters;  /* the defaults */
      taggedstruct {{
        block "XCP_ON_CAN" struct {{
          struct Can_Parameters;
          taggedstruct Common_Parameters;  /* what XCP on CAN overrides */
        }};
      }};
    }};
  }};
/end A2ML'''
    return text.split("\n")


__all__ = ["a2ml"]
