"""The compiled kernels of ``ecu.core``, each bit-identical to its Python reference in the folder above:

- ``controller_kernel.c``: ``ecu/core/controller.py`` ``PyAbsController.update`` (one regressor shape; ACS and ACM
  "fixed"), tested by tests/test_controller_kernel.py.
- ``estimator_kernel.c``: ``ecu/core/lyapunov_switching.py`` ``PyParameterErrorEstimator``
  (tests/test_estimator_kernel.py).
- ``reference_kernel.c``: ``ecu/core/reference_speed.py`` ``PyReferenceSpeed.update`` (tests/test_reference_kernel.py).
- ``four_channel_kernel.c``: ``ecu/core/four_channel.py`` ``PyFourChannelAbs.update``
  (tests/test_four_channel_kernel.py).
- ``peak_seek_kernel.c``: ``ecu/core/peak_seek.py`` ``PyPeakSeek`` (tests/test_peak_seek_kernel.py).

The compiled estimator, controller, reference speed and peak seeking also export a C API (a capsule ``_C_API``,
declared in ``estimator_api.h``, ``controller_api.h``, ``reference_api.h``, ``peak_seek_api.h``): the controller
calls its estimator, and the four-channel logic its cores, reference speed and peak seeking, on C values through
it, without a Python call and the float objects of its arguments; one whose method or attribute a subclass or an
instance overrides is called through Python (the same floats, tests/test_four_channel_kernel.py,
tests/test_controller_kernel.py). The one check of that, shared by the callers, is ``api_guard.h``.
``four_channel_kernel.c`` is one static function per phase of the Python update, in its order; its state (the
object's C members, a period's working copy) is in ``four_channel_state.h``, its reads and writes of Python
objects in ``py_items.h``.

setup.py builds each (``ecu.core._native.<name>``) where a C compiler is found; the ``.pyi`` beside it is its type
stub. The Python module imports its kernel and runs its reference without it or with ``ABS_HIL_KERNELS=python``
(its ``KERNEL`` says which runs; ``ecu.kernels.kernels()`` lists them all). Build outputs never enter git.
"""
