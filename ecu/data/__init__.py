"""Data the ECU is flashed with: the bus contract ``abs.dbc`` and the diagnostic description ``abs_diag.toml``.

Their one source is the repository's top-level ``dbc/`` folder; building the wheel copies them into this package
(``setup.py``'s ``build_py``), so an installed copy finds them through :mod:`importlib.resources`, and a source
checkout or an editable install (where this package is the source folder) finds them in ``dbc/``.
"""

from __future__ import annotations

import atexit
import contextlib
from importlib import resources
from pathlib import Path

#: The repository's ``dbc/`` folder, where a source checkout keeps the files (absent in an installed copy).
SOURCE_DIR = Path(__file__).resolve().parents[2] / "dbc"

_extracted = contextlib.ExitStack()
atexit.register(_extracted.close)


def data_path(name: str) -> Path:
    """Filesystem path of the packaged file ``name`` (e.g. ``"abs.dbc"``); the file may not exist (callers say
    so with what was expected). From a zip import the file is extracted for the life of the process."""
    res = resources.files(__name__).joinpath(name)
    if not res.is_file():  # a source tree: the one copy is in dbc/ beside the packages
        source = SOURCE_DIR / name
        if source.is_file():
            return source
    if isinstance(res, Path):
        return res
    return _extracted.enter_context(resources.as_file(res))


__all__ = ["data_path"]
