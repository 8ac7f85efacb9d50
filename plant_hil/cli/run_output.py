"""Shared by the offline CLI commands: the output folder checked before a run, and the stop line of a report."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def check_out_dir(out: Path) -> str | None:
    """None if ``out`` can be created and written; else what is wrong (for an exit-2 message before the run)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        return f"--out {out}: exists and is not a folder"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"--out {out}: cannot create the folder ({exc.strerror or exc})"
    try:
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-check-"):
            pass
    except OSError as exc:
        return f"--out {out}: folder is not writable ({exc.strerror or exc})"
    if not os.access(out, os.W_OK):
        return f"--out {out}: folder is not writable"
    return None


def stop_text(summary: dict) -> str:
    """'stop 4.711 s, 157.53 m = 1.0067 x the physical limit 156.48 m' (or 'did not stop within ...')."""
    lim = summary.get("limit_stop_distance_m")
    lim_txt = f"physical limit {lim:.2f} m" if lim is not None else "physical limit n/a"
    if summary.get("stop_distance_m") is None:
        return f"did not stop within max_time_s ({lim_txt})"
    ratio = summary.get("stop_distance_ratio_to_limit")
    return (f"stop {summary['stop_time_s']:.3f} s, {summary['stop_distance_m']:.2f} m"
            + (f" = {ratio:.4f} x the {lim_txt}" if ratio is not None else f" ({lim_txt})") + apply_text(summary))


def apply_text(summary: dict) -> str:
    """'; 1.0091 x the limit with the driver's pressure build-up 92.56 m' where a four-wheel summary has it
    (plant_hil.vehicle.apply_limit4w: the ABS's own share of the distance)."""
    r, a = summary.get("ratio_to_apply_limit"), summary.get("apply_limit_stop_m")
    return "" if r is None or a is None else f" ({r:.4f} x the limit with the driver's pressure build-up {a:.2f} m)"


def dist_text(d: float | None) -> str:
    """A stopping distance for a table: metres, or 'no stop'."""
    return "no stop" if d is None else f"{d:.2f} m"
