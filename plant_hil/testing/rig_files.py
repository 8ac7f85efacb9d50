"""The rig's TOML files (scenario and ECU calibration, written by ``plant_hil.sweep.toml_writer``) and merging
overrides."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from plant_hil.sweep.toml_writer import dumps as _dumps


def dumps(data: Mapping[str, Any]) -> str:
    """TOML text of a rig file; NaN and infinities are refused (the process reading it must get numbers)."""
    return _dumps(dict(data), finite=True)


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict:
    """``base`` with ``over`` laid on top: tables merge key by key, everything else is replaced."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out
