"""The compiled kernels of the vehicle, each bit-identical to its Python reference in the folder above:

- ``quarter_car_kernel.c``: the quarter car's period step; its reference is ``plant_hil/vehicle/model.py``
  ``PyQuarterCarState.advance`` (tests/test_model_inlined.py).
- ``four_wheel_kernel.c``: the four-wheel vehicle's substep loop; its reference is
  ``plant_hil/vehicle/four_wheel_step.py`` ``integrate_py`` (tests/test_four_wheel_vehicle.py).

setup.py builds each (``plant_hil.vehicle._native.<name>``) where a C compiler is found. The Python module imports
its kernel and runs its reference without it or with ``ABS_HIL_KERNELS=python`` (its ``KERNEL`` says which runs).
Build outputs never enter git.
"""
