"""The names of the vehicle process's files, and where a reader finds them in a run folder.

The vehicle process (``abs-vehicle``) writes ``vehicle_report.json``, ``vehicle_trace.csv``, ``latency.npz`` and (real
time) ``vehicle_loop.npz`` into its ``--out``; a run puts them in ``RUN/vehicle/``. Folders written under the earlier
names (``RUN/plant/plant_report.json``, ...) are still read: a reader asks :func:`vehicle_file` or
:func:`process_file` and gets the file that is there.
"""

from __future__ import annotations

from pathlib import Path

#: The vehicle's subfolder of a run folder.
VEHICLE_DIR = "vehicle"
REPORT = "vehicle_report.json"
TRACE = "vehicle_trace.csv"
LOOP = "vehicle_loop.npz"
LATENCY = "latency.npz"

#: The earlier names, read when a folder has only them.
LEGACY_DIR = "plant"
LEGACY_NAMES = {REPORT: "plant_report.json", TRACE: "plant_trace.csv", LOOP: "plant_loop.npz", LATENCY: LATENCY}


def process_file(folder: str | Path, name: str) -> Path:
    """``name`` (one of REPORT, TRACE, LOOP, LATENCY) in a vehicle process's own ``--out`` folder: the file of that
    name, else the file of its earlier name if only that exists."""
    path = Path(folder) / name
    legacy = Path(folder) / LEGACY_NAMES.get(name, name)
    return legacy if not path.exists() and legacy.exists() else path


def vehicle_dir(run_dir: str | Path) -> Path:
    """The vehicle's folder of a run: ``RUN/vehicle``, else ``RUN/plant`` if only that exists."""
    path = Path(run_dir) / VEHICLE_DIR
    legacy = Path(run_dir) / LEGACY_DIR
    return legacy if not path.exists() and legacy.exists() else path


def vehicle_file(run_dir: str | Path, name: str) -> Path:
    """``name`` (one of REPORT, TRACE, LOOP, LATENCY) of a run's vehicle, under its current or its earlier name."""
    return process_file(vehicle_dir(run_dir), name)
