# Type stub of the C receive check (rx_guard_kernel.c); its reference is ecu/rx_guard.py (SequenceTracker,
# GuardedReceiver.decode).
from typing import Any

class Tracker:
    max_delta: int
    modulus: int
    resync_frames: int
    last: int | None
    chain_last: int | None
    chain_len: int
    accepted: int
    lost: int
    repeated: int
    skipped: int
    resyncs: int
    def __init__(self, max_delta: int, modulus: int, resync_frames: int, repeated: Any, skipped: Any) -> None: ...
    def verdict(self, counter: int) -> tuple[Any, int]: ...
    def accept(self, counter: int, periods: int) -> None: ...
    def reject(self, counter: int, reason: Any) -> None: ...
    def check(self, counter: int) -> Any: ...
    def reset(self) -> None: ...

class Receiver:
    def __init__(self, routes: dict[int, tuple[Any, Tracker | None, Any]], attrs: dict[str, Any],
                 last_values: dict[int, Any], reason_type: type, reasons: tuple[Any, Any, Any],
                 step_type: type | None = None) -> None: ...
    def decode(self, msg: Any) -> Any: ...
