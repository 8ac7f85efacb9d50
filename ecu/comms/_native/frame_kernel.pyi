# Type stub of the C codec (frame_kernel.c); its tables come from ecu.comms.compiled.native_tables and the
# generated Python functions it falls back to are ecu.comms.compiled.compile_frame's.
from collections.abc import Callable, Sequence
from typing import Any

import can

CRC8_H2F_TABLE: bytes

class Frame:
    def __init__(self, frame_id: int, is_extended: bool, length: int, fields: tuple[tuple[Any, ...], ...],
                 data_ids: tuple[int, ...] | None, py_encode: Callable[[Sequence[Any]], can.Message],
                 py_decode: Callable[..., Any], message_type: type, tuple_cls: type,
                 reasons: tuple[Any, ...], is_fd: bool = False, bitrate_switch: bool = False) -> None: ...
    def encode(self, values: Sequence[Any]) -> can.Message: ...
    def decode(self, msg: Any, tracker: Any = None) -> Any: ...
