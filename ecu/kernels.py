"""Which compiled kernels this install runs (setup.py builds them where a C compiler is found; each is
bit-identical to its Python reference, so this changes the speed and never the numbers).

``ABS_HIL_KERNELS=python`` in the environment makes every process run the Python references (A/B runs,
bisecting a difference).
"""

from __future__ import annotations

from ecu import rx_guard
from ecu.comms import codec, frame_time, unixbus_wire
from ecu.core import controller, four_channel, lyapunov_switching, peak_seek, reference_speed
from ecu.xcp import daq_plan


def kernels() -> dict[str, str]:
    """Part -> "compiled" or "python": the codec's hot frames, the guarded receive check, the controller's
    one-shape update, the estimator, the four-channel ECU's logic, reference speed and peak seeking, the timed
    bus's per-frame bit count, the ``unixdgram`` datagram of a frame, the XCP DAQ lists' ODT packing."""
    return {"codec": codec.KERNEL, "rx_guard": rx_guard.KERNEL, "controller": controller.KERNEL,
            "estimator": lyapunov_switching.KERNEL,
            "four_channel": four_channel.KERNEL,
            "reference_speed": reference_speed.KERNEL, "peak_seek": peak_seek.KERNEL, "frame_time": frame_time.KERNEL,
            "datagram": unixbus_wire.KERNEL, "xcp_dto": daq_plan.KERNEL}
