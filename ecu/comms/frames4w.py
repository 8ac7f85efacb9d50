"""The value tuples of the four-wheel rig's frames (DBC ``RigVehicle`` "FourWheel"), one NamedTuple per frame named
like it, fields in encoder order; ``ecu.comms.codec`` derives their layout from the DBC like every other frame's
(``ecu.comms.field_layout``) and re-exports them."""

from __future__ import annotations

from typing import Annotated, NamedTuple

from .enums import DegradedMode, EcuMode, WheelFlag
from .field_layout import DbcSignal


class WheelSpeedFront(NamedTuple):
    """Front wheel-speed sensors and master-cylinder pressure (PLANT -> ECU, 1 ms)."""

    wheel_speed_fl_radps: float
    wheel_speed_fr_radps: float
    master_cyl_pressure_bar: float
    wheel_valid_fl: bool
    wheel_valid_fr: bool
    pressure_valid: bool
    alive_counter: int


class WheelSpeedRear(NamedTuple):
    """Rear wheel-speed sensors (PLANT -> ECU, 1 ms); ``rig_period`` pairs it with its WheelSpeedFront."""

    wheel_speed_rl_radps: float
    wheel_speed_rr_radps: float
    wheel_valid_rl: bool
    wheel_valid_rr: bool
    rig_period: int
    alive_counter: int


class BrakePressureCmd(NamedTuple):
    """Four brake-pressure commands (ECU -> PLANT, 1 ms), bar, FL FR RL RR."""

    pressure_cmd_fl_bar: float
    pressure_cmd_fr_bar: float
    pressure_cmd_rl_bar: float
    pressure_cmd_rr_bar: float
    pressure_cmd_valid: bool
    ecu_mode: EcuMode
    alive_counter: int
    sensor_counter_echo: int = 0
    sensor_echo_valid: bool = False


class Inertial(NamedTuple):
    """Inertial sensor cluster (PLANT -> ECU, 10 ms)."""

    accel_x_mps2: float
    accel_y_mps2: float
    yaw_rate_radps: float
    inertial_valid: Annotated[bool, DbcSignal("InertialStatus")]
    alive_counter: int


class AbsWheelSpeeds(NamedTuple):
    """Wheel circumferential speeds broadcast by the ECU (10 ms)."""

    wheel_speed_fl_mps: float
    wheel_speed_fr_mps: float
    wheel_speed_rl_mps: float
    wheel_speed_rr_mps: float


class AbsVehicleState(NamedTuple):
    """Reference speed, regulation state, lamps and degraded mode of the four-channel ECU (10 ms)."""

    ref_speed_mps: float
    ref_accel_mps2: float
    abs_active: WheelFlag  # one bit per channel (bit 0 FL .. bit 3 RR)
    ebd_active: bool
    abs_warning_lamp: bool
    ebd_warning_lamp: bool
    degraded_mode: DegradedMode
    ecu_mode: EcuMode
    inertial_valid: bool
    sensor_fault: WheelFlag  # one bit per wheel-speed sensor
    inertial_fault: bool
    accel_offset_mps2: float
    rejected_frames: int


class AbsWheelStatus(NamedTuple):
    """One wheel's controller state (10 ms, ``wheel_index`` rotating 0..3)."""

    wheel_index: int
    slip: float
    slip_target: float
    mu_hat: float
    active_model: int
    wheel_valid: bool
    sensor_fault: bool
    switch_count: int
    radius_scale: float


class AbsWheelStatusFd(NamedTuple):
    """The four wheels' controller state in one CAN FD frame (10 ms, FD buses only): ``AbsWheelStatus``'s fields
    per wheel, suffixed _fl _fr _rl _rr."""

    slip_fl: float
    slip_target_fl: float
    mu_hat_fl: float
    active_model_fl: int
    wheel_valid_fl: bool
    sensor_fault_fl: bool
    switch_count_fl: int
    radius_scale_fl: float
    slip_fr: float
    slip_target_fr: float
    mu_hat_fr: float
    active_model_fr: int
    wheel_valid_fr: bool
    sensor_fault_fr: bool
    switch_count_fr: int
    radius_scale_fr: float
    slip_rl: float
    slip_target_rl: float
    mu_hat_rl: float
    active_model_rl: int
    wheel_valid_rl: bool
    sensor_fault_rl: bool
    switch_count_rl: int
    radius_scale_rl: float
    slip_rr: float
    slip_target_rr: float
    mu_hat_rr: float
    active_model_rr: int
    wheel_valid_rr: bool
    sensor_fault_rr: bool
    switch_count_rr: int
    radius_scale_rr: float


class PlantTruth4W(NamedTuple):
    """Rig-only truth of the four-wheel vehicle (10 ms, display grade; the ECU never receives it)."""

    sim_time_s: float
    vehicle_speed_mps: float
    yaw_rate_radps: float
    steering_angle_rad: float
    lateral_offset_m: float
    fallback_active: bool
