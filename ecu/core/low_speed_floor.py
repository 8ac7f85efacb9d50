"""Low-speed pressure floor of the four-channel ABS (``ecu.core.four_channel``, step 10 of its module docstring).
Pure: numbers in, numbers out.

Below the controller's ``adaptation_min_speed_mps`` a core no longer adapts its mu-hat, and its slip feedback in
torque scales with the speed (the input gain r / (J v)): a core whose mu-hat a last slip swing pulled down settles
at a small slip with a pressure far below what the road takes (measured on wet: slip 0.02 at ~40 bar where the
regulated stop above held ~70 bar), and brakes the last metres at half the road's force.  So each wheel in ABS
learns its command above that speed (an exponential mean over ``low_speed_floor_s``), and below it gets at least
``low_speed_floor_frac`` of that mean (at most the driver's pressure): a share below the regulated pressure keeps
the wheel on the stable side of the peak.  The floor lets go of a wheel (until it is above the speed again) when
its slip passes ``low_speed_floor_release_slip`` or its circumferential deceleration the -a threshold
(``activate_decel_mps2``): the wheel is heading to a lock and its core's own command returns.  Not on the
re-anchored wheel (its pressure is the reference's) nor on a wheel out of ABS.
"""

from __future__ import annotations

from collections.abc import Sequence

from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig


class LowSpeedFloor:
    """The low-speed floor step of :class:`ecu.core.four_channel.PyFourChannelAbs` (its state is that object's;
    four_channel_kernel.c does the same operations)."""

    _idle: float

    def _floor_init(self, c: FourChannelConfig, controller: ControllerConfig) -> None:
        self._floor_v = controller.adaptation_min_speed_mps
        self._floor_frac = c.low_speed_floor_frac
        self._floor_k = c.period_s / c.low_speed_floor_s
        self._floor_n_min = max(1, int(round(c.low_speed_floor_s / c.period_s)))
        self._floor_slip = c.low_speed_floor_release_slip
        self._floor_mean = [0.0] * 4  # the wheel's exponential mean command above the speed (bar)
        self._floor_n = [0] * 4  # periods in that mean
        self._floor_off = [False] * 4  # the floor let go of the wheel (until it is above the speed again)

    def _floor_reset(self) -> None:
        for i in range(4):
            self._floor_mean[i] = 0.0
            self._floor_n[i] = 0
            self._floor_off[i] = False

    def _floor(self, out: list[float], pedal: float, v_ref: float, active: Sequence[bool],
               slips: Sequence[float], w_acc: Sequence[float], on_decel: float, aw: int) -> None:
        """Each wheel's pressure at least its floor below the speed (module docstring)."""
        mean, n, off = self._floor_mean, self._floor_n, self._floor_off
        k = self._floor_k
        for i in range(4):
            if not active[i] or pedal <= self._idle or i == aw:
                mean[i] = 0.0
                n[i] = 0
                off[i] = False
            elif v_ref >= self._floor_v:
                mean[i] = out[i] if n[i] == 0 else mean[i] + k * (out[i] - mean[i])
                n[i] += 1
                off[i] = False
            elif n[i] >= self._floor_n_min and not off[i]:
                if slips[i] > self._floor_slip or w_acc[i] < on_decel:
                    off[i] = True
                else:
                    f = self._floor_frac * mean[i]
                    if f > pedal:
                        f = pedal
                    if out[i] < f:
                        out[i] = f
