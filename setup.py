"""The compiled kernels, and the bus contract copied into the wheel. Everything else about the package is in
pyproject.toml.

Each kernel's C source is in a ``_native`` subpackage beside its Python reference (``KERNELS`` below).
``optional=True``: a machine without a C compiler still installs, and runs the Python step instead (the same
numbers, slower; ``KERNEL`` in ecu.comms.codec, ecu.comms.frame_time, ecu.rx_guard, ecu.core.controller,
ecu.core.lyapunov_switching, ecu.core.reference_speed, ecu.core.four_channel,
ecu.core.peak_seek, ecu.xcp.daq_plan, plant_hil.vehicle.model and plant_hil.vehicle.four_wheel says which one runs).
Contraction into fused multiply-adds is off, so each kernel stays bit-identical to its Python reference on targets
with FMA (aarch64).
"""

import glob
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

#: Package -> its compiled kernels: each is PACKAGE/_native/NAME.c, built as PACKAGE._native.NAME, beside the Python
#: reference in PACKAGE it is bit-identical to (the _native package's docstring names them).
KERNELS = {
    "ecu": ("rx_guard_kernel",),
    "ecu.comms": ("frame_kernel", "wire_kernel", "datagram_kernel"),
    "ecu.core": ("controller_kernel", "estimator_kernel", "reference_kernel", "four_channel_kernel",
                 "peak_seek_kernel"),
    "plant_hil.vehicle": ("quarter_car_kernel", "four_wheel_kernel"),
    "ecu.xcp": ("dto_kernel",),
}


def _kernel(package, name):
    native = f"{package.replace('.', '/')}/_native"
    return Extension(f"{package}._native.{name}", [f"{native}/{name}.c"], depends=sorted(glob.glob(f"{native}/*.h")),
                     extra_compile_args=_FLAGS, optional=True)


setup(cmdclass={"build_py": BuildPyWithContract},
      ext_modules=[_kernel(package, name) for package, names in KERNELS.items() for name in names])
