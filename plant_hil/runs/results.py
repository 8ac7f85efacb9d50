"""Writing and reading a run folder: summary.json, trace.csv / trace.mf4 (same layout for offline and bus runs)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np


def _jsonable(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    return obj


def write_summary(out_dir: Path, summary: dict, name: str = "summary.json") -> Path:
    """Write ``summary`` as JSON (non-finite floats become null); returns the path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    path.write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    return path


def read_summary(run_dir: Path) -> dict:
    """Load DIR/summary.json."""
    return json.loads((Path(run_dir) / "summary.json").read_text())


def write_trace(out_dir: Path, trace: dict[str, np.ndarray], name: str = "trace.csv") -> Path:
    """Write the per-period trace as CSV with a header row; floats at full precision (repr)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / name
    names = list(trace)
    cols = [trace[n].tolist() for n in names]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        w.writerows(zip(*cols))
    return path


def write_traces(out_dir: Path, trace: dict[str, np.ndarray], trace_format: str = "csv", comment: str = "") -> list[Path]:
    """The trace in ``trace_format``: ``csv`` (trace.csv), ``mf4`` (trace.mf4: named channels with their units,
    ``plant_hil.runs.mf4``; ``comment`` says where it comes from) or ``both``. Returns the paths written."""
    if trace_format not in ("csv", "mf4", "both"):
        raise ValueError(f"trace format: csv, mf4 or both, got {trace_format!r}")
    paths = [write_trace(out_dir, trace)] if trace_format in ("csv", "both") else []
    if trace_format in ("mf4", "both"):
        from plant_hil.runs.mf4 import write_trace_mf4  # asammdf: imported only here

        paths.append(write_trace_mf4(Path(out_dir) / "trace.mf4", trace, comment))
    return paths


def read_trace(run_dir: Path, name: str = "trace.csv") -> dict[str, np.ndarray]:
    """Load DIR/trace.csv into float arrays by column name (empty cells -> NaN)."""
    path = Path(run_dir) / name
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    data = np.array([[float(x) if x not in ("", "nan") else math.nan for x in row] for row in body],
                    dtype=np.float64).reshape(len(body), len(header))
    return {h: data[:, i].copy() for i, h in enumerate(header)}
