# Type stub of the compiled reference-speed update (reference_kernel.c); the Python reference is
# ecu.core.reference_speed.PyReferenceSpeed. Its state attributes are PyReferenceSpeed's.
from collections.abc import Sequence

class ReferenceSpeedCore:
    @property
    def wheel_accel_mps2(self) -> list[float]: ...
    def update(self, wheel_speed_radps: Sequence[float], wheel_ok: Sequence[bool], accel_x_mps2: float,
               accel_y_mps2: float, inertial_ok: bool, braking: bool, abs_any: bool) -> float: ...
