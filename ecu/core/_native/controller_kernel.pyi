# Type stub of the compiled controller update (controller_kernel.c); the Python reference is
# ecu.core.controller.PyAbsController. Its state attributes are PyAbsController's.
from typing import Any

class AbsControllerCore:
    _mode_active: Any
    _mode_passive: Any
    def update(self, wheel_speed_radps: float, vehicle_speed_mps: float, brake_demand_nm: float) -> float: ...
    def trace_row(self, buffer: Any, offset: int, time_s: float, n_v: int) -> int: ...
