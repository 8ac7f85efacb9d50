"""The compiled kernels change the speed, never the numbers: a two-process lockstep paper run with every process
on the Python references (ABS_HIL_KERNELS=python) writes the very same trace, ECU trace and stop as one on the
compiled kernels, and each run reports what it ran (summary.json ``kernels``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from ecu.kernels import kernels
from plant_hil.vehicle import model


def _run(tmp_path, name: str, env_kernels: str | None) -> tuple[dict, bytes, bytes]:
    env = {k: v for k, v in os.environ.items() if k != "ABS_HIL_KERNELS"}
    if env_kernels is not None:
        env["ABS_HIL_KERNELS"] = env_kernels
    out = tmp_path / name
    subprocess.run([sys.executable, "-m", "plant_hil.cli.main", "run", "paper", "--lockstep", "--no-figures",
                    "--out", str(out)], check=True, env=env, timeout=300, capture_output=True)
    return (json.loads((out / "summary.json").read_text()), (out / "trace.csv").read_bytes(),
            (out / "ecu" / "ecu_trace.csv").read_bytes())


def test_python_references_and_compiled_kernels_give_the_same_run(tmp_path):
    if "python" in kernels().values() or model.KERNEL == "python":
        pytest.skip(f"the compiled kernels are not all built here ({kernels()}, quarter car {model.KERNEL})")
    s_c, trace_c, ecu_c = _run(tmp_path, "compiled", None)
    s_p, trace_p, ecu_p = _run(tmp_path, "python", "python")
    assert set(s_c["kernels"]["ecu"].values()) == {"compiled"} == set(s_c["kernels"]["vehicle"].values())
    assert set(s_p["kernels"]["ecu"].values()) == {"python"} == set(s_p["kernels"]["vehicle"].values())
    assert trace_c == trace_p and ecu_c == ecu_p
    for key in ("iae", "stop_time_s", "stop_distance_m", "steps", "switches", "fallback_periods"):
        assert s_c[key] == s_p[key], key
