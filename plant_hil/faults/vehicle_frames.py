"""The frames a fault file may name, per vehicle: the E2E-protected frames of the ECU's loop, the truth frame that
carries the injector's simulated clock and the sensor frame that ticks it once per period.

The quarter car's loop is WheelSpeed -> BrakeCmd; the four-wheel rig's is WheelSpeedFront, WheelSpeedRear and
Inertial -> BrakePressureCmd. A fault file names the frames of one of them (the vehicle it was written for); a run
takes it only with a scenario of that vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

from ecu.errors import AbsHilError


@dataclass(frozen=True)
class VehicleFrames:
    vehicle: str  # "quarter_car" | "four_wheel" (the scenario's vehicle kind)
    e2e: tuple[str, ...]  # frames the injector may copy or babble on by name
    truth: str  # SimTime_s: the injector's simulated clock
    tick: str  # one per vehicle period: refines the clock between truth frames; wall clock's start
    #: the signal an ``out_of_range`` copy pushes above its DBC maximum, per frame
    out_of_range_signal: tuple[tuple[str, str], ...]


QUARTER_CAR = VehicleFrames("quarter_car", ("WheelSpeed", "BrakeCmd"), "VehicleTruth", "WheelSpeed",
                            (("WheelSpeed", "WheelSpeed_radps"), ("BrakeCmd", "BrakeTorqueCmd_Nm")))
FOUR_WHEEL = VehicleFrames("four_wheel", ("WheelSpeedFront", "WheelSpeedRear", "Inertial", "BrakePressureCmd"),
                           "VehicleTruth4W", "WheelSpeedFront",
                           (("WheelSpeedFront", "WheelSpeedFL_radps"), ("WheelSpeedRear", "WheelSpeedRL_radps"),
                            ("Inertial", "YawRate_radps"), ("BrakePressureCmd", "PressureCmdFL_bar")))
BY_VEHICLE = {f.vehicle: f for f in (QUARTER_CAR, FOUR_WHEEL)}
#: every frame a fault file may name
E2E_FRAMES = QUARTER_CAR.e2e + FOUR_WHEEL.e2e


class VehicleMismatch(AbsHilError, ValueError):
    """A fault file written for one vehicle's frames, run with a scenario of the other vehicle."""


def vehicle_of_frames(frames: set[str]) -> VehicleFrames | None:
    """The vehicle whose loop the named frames belong to; None for no frames; ValueError for a mix."""
    sets = {f.vehicle for f in BY_VEHICLE.values() if frames & set(f.e2e)}
    if len(sets) > 1:
        q = sorted(frames & set(QUARTER_CAR.e2e))
        w = sorted(frames & set(FOUR_WHEEL.e2e))
        raise ValueError(f"frame: the frames of one vehicle, got the quarter car's {q} and the four-wheel rig's {w}")
    return BY_VEHICLE[sets.pop()] if sets else None


def sent_by_vehicle(frames: VehicleFrames) -> tuple[str, ...]:
    """The frames that vehicle sends (its loop's frames the DBC has it send, then its truth frame)."""
    from ecu.comms import dbc

    return tuple(n for n in frames.e2e if "VEHICLE" in dbc.message(n).senders) + (frames.truth,)


def frames_for(vehicle: str) -> VehicleFrames:
    try:
        return BY_VEHICLE[vehicle]
    except KeyError:
        raise ValueError(f"vehicle: one of {sorted(BY_VEHICLE)}, got {vehicle!r}") from None


def out_of_range_signal(frame: str) -> str:
    for f in BY_VEHICLE.values():
        for name, sig in f.out_of_range_signal:
            if name == frame:
                return sig
    raise ValueError(f"frame: one of {list(E2E_FRAMES)} for out_of_range, got {frame!r}")


def check_plan_vehicle(source: str, frames: set[str], vehicle: str) -> None:
    """VehicleMismatch unless the frames a fault file names belong to ``vehicle``'s loop."""
    own = vehicle_of_frames(frames)
    if own is not None and own.vehicle != vehicle:
        want = frames_for(vehicle)
        raise VehicleMismatch(f"{source}: names {sorted(frames & set(own.e2e))}, frames of the "
                              f"{own.vehicle.replace('_', ' ')}; a {vehicle.replace('_', ' ')} scenario's loop is "
                              f"{', '.join(want.e2e)}")


__all__ = ["BY_VEHICLE", "E2E_FRAMES", "FOUR_WHEEL", "QUARTER_CAR", "VehicleFrames", "VehicleMismatch",
           "check_plan_vehicle", "frames_for", "out_of_range_signal", "sent_by_vehicle", "vehicle_of_frames"]
