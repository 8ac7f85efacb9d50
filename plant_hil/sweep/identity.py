"""A sweep point's identity: the SHA-256 of its resolved table, controller, link and the code that computes it.

The store resumes by this content hash, so a stored row is reused only for the same point computed by the same
code (``code_fingerprint``).
"""

from __future__ import annotations

import hashlib
import json

from plant_hil.vehicle.scenario import REPO_ROOT

#: version of the hashed document's layout: a change makes every stored row a different point
POINT_SCHEMA = 1

# What a point computes also depends on the code that computes it: the controller, the vehicle, the links.
_CODE_DIRS = ("ecu", "plant_hil")
_CODE_SKIP = ("plant_hil/cli/", "plant_hil/dashboard/", "plant_hil/jitter/", "plant_hil/faults/",
              "plant_hil/sweep/engine.py", "plant_hil/sweep/report.py", "plant_hil/sweep/store.py",
              "plant_hil/sweep/toml_writer.py", "plant_hil/sweep/spec.py",
              "plant_hil/sweep/identity.py")
_code: str | None = None


def code_fingerprint() -> str:
    """SHA-256 (16 hex digits) of the Python sources a point's numbers can depend on (``ecu/``, ``plant_hil/``
    without the CLI, dashboard and the sweep's own plumbing): stored rows of other code are never reused."""
    global _code
    if _code is None:
        h = hashlib.sha256()
        for d in _CODE_DIRS:
            for f in sorted((REPO_ROOT / d).rglob("*.py")):
                rel = f.relative_to(REPO_ROOT).as_posix()
                if rel.startswith(_CODE_SKIP):
                    continue
                h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
        _code = h.hexdigest()[:16]
    return _code


def point_hash(resolved: dict, link_faults: dict | None, controller: str, link: str) -> str:
    doc = {"schema": POINT_SCHEMA, "code": code_fingerprint(), "scenario": resolved, "link_faults": link_faults,
           "controller": controller, "link": link}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


__all__ = ["POINT_SCHEMA", "code_fingerprint", "point_hash"]
