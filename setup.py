"""The compiled kernels, and the bus contract copied into the wheel. Everything else about the package is in
pyproject.toml.

``optional=True``: a machine without a C compiler still installs, and runs the Python step instead (the same
numbers, slower; ``KERNEL`` in ecu.comms.codec, ecu.comms.frame_time, ecu.core.controller,
ecu.core.lyapunov_switching, ecu.core.reference_speed, ecu.core.four_channel,
ecu.core.peak_seek and plant_hil.vehicle.model says which one runs).
Contraction into fused multiply-adds is off, so each kernel stays bit-identical to its Python reference on targets
with FMA (aarch64).
"""

import shutil
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_py import build_py

#: The one source of the bus contract and the diagnostic description; the wheel carries them as ecu/data/*
#: (found there by ecu.data.data_path through importlib.resources).
CONTRACT = Path(__file__).resolve().parent / "dbc"
CONTRACT_FILES = ("abs.dbc", "abs_diag.toml")


class BuildPyWithContract(build_py):
    """build_py, then dbc/'s files into the built ecu/data package."""

    def run(self):
        super().run()
        target = Path(self.build_lib) / "ecu" / "data"
        target.mkdir(parents=True, exist_ok=True)
        for name in CONTRACT_FILES:
            shutil.copyfile(CONTRACT / name, target / name)

_FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]

setup(cmdclass={"build_py": BuildPyWithContract}, ext_modules=[
    Extension("ecu.comms.frame_kernel", ["ecu/comms/frame_kernel.c"], extra_compile_args=_FLAGS, optional=True),
    Extension("ecu.comms.wire_kernel", ["ecu/comms/wire_kernel.c"], extra_compile_args=_FLAGS, optional=True),
    Extension("ecu.core.controller_kernel", ["ecu/core/controller_kernel.c"], extra_compile_args=_FLAGS,
              optional=True),
    Extension("ecu.core.estimator_kernel", ["ecu/core/estimator_kernel.c"], extra_compile_args=_FLAGS, optional=True),
    Extension("ecu.core.reference_kernel", ["ecu/core/reference_kernel.c"], extra_compile_args=_FLAGS, optional=True),
    Extension("ecu.core.four_channel_kernel", ["ecu/core/four_channel_kernel.c"], extra_compile_args=_FLAGS,
              optional=True),
    Extension("ecu.core.peak_seek_kernel", ["ecu/core/peak_seek_kernel.c"], extra_compile_args=_FLAGS, optional=True),
    Extension("plant_hil.vehicle.quarter_car_kernel", ["plant_hil/vehicle/quarter_car_kernel.c"],
              extra_compile_args=_FLAGS, optional=True),
    Extension("plant_hil.vehicle.four_wheel_kernel", ["plant_hil/vehicle/four_wheel_kernel.c"],
              extra_compile_args=_FLAGS, optional=True),
])
