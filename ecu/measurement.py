"""The ECU's own measurement of each cycle (what an XCP DAQ list would give), preallocated; dumped after a run, and
with ``stream_path`` mapped to a file as it is recorded, so that a killed ECU leaves its trace to its last cycle."""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING, Any

import numpy as np

from ecu.core.controller import AbsController

if TYPE_CHECKING:
    import os


def ecu_columns(n_models: int) -> list[str]:
    """Columns the ECU records per cycle; names shared with trace.csv."""
    return (["time_s", "slip_ecu", "mu_hat", "theta_ls", "V_adaptive"]
            + [f"V_model_{i}" for i in range(1, n_models + 1)]
            + ["active_model", "torque_cmd_nm", "u_a_nm", "u_s_nm", "ecu_mode_internal"]
            + EXTRA_COLUMNS)


# What the switch saw: the controller's slip target, the surface (shape) in force, whether (42) was allowed to act
# (trusted data), the LS misfit and bias bound of that shape, and the modelled applied torque.
EXTRA_COLUMNS = ["slip_target", "surface", "ls_trusted", "ls_spread", "ls_bias", "torque_est_nm"]


#: Columns the stream holds beyond ``ecu_columns``: the switch of that cycle (0 = none) and its delta V.
STREAM_EXTRA = ["switched_to", "switch_delta_v"]
_MAGIC = b"ABSECUTRACE1\n"
_HEADER_BYTES = 4096  # magic, JSON header, then the row count (int64) at _COUNT_AT; rows from _HEADER_BYTES
_COUNT_AT = _HEADER_BYTES - 8


class EcuTrace:
    """Per-cycle controller state in a preallocated row-major float64 buffer (``capacity`` cycles at most).

    ``stream_path``: the buffer is a shared memory map of that file, so every recorded cycle is in the page
    cache the moment it is written -- no syscall in the loop, and the file survives ``kill -9`` of the ECU
    readable up to its last cycle (``read_stream``). The row count is stored after the row it counts.
    """

    def __init__(self, n_models: int, capacity: int, stream_path: str | os.PathLike[str] | None = None,
                 populate_rows: int = 40_000) -> None:
        self.names = ecu_columns(n_models)
        self.capacity = capacity
        self._ncol = ncol = len(self.names) + len(STREAM_EXTRA)
        self._n_v = n_models + 1
        self.n = 0
        self.switch_events: list[dict[str, Any]] = []
        self._last_model = 0
        self.stream_path = stream_path
        self._mm = None
        # One row is written by one call (the columns in ecu_columns + STREAM_EXTRA order), not per column: the
        # compiled controller's trace_row, else (the Python controller) one struct pack.
        self._pack_row = struct.Struct(f"={ncol}d").pack_into
        self._row_bytes = 8 * ncol
        if stream_path is None:
            self._bytes = memoryview(bytearray(8 * ncol * capacity))
            self._rows = self._bytes.cast("d")
            self._count = memoryview(bytearray(8)).cast("q")
        else:
            import json
            import mmap
            import os

            header = json.dumps({"columns": self.names + STREAM_EXTRA, "capacity": capacity}).encode()
            if len(_MAGIC) + len(header) + 1 > _COUNT_AT:
                raise ValueError(f"trace stream header too long ({len(header)} bytes)")
            size = _HEADER_BYTES + 8 * ncol * capacity
            fd = os.open(stream_path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                os.ftruncate(fd, size)  # sparse; the first populate_rows rows' pages are faulted in below
                os.pwrite(fd, _MAGIC + header + b"\n", 0)
                self._mm = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
            finally:
                os.close(fd)
            _populate_for_writing(self._mm, min(size, _HEADER_BYTES + 8 * ncol * max(0, populate_rows)))
            view = memoryview(self._mm)
            self._count = view[_COUNT_AT:_HEADER_BYTES].cast("q")
            self._bytes = view[_HEADER_BYTES:]
            self._rows = self._bytes.cast("d")

    def record(self, time_s: float, ctrl: AbsController) -> None:
        """Append one cycle (no-op once full, so a long run never grows memory in the loop)."""
        k = self.n
        if k >= self.capacity:
            return
        row = getattr(ctrl, "trace_row", None)  # the compiled controller writes its row itself (controller_kernel.c)
        if row is not None:
            to = row(self._bytes, k * self._row_bytes, time_s, self._n_v)
            if to >= 0:
                if to:
                    self._switch_event(time_s, to, ctrl.switch_delta_v)
                self.n = k + 1
                self._count[0] = k + 1  # after the row: a reader never sees a row that is not complete
                return
        self._pack_python(k, time_s, ctrl)

    def _switch_event(self, time_s: float, to: int, dv: float) -> None:
        self.switch_events.append({"time_s": time_s, "from": self._last_model, "to": to, "delta_v": dv})
        self._last_model = to

    def _pack_python(self, k: int, time_s: float, ctrl: AbsController) -> None:
        """``record``'s row packed here, attribute by attribute (the Python controller, or a bank size other than
        the trace's)."""
        ve = ctrl.v_est
        to = ctrl.switched_to
        if to:
            dv = ctrl.switch_delta_v
            self._switch_event(time_s, to, dv)
        else:
            dv = 0.0
        if len(ve) == self._n_v:
            self._pack_row(self._bytes, k * self._row_bytes, time_s, ctrl.slip, ctrl.mu_hat, ctrl.theta_ls, *ve,
                           ctrl.active_model, ctrl.torque_cmd_nm, ctrl.u_a, ctrl.u_s, float(ctrl.mode),
                           ctrl.slip_target, ctrl.shape, 1.0 if ctrl.ls_trusted else 0.0, ctrl.ls_spread,
                           ctrl.ls_bias, ctrl.torque_est_nm, to, dv)
        else:  # a controller with another bank size than the trace was made for: as many V as columns
            vv = (list(ve) + [float("nan")] * self._n_v)[:self._n_v]
            self._pack_row(self._bytes, k * self._row_bytes, time_s, ctrl.slip, ctrl.mu_hat, ctrl.theta_ls, *vv,
                           ctrl.active_model, ctrl.torque_cmd_nm, ctrl.u_a, ctrl.u_s, float(ctrl.mode),
                           ctrl.slip_target, ctrl.shape, 1.0 if ctrl.ls_trusted else 0.0, ctrl.ls_spread,
                           ctrl.ls_bias, ctrl.torque_est_nm, to, dv)
        self.n = k + 1
        self._count[0] = k + 1  # after the row: a reader never sees a row that is not complete

    def columns(self) -> dict[str, np.ndarray]:
        """The recorded cycles as numpy arrays by column name (``ecu_columns``)."""
        # numpy's stubs take memoryview[int] only; a "d"-cast memoryview is the same buffer protocol
        a = np.frombuffer(self._rows, dtype=np.float64,  # type: ignore[arg-type]
                          count=self.n * self._ncol).reshape(self.n, self._ncol)
        return {name: a[:, i].copy() for i, name in enumerate(self.names)}

    def close(self) -> None:
        """Clean exit: unmap the stream and cut the file to the rows recorded (it was sized for ``capacity``,
        sparse). The trace is then no longer recorded; ``columns()`` must come before."""
        if self._mm is not None:
            import os

            self._count.release()
            self._rows.release()
            self._bytes.release()
            self._mm.flush()
            self._mm.close()
            self._mm = None
            assert self.stream_path is not None  # a stream is mapped only with a path
            os.truncate(self.stream_path, _HEADER_BYTES + 8 * self._ncol * self.n)


#: Linux 5.14+ madvise: fault every page of the range in, writable (Python 3.11's mmap lacks the name).
_MADV_POPULATE_WRITE = 23


def _populate_for_writing(mm: Any, size: int) -> None:
    """Take the first-write page faults of the first ``size`` bytes of a shared file mapping now, not in the loop.

    A page of a file mapping is mapped read-only until its first write, which faults (the filesystem allocates
    and marks it dirty): measured in the real-time ECU on this VM as one ``record`` of 20-40 us every 23 rows
    (176-byte rows, 4 KiB pages), 4 % of the cycles. mlockall does not help: it maps file pages for reading.
    A populated page stays writable until the kernel writes it back (dirty_expire_centisecs, 30 s by default)
    and write-protects it again, so populating more than ~30 s of rows would only cost memory and disk: the
    caller bounds ``size`` (``populate_rows``, 40 s at 1 kHz, 7 MB) and rows after that fault as before.
    """
    import errno
    import mmap
    import sys

    if sys.platform.startswith("linux"):
        try:
            mm.madvise(getattr(mmap, "MADV_POPULATE_WRITE", _MADV_POPULATE_WRITE), 0, size)
            return
        except OSError as exc:
            if exc.errno != errno.EINVAL:  # EINVAL: a kernel older than 5.14 (else: no room, ... say so)
                raise
    page = mmap.PAGESIZE
    view = memoryview(mm)
    try:
        for off in range(_HEADER_BYTES, size, page):
            view[off] = 0  # the stream is zeros beyond the header: the same byte, now writable
    finally:
        view.release()


def anonymous_buffer(size: int, populate: int) -> Any:
    """A zeroed anonymous memory map of ``size`` bytes for a preallocated record, on 4 KiB pages, its first
    ``populate`` bytes faulted in now.

    Where transparent huge pages serve a buffer (THP "always", or "madvise", as on this VM, for numpy's large
    arrays, which numpy advises for huge pages), the first write into each fresh 2 MiB has the kernel zero a whole
    huge page in the cycle: measured 2.4-3.7 ms in the four-wheel ECU's trace (``np.empty``), once every 5243 rows
    of 400 bytes, each such cycle leaving sensor frames unanswered. ``MADV_NOHUGEPAGE`` keeps the rows beyond
    ``populate`` on small pages (a first write there costs about a microsecond)."""
    import errno
    import mmap

    mm = mmap.mmap(-1, max(size, mmap.PAGESIZE))
    if hasattr(mmap, "MADV_NOHUGEPAGE"):
        mm.madvise(mmap.MADV_NOHUGEPAGE)
    n = min(size, populate)
    if n > 0:
        try:
            mm.madvise(getattr(mmap, "MADV_POPULATE_WRITE", _MADV_POPULATE_WRITE), 0, n)
        except OSError as exc:
            if exc.errno != errno.EINVAL:  # EINVAL: a kernel older than 5.14: touch each page instead
                raise
            view = memoryview(mm)
            for off in range(0, n, mmap.PAGESIZE):
                view[off] = 0
            view.release()
    return mm


def read_stream(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """Read an ECU trace stream (``EcuTrace(stream_path=...)``), complete or cut short by ``kill -9``.

    Returns the ``ecu_columns`` by name (rows up to the last one recorded) and the switch events in the form of
    ``EcuTrace.switch_events``.
    """
    import json

    with open(path, "rb") as fh:
        head = fh.read(_HEADER_BYTES)
        if not head.startswith(_MAGIC) or len(head) < _HEADER_BYTES:
            raise ValueError(f"{path}: not an ECU trace stream (magic {_MAGIC!r} expected)")
        meta = json.loads(head[len(_MAGIC):head.index(b"\n", len(_MAGIC))])
        names = meta["columns"]
        n = int(np.frombuffer(head[_COUNT_AT:_HEADER_BYTES], dtype=np.int64)[0])
        n = max(0, min(n, meta["capacity"]))
        data = np.frombuffer(fh.read(8 * len(names) * n), dtype=np.float64)
    n = len(data) // len(names)
    a = data[:n * len(names)].reshape(n, len(names))
    cols = {name: a[:, i].copy() for i, name in enumerate(names)}
    events, last = [], 0
    to, dv = cols.pop("switched_to"), cols.pop("switch_delta_v")
    for i in np.nonzero(to)[0]:
        events.append({"time_s": float(cols["time_s"][i]), "from": last, "to": int(to[i]), "delta_v": float(dv[i])})
        last = int(to[i])
    return cols, events


def write_columns_csv(path: str | os.PathLike[str], columns: dict[str, np.ndarray]) -> None:
    """Write columns as CSV with a header (full float precision)."""
    import csv

    names = list(columns)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        w.writerows(zip(*(columns[n].tolist() for n in names)))
