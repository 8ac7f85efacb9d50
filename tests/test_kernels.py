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


def test_each_compiled_kernel_is_the_native_module_beside_its_reference():
    """A kernel that runs is PACKAGE._native.NAME, built from the PACKAGE/_native/NAME.c next to the module that
    holds its Python reference (setup.py's KERNELS; the layout test checks the sources)."""
    from pathlib import Path

    from ecu import rx_guard
    from ecu.comms import codec, frame_time, unixbus_wire
    from ecu.core import controller, four_channel, lyapunov_switching, peak_seek, reference_speed
    from ecu.xcp import daq_plan
    from plant_hil.vehicle import four_wheel

    loaded = {(codec, "frame_kernel"): codec._frame_kernel, (rx_guard, "rx_guard_kernel"): rx_guard._kernel,
              (frame_time, "wire_kernel"): frame_time._wire_kernel,
              (controller, "controller_kernel"): controller._kernel,
              (lyapunov_switching, "estimator_kernel"): lyapunov_switching._kernel,
              (reference_speed, "reference_kernel"): reference_speed._kernel,
              (four_channel, "four_channel_kernel"): four_channel._kernel,
              (peak_seek, "peak_seek_kernel"): peak_seek._kernel, (model, "quarter_car_kernel"): model._kernel,
              (four_wheel, "four_wheel_kernel"): four_wheel._kernel, (daq_plan, "dto_kernel"): daq_plan._dto_kernel,
              (unixbus_wire, "datagram_kernel"): unixbus_wire._datagram_kernel}
    if any(k is None for k in loaded.values()):
        pytest.skip(f"the compiled kernels are not all built or in use here ({kernels()}, quarter car {model.KERNEL})")
    for (ref, name), kernel in loaded.items():
        assert kernel.__name__ == f"{ref.__package__}._native.{name}", (ref.__name__, kernel.__name__)
        assert Path(kernel.__file__).parent == Path(ref.__file__).parent / "_native", kernel.__file__
        assert (Path(ref.__file__).parent / "_native" / f"{name}.c").is_file(), name
