"""A small TOML writer for the files the rig hands to its processes (scenario and ECU calibration).

Only what those files hold: tables, arrays of tables, strings, booleans, numbers and arrays of them.
"""

from __future__ import annotations

import json
import math
from typing import Any, Mapping


def _value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{where}: {v!r} cannot be written to a rig file")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x, where) for x in v) + "]"
    raise TypeError(f"{where}: cannot write {type(v).__name__} {v!r} to TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and bool(v) and all(isinstance(x, Mapping) for x in v)


def dumps(data: Mapping[str, Any]) -> str:
    lines: list[str] = []

    def table(d: Mapping[str, Any], prefix: str) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, Mapping) and not _is_table_array(v)]
        for k, v in scalars:
            lines.append(f"{k} = {_value(v, prefix + k)}")
        for k, v in d.items():
            if isinstance(v, Mapping):
                lines.append("")
                lines.append(f"[{prefix}{k}]")
                table(v, f"{prefix}{k}.")
            elif _is_table_array(v):
                for item in v:
                    lines.append("")
                    lines.append(f"[[{prefix}{k}]]")
                    table(item, f"{prefix}{k}.")

    table(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict:
    """``base`` with ``over`` laid on top: tables merge key by key, everything else is replaced."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out
