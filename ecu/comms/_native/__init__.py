"""The compiled kernels of ``ecu.comms``, each bit-identical to its Python reference in the folder above:

- ``frame_kernel.c``: the C codec of the hot frames; its reference is the generated functions of
  ``ecu/comms/compiled.py`` that ``ecu/comms/codec.py`` runs without it (tests/test_frame_kernel.py).
- ``wire_kernel.c``: a Classical frame's length on the wire; its reference is ``ecu/comms/frame_time.py``
  ``frame_bits`` (tests/test_timed_bus.py).
- ``datagram_kernel.c``: a frame's ``unixdgram`` datagram (header and data); its reference is
  ``ecu/comms/unixbus_wire.py`` ``frame_datagram_py`` (tests/test_unixbus_wire.py).

setup.py builds each (``ecu.comms._native.<name>``) where a C compiler is found; the ``.pyi`` beside it is its type
stub. The Python module imports its kernel and runs its reference without it or with ``ABS_HIL_KERNELS=python``
(its ``KERNEL`` says which runs). Build outputs never enter git.
"""
