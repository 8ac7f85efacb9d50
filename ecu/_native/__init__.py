"""The compiled kernels of ``ecu``'s own modules, each bit-identical to its Python reference in the folder above:

- ``rx_guard_kernel.c``: the guarded receive check (alive-counter tracker, decode order, plausibility hook,
  counting); its reference is ``ecu/rx_guard.py`` (tests/test_rx_guard_kernel.py).

setup.py builds each (``ecu._native.<name>``) where a C compiler is found; the ``.pyi`` beside it is its type
stub. The Python module imports its kernel and runs its reference without it or with ``ABS_HIL_KERNELS=python``
(its ``KERNEL`` says which runs). Build outputs never enter git.
"""
