"""Input supervision of the four-channel ABS (``ecu.core.four_channel``, step 1 of its module docstring).
Pure: numbers in, numbers out.

Two faults of a wheel's input differ in what they mean and how long they last:

* **Sensor lost** (``sensor_fault[i]``, latched until ``reset``, a DTC per sensor): the wheel's frame came but its
  sample was not usable (its WheelValid bit 0, non-finite or negative) for more than ``sensor_timeout_cycles``
  frames in a row, or the sensor reads ~0 while the reference is above 5 m/s and the wheel is not braked: for
  ``sensor_zero_s`` without the pedal, for ``sensor_zero_released_s`` while braking with the wheel's channel
  commanding at most 1 bar (a channel lets a wheel reading ~0 go, and a wheel that really locked reads above
  0.5 m/s within 0.08-0.12 s of its release), or, while the inertial sensor reads a deceleration above
  1.5 m/s^2, the sensor's value does not move for ``sensor_frozen_s`` (a rolling wheel's speed then moves by about
  one 0.005 rad/s step of its frame a period; a frozen sensor, or a sender repeating its last value, not at all).
  The sensor itself says it is broken, or its tone wheel is: it does not heal within a drive.
* **Frame lost** (``comm_lost[i]``, not latched, a DTC per axle frame in the ECU): no frame of the wheel's axle for
  more than ``frame_timeout_cycles`` periods (lost or rejected frames, a stalled sender; a message timeout).  It ends
  with the first frame that comes again: a bus or a sender that recovers gives the ABS back.

Periods without the wheel's frame do not count towards the sensor's timeout, and periods with an invalid sample do
not count towards the frame's.  Either kind makes the wheel lost for the degraded mode (``_lost[i]``); until then a
wheel without a usable sample holds its last command.  A wheel whose core did not run in a period (no usable
sample) starts a new difference in its estimator when it runs again (``sample_gap``: eq. 37 assumes one period).

The inertial sensor's last good sample is held for ``inertial_timeout_cycles`` periods without a valid sample within
+-``inertial_accel_max_mps2``, and when the next one comes the reference gets the trapezoid correction of the held
interval (``n dt (a_new - a_old) / 2``: a 10 ms frame's hold would otherwise lag the integrated deceleration by
5 ms, 0.15 % of the speed at a 1 g onset); past it the reference runs on the wheels only until the next valid
sample.  The two faults as for a wheel, on the same timeout: no Inertial frame for that long (``inertial_received``)
is its frame lost (``inertial_comm_lost``, ends with the next frame); a frame without a valid sample that long
after the first of them, the sensor lost (``inertial_fault``, latched).  A frame timeout restarts
the sensor's count: the silence was the bus's.
"""

from __future__ import annotations

from collections.abc import Sequence

from ecu.config4w import FourChannelConfig
from ecu.core.reference_speed import ReferenceSpeed

_ZERO_SPEED_MPS = 0.5  # a wheel below this reads "zero"
_ZERO_REF_MPS = 5.0  # ... while the reference is above this, unbraked
# ... or braked, its channel's last command at most this: a wheel released from lock reads above 0.5 m/s within
# 0.08-0.12 s (the modulator dumps 150 bar in ~40 ms plus its lag; then ~45 rad/s^2 of spin-up on ice,
# FourChannelConfig.sensor_zero_released_s)
_RELEASED_BAR = 1.0
# a wheel whose value repeats while the car decelerates faster than this is frozen: a wheel rolling at 1.5 m/s^2
# moves 4.4 rad/s^2 (r 0.344 m), about one 0.005 rad/s step of its frame per 1 ms period
_FROZEN_DECEL_MPS2 = 1.5


class InputSupervision:
    """The input supervision step of :class:`ecu.core.four_channel.PyFourChannelAbs` (its state is that object's;
    four_channel_kernel.c does the same operations)."""

    reference: ReferenceSpeed
    pressure_cmd_bar: list[float]
    _dt: float
    _car_r: float

    def _supervision_init(self, c: FourChannelConfig) -> None:
        self._timeout_n = c.sensor_timeout_cycles
        self._frame_timeout_n = c.frame_timeout_cycles
        self._inertial_timeout_n = c.inertial_timeout_cycles
        self._ax_max = c.inertial_accel_max_mps2
        self._zero_n = max(1, int(round(c.sensor_zero_s / c.period_s)))
        self._zero_released_n = max(1, int(round(c.sensor_zero_released_s / c.period_s)))
        self._frozen_n = max(1, int(round(c.sensor_frozen_s / c.period_s)))
        self.sensor_fault = [False] * 4  # latched: the sensor is lost (module docstring)
        self.comm_lost = [False] * 4  # the wheel's frame timed out; ends with its next frame
        self._lost = [False] * 4  # either: the wheel counts as lost for the degraded mode
        self._wheel_ok = [False] * 4  # a usable sample this period
        self._missing = [0] * 4  # frames in a row whose sample was not usable
        self._frame_missing = [0] * 4  # periods in a row without the wheel's frame
        self._zero_run = [0] * 4
        self._frozen_run = [0] * 4  # valid samples in a row equal to the one before, the car decelerating
        self._last_w = [0.0] * 4  # the last valid sample
        self.inertial_comm_lost = False
        self._inertial_frame_missing = 0  # periods in a row without an Inertial frame
        self._inertial_bad = 0  # periods since the first frame without a valid sample (0: none since the last)

    def _supervision_reset(self) -> None:
        for i in range(4):
            self.sensor_fault[i] = self.comm_lost[i] = self._lost[i] = self._wheel_ok[i] = False
            self._missing[i] = self._frame_missing[i] = self._zero_run[i] = self._frozen_run[i] = 0
            self._last_w[i] = 0.0
        self.inertial_fault = self.inertial_comm_lost = False
        self._inertial_missing = self._inertial_frame_missing = self._inertial_bad = 0
        self._ax = 0.0
        self._ay = 0.0

    def _supervise_wheels(self, wheel_speed_radps: Sequence[float], wheel_valid: Sequence[bool],
                          wheel_received: Sequence[bool] | None, braking: bool) -> None:
        ok, fault, comm, lost = self._wheel_ok, self.sensor_fault, self.comm_lost, self._lost
        missing, frame_missing = self._missing, self._frame_missing
        zero_ref = self.reference.speed_mps > _ZERO_REF_MPS
        cmd = self.pressure_cmd_bar  # last period's commands
        # the inertial sensor's last sample (this period's comes after the wheels), while it is trusted
        frozen_check = zero_ref and self._ax < -_FROZEN_DECEL_MPS2 and self._inertial_trusted()
        frozen, last_w = self._frozen_run, self._last_w
        for i in range(4):
            w = wheel_speed_radps[i]
            if wheel_received is None or wheel_received[i]:
                frame_missing[i] = 0
                comm[i] = False
                if wheel_valid[i] and w - w == 0.0 and w >= 0.0:
                    missing[i] = 0
                    if (zero_ref and (not braking or cmd[i] <= _RELEASED_BAR)
                            and w * self._car_r < _ZERO_SPEED_MPS):
                        self._zero_run[i] += 1
                        if self._zero_run[i] > (self._zero_released_n if braking else self._zero_n):
                            fault[i] = True
                    elif self._zero_run[i]:
                        self._zero_run[i] = 0
                    if frozen_check and w == last_w[i] and w * self._car_r >= _ZERO_SPEED_MPS:
                        frozen[i] += 1
                        if frozen[i] > self._frozen_n:
                            fault[i] = True
                    elif frozen[i]:
                        frozen[i] = 0
                    last_w[i] = w
                    ok[i] = not fault[i]
                else:
                    missing[i] += 1
                    if missing[i] > self._timeout_n:
                        fault[i] = True
                    ok[i] = False
            else:
                frame_missing[i] += 1
                if frame_missing[i] > self._frame_timeout_n:
                    comm[i] = True
                ok[i] = False
            lost[i] = fault[i] or comm[i]

    def _supervise_inertial(self, ax: float, ay: float, yaw_rate_radps: float, inertial_valid: bool,
                            inertial_received: bool | None) -> bool:
        """The inertial sensor's sample of this period; True while its last valid sample is within the timeout and
        the sensor is not lost."""
        came = inertial_received is None or inertial_received
        if came:
            self._inertial_frame_missing = 0
            self.inertial_comm_lost = False
        else:
            self._inertial_frame_missing += 1
            if self._inertial_frame_missing > self._inertial_timeout_n:
                self.inertial_comm_lost = True
                self._inertial_bad = 0
        if (inertial_valid and ax - ax == 0.0 and ay - ay == 0.0 and -self._ax_max <= ax <= self._ax_max
                and yaw_rate_radps - yaw_rate_radps == 0.0):
            n = self._inertial_missing + 1  # periods since the last sample (10 for a 10 ms frame at 1 kHz)
            if n <= self._inertial_timeout_n and not self.inertial_fault:
                # the last sample was held over those periods; the acceleration moved on linearly between the two
                # samples, so the integral the reference took is off by half the change over the gap (trapezoid)
                self.reference.speed_mps += 0.5 * n * self._dt * (ax - self._ax)
            self._inertial_missing = self._inertial_bad = 0
            self._ax = ax
            self._ay = ay
        else:
            self._inertial_missing += 1
            if self._inertial_bad or came:
                self._inertial_bad += 1
                if came and self._inertial_bad > self._inertial_timeout_n:  # a frame, not silence, says so
                    self.inertial_fault = True
        return self._inertial_trusted()

    def _inertial_trusted(self) -> bool:
        """The inertial sensor's last valid sample is within the timeout and the sensor is not lost."""
        return not self.inertial_fault and self._inertial_missing <= self._inertial_timeout_n
