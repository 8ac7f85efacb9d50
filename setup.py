"""The compiled kernels. Everything else about the package is in pyproject.toml.

``optional=True``: a machine without a C compiler still installs, and runs the Python step instead (the same
numbers, slower; ``KERNEL`` in ecu.comms.codec, ecu.comms.frame_time, ecu.core.controller,
ecu.core.lyapunov_switching, ecu.core.reference_speed, ecu.core.four_channel,
ecu.core.peak_seek and plant_hil.vehicle.model says which one runs).
Contraction into fused multiply-adds is off, so each kernel stays bit-identical to its Python reference on targets
with FMA (aarch64).
"""

from setuptools import Extension, setup

_FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math"]

setup(ext_modules=[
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
