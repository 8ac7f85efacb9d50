"""The bus log as ASAM MDF4 (``bus.mf4``): python-can's ``MF4Writer`` with its data frames appended in blocks.

python-can's writer appends every frame to its asammdf file on its own (``MDF4.extend`` with a one-row record):
90-130 us a frame here, 55-65 times the candump writer (``bench/bus_log_writers.py``), which would make the
recorder the slowest participant of a lockstep run and take a third of a CPU or more in real time (~4 frames a
1 ms period). ``BlockMF4Writer`` keeps the file
python-can writes (the same channel groups, record layout, start time and save) and only gathers the data
frames (classic and FD) into one ``extend`` call per ``block_frames`` frames; remote and error frames, rare on
this bus, go through python-can's own path after the frames before them. ``can.MF4Reader`` and asammdf read
the result as any python-can MF4 log.

Unlike the text logs, an MF4 file is only complete once ``stop()`` has saved it: a recorder killed with
SIGKILL leaves no readable ``bus.mf4`` (the line-based ``bus.asc`` / ``bus.log`` stay readable to their last
line).

Importing this module gives python-can its MF4 classes back in a process that imported ``ecu.lean_can`` first
(``plant_hil.can_logs.enable_can_mf4``).
"""

from __future__ import annotations

from typing import Any

import can
import can.io.mf4 as can_mf4
import numpy as np
from can.util import channel2int, len2dlc

from plant_hil.can_logs import enable_can_mf4

#: Frames gathered per append: ~1 s of this bus (4 frames a 1 ms period), ~400 kB of records (104 B a frame).
BLOCK_FRAMES = 4096


enable_can_mf4()


class BlockMF4Writer(can_mf4.MF4Writer):
    """``can.MF4Writer`` that appends data frames in blocks of ``block_frames`` (see the module doc)."""

    def __init__(self, file: Any, block_frames: int = BLOCK_FRAMES, **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self._block_frames = block_frames
        self._pending: list[tuple[float, int, int, int, int, bytes, int, int, int, int]] = []

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_remote_frame or msg.is_error_frame:
            self._append_pending()  # in log order: the data frames before it first
            super().on_message_received(msg)
            return
        # MF4Writer's timestamp rule: a frame without one gets the latest time seen so far
        if msg.timestamp is None:
            timestamp = self.last_timestamp
        else:
            timestamp = msg.timestamp
            self.last_timestamp = max(self.last_timestamp, timestamp)
        fd = msg.is_fd
        self._pending.append((timestamp - self._start_time, channel2int(msg.channel) or 0, msg.arbitration_id,
                              int(msg.is_extended_id), len2dlc(msg.dlc) if fd else msg.dlc, bytes(msg.data),
                              0 if msg.is_rx else 1, int(fd), int(fd and msg.bitrate_switch),
                              int(fd and msg.error_state_indicator)))
        if len(self._pending) >= self._block_frames:
            self._append_pending()

    def _append_pending(self) -> None:
        rows = self._pending
        if not rows:
            return
        self._pending = []
        cols = list(zip(*rows))
        rec = np.zeros(len(rows), dtype=can_mf4.STD_DTYPE)
        rec["CAN_DataFrame.BusChannel"] = cols[1]
        rec["CAN_DataFrame.ID"] = cols[2]
        rec["CAN_DataFrame.IDE"] = cols[3]
        rec["CAN_DataFrame.DLC"] = cols[4]
        rec["CAN_DataFrame.DataLength"] = [len(d) for d in cols[5]]
        rec["CAN_DataFrame.DataBytes"] = np.frombuffer(b"".join(d.ljust(64, b"\0") for d in cols[5]),
                                                       dtype=np.uint8).reshape(len(rows), 64)
        rec["CAN_DataFrame.Dir"] = cols[6]
        rec["CAN_DataFrame.EDL"] = cols[7]
        rec["CAN_DataFrame.BRS"] = cols[8]
        rec["CAN_DataFrame.ESI"] = cols[9]
        self._mdf.extend(0, [(np.asarray(cols[0], dtype="<f8"), None), (rec, None)])

    def stop(self) -> None:
        self._append_pending()
        super().stop()
