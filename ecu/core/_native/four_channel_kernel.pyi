# Type stub of the compiled four-channel update (four_channel_kernel.c); the Python reference is
# ecu.core.four_channel.PyFourChannelAbs. Its state attributes are PyFourChannelAbs's.
from collections.abc import Sequence

class FourChannelCore:
    def update(self, wheel_speed_radps: Sequence[float], wheel_valid: Sequence[bool], pedal_pressure_bar: float,
               accel_x_mps2: float, accel_y_mps2: float, yaw_rate_radps: float, inertial_valid: bool,
               wheel_received: Sequence[bool] | None = None,
               inertial_received: bool | None = None, /) -> list[float]: ...
