"""Named, unit-carrying channels as ASAM MDF 4 (``.mf4``) through asammdf: written and read back.

``write_mf4_channels(path, time_s, {name: (values, unit)}, comment)`` writes one channel group on one time base
(the master channel ``time``, s); ``write_mf4_groups`` several, each on its own time base (e.g. one group per
DAQ event). Values are stored in their own dtype (a float64 column stays float64: read back, it is the same
float); NaN is kept. ``read_mf4_channels`` gives a group back as (time_s, {name: (values, unit)}).

The run's trace as MF4 (``trace_units`` names the unit of a trace column; ``write_trace_mf4``) is what ``abs-hil
run --trace-format mf4`` writes and ``abs-hil view`` opens.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ecu.errors import AbsHilError

#: The unit suffixes of the project's column names (CONVENTIONS.md: units in names, SI) -> the unit string the
#: MF4 channel carries. A four-wheel column may end in a wheel (``_fl`` ... ``_rr``) after its unit.
UNIT_SUFFIXES: dict[str, str] = {
    "s": "s", "ms": "ms", "us": "us", "ns": "ns",
    "m": "m", "mps": "m/s", "mps2": "m/s^2",
    "rad": "rad", "radps": "rad/s",
    "nm": "Nm", "n": "N", "bar": "bar", "kg": "kg", "pa": "Pa",
}
_WHEEL_TAG = re.compile(r"_(fl|fr|rl|rr)$")


class Mf4Error(AbsHilError, ValueError):
    """An MF4 file that is not what is asked for (no such group, a trace without its channels), or channels
    that cannot be written (lengths that differ from their time base)."""


@dataclass
class Mf4Group:
    """One channel group: channels on one time base (s), with a name and a comment."""

    time_s: np.ndarray
    columns: Mapping[str, tuple[np.ndarray, str]]  # name -> (values, unit)
    name: str = ""
    comment: str = ""
    channel_comments: Mapping[str, str] = field(default_factory=dict)


def trace_unit(column: str) -> str:
    """The unit of a trace column from its name's unit suffix (``torque_cmd_nm`` -> ``Nm``,
    ``wheel_pressure_bar_fl`` -> ``bar``); "" for a column without one (slip, friction, flags, modes)."""
    base = _WHEEL_TAG.sub("", column)
    suffix = base.rsplit("_", 1)[-1].lower() if "_" in base else ""
    return UNIT_SUFFIXES.get(suffix, "")


def write_mf4_groups(path: str | os.PathLike[str], groups: list[Mf4Group], comment: str = "") -> Path:
    """Write ``groups`` as an MF4 4.10 file (deflate-compressed, transposed); ``comment``: the file's (header)
    comment, e.g. what wrote it from what. Returns the path."""
    from asammdf import MDF, Signal

    path = Path(path)
    mdf = MDF(version="4.10")
    try:
        mdf.header.comment = comment
        for g in groups:
            time_s = np.asarray(g.time_s, dtype=np.float64)
            signals = []
            for name, (values, unit) in g.columns.items():
                values = np.asarray(values)
                if values.shape != time_s.shape:
                    raise Mf4Error(f"{path}: channel {name!r} has {values.shape} values, its time base "
                                   f"{time_s.shape}")
                signals.append(Signal(samples=values, timestamps=time_s, name=name, unit=unit,
                                      comment=g.channel_comments.get(name, "")))
            mdf.append(signals, acq_name=g.name or None, comment=g.comment, common_timebase=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        mdf.save(path, overwrite=True, compression=2)
    finally:
        mdf.close()
    return path


def write_mf4_channels(path: str | os.PathLike[str], time_s: np.ndarray,
                       columns: Mapping[str, tuple[np.ndarray, str]], comment: str = "",
                       group_name: str = "") -> Path:
    """One group of channels on one time base: ``columns`` name -> (values, unit), ``time_s`` [s] the master.
    ``comment`` goes to the file and the group. Returns the path."""
    return write_mf4_groups(path, [Mf4Group(time_s, columns, group_name, comment)], comment)


def read_mf4_channels(path: str | os.PathLike[str],
                      group: int = 0) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, str]]]:
    """Group ``group`` of an MF4 file: (time_s [s], {channel: (values, unit)}) in the file's channel order."""
    from asammdf import MDF

    path = Path(path)
    mdf = MDF(path)
    try:
        if not 0 <= group < len(mdf.groups):
            raise Mf4Error(f"{path}: no channel group {group} (it has {len(mdf.groups)})")
        master = mdf.masters_db.get(group)
        names = [(i, ch.name) for i, ch in enumerate(mdf.groups[group].channels) if i != master]
        time_s = np.asarray(mdf.get_master(group), dtype=np.float64)
        sigs = mdf.select([(name, group, index) for index, name in names])
        out = {name: (np.asarray(sig.samples).copy(), str(sig.unit or "")) for (_, name), sig in zip(names, sigs)}
        return time_s.copy(), out
    finally:
        mdf.close()


def write_trace_mf4(path: str | os.PathLike[str], trace: Mapping[str, np.ndarray], comment: str) -> Path:
    """The run's trace (columns by name, ``time_s`` first, as trace.csv) as MF4: ``time_s`` the master channel
    ``time`` [s], every other column a channel of its name with ``trace_unit``'s unit."""
    if "time_s" not in trace:
        raise Mf4Error(f"{path}: a trace needs its time_s column")
    cols = {name: (np.asarray(v), trace_unit(name)) for name, v in trace.items() if name != "time_s"}
    return write_mf4_channels(path, np.asarray(trace["time_s"]), cols, comment, group_name="trace")


def read_trace_mf4(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """A trace.mf4 as trace.csv's columns: ``time_s`` first, then every channel by name, as float64."""
    time_s, cols = read_mf4_channels(path)
    return {"time_s": time_s, **{n: np.asarray(v, dtype=np.float64) for n, (v, _) in cols.items()}}
