"""The compiled kernel of ``ecu.xcp``, bit-identical to its Python reference in the folder above:

- ``dto_kernel.c``: one ODT's DTO (PID, timestamp, whole measurements converted and packed); its reference is the
  generated sampler code of ``ecu/xcp/daq_plan.py`` (tests/test_xcp_daq_plan.py).

setup.py builds it (``ecu.xcp._native.dto_kernel``) where a C compiler is found; the ``.pyi`` beside it is its type
stub. ``ecu.xcp.daq_plan`` imports it and generates the Python packing without it or with ``ABS_HIL_KERNELS=python``
(its ``KERNEL`` says which runs). Build outputs never enter git.
"""
