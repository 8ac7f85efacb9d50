"""A small TOML writer for scenario tables (nested tables, arrays of tables, scalars, arrays of scalars).

Floats are written with ``repr`` (shortest round-trip form), so a table written here and read back with tomllib
gives the same numbers bit for bit: a written-out sweep point replays exactly.
"""

from __future__ import annotations

import json
import math
from typing import Any


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if v != v else ("inf" if v > 0 else "-inf")
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string: JSON's escapes are a subset of TOML's
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as a TOML value")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def dumps(table: dict, header: str = "", *, finite: bool = False) -> str:
    """TOML text of ``table`` (None values are left out: TOML has no null, the defaults apply).

    ``finite``: refuse NaN and infinities (ValueError naming the key) instead of writing them, for files whose
    reader must not be handed one (a scenario or calibration a process loads)."""
    if finite:
        _check_finite(table, "")
    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []
    _emit(table, [], lines)
    return "\n".join(lines).strip("\n") + "\n"


def _check_finite(v: Any, where: str) -> None:
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{where or 'value'}: {v!r} cannot be written to this TOML file")
    if isinstance(v, dict):
        for k, x in v.items():
            _check_finite(x, f"{where}.{k}" if where else str(k))
    elif isinstance(v, (list, tuple)):
        for i, x in enumerate(v):
            _check_finite(x, f"{where}[{i}]")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and bool(v) and all(isinstance(x, dict) for x in v)


def _emit(table: dict, prefix: list[str], lines: list[str]) -> None:
    for k, v in table.items():
        if v is None or isinstance(v, dict) or _is_table_array(v):
            continue
        lines.append(f"{_key(k)} = {_scalar(v)}")
    for k, v in table.items():
        path = prefix + [_key(k)]
        if isinstance(v, dict):
            lines += ["", f"[{'.'.join(path)}]"]
            _emit(v, path, lines)
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{'.'.join(path)}]]"]
                _emit(item, path, lines)
