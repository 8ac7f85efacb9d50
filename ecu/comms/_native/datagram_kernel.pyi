# Type stub of a frame's unixdgram datagram in C (datagram_kernel.c); its reference is
# ecu.comms.unixbus_wire.frame_datagram_py.
from typing import Any

def frame_datagram(msg: Any, ts: float, sender: int, seq: int) -> bytes | None: ...
