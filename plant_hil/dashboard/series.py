"""What the dashboard plots: data-contract column -> Rerun entity path and series style, the timeline, the bank.

The one place that maps data-contract column names (``trace.csv`` header, bus-decoded signals) to Rerun entity
paths and series styles. Shared by :mod:`plant_hil.dashboard.recorder` (which re-exports these names) and
:mod:`plant_hil.dashboard.blueprint`; it imports neither, so the two do not import each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ecu.config import ControllerConfig

#: Timeline every sample is logged on: ECU time since the run started, as a duration.
TIMELINE = "ecu_time"

#: Fixed-model bank of the controller (mu_H of models 1..4; model 0 is the adaptive estimate): the default of
#: ``ecu.config.ControllerConfig.models`` (a run's own bank comes from its summary.json ``model_bank_mu``).
MODEL_BANK_MU: tuple[float, ...] = ControllerConfig().models

@dataclass(frozen=True)
class Series:
    """One plotted signal: where it lives in the recording and how it is drawn."""

    path: str  # entity path
    label: str  # legend name
    rgb: tuple[int, int, int]
    step: bool = False  # discrete signal: draw as a step (StepAfter) series
    width: float = 1.5  # line width in UI points


# Palette: Okabe-Ito (colour-blind safe) plus greys for references.
_BLUE, _ORANGE, _GREEN, _VERMILION = (0, 114, 178), (230, 159, 0), (0, 158, 115), (213, 94, 0)
_SKY, _PURPLE, _YELLOW, _GREY = (86, 180, 233), (204, 121, 167), (240, 228, 66), (150, 150, 150)

#: Data-contract column -> series. Columns absent from a run are simply not logged.
SERIES: dict[str, Series] = {
    "slip": Series("/slip/actual", "slip λ", _BLUE),
    "slip_target": Series("/slip/target", "slip target λ*", _ORANGE, width=2.5),
    "mu_hat": Series("/mu/estimate", "μ̂ (estimate)", _BLUE, width=2.0),
    "mu_true": Series("/mu/true", "true μ_H", _VERMILION, width=2.0),
    "V_adaptive": Series("/lyapunov/adaptive", "V̂ adaptive (model 0)", _BLUE, width=2.0),
    "V_model_1": Series("/lyapunov/model_1", "V̂ model 1 (μ_H 0.2)", _SKY),
    "V_model_2": Series("/lyapunov/model_2", "V̂ model 2 (μ_H 0.5)", _GREEN),
    "V_model_3": Series("/lyapunov/model_3", "V̂ model 3 (μ_H 0.7)", _ORANGE),
    "V_model_4": Series("/lyapunov/model_4", "V̂ model 4 (μ_H 0.9)", _PURPLE),
    "active_model": Series("/switching/active_model", "active model (0 = adaptive)", _VERMILION, step=True, width=2.0),
    "torque_cmd_nm": Series("/torque/commanded", "commanded [N m]", _ORANGE),
    "torque_applied_nm": Series("/torque/applied", "applied [N m]", _BLUE, width=2.0),
    "wheel_linear_speed_mps": Series("/speed/wheel_linear", "wheel ω·r [m/s]", _BLUE),
    "vehicle_speed_mps": Series("/speed/vehicle", "vehicle v [m/s]", _VERMILION, width=2.0),
    "wheel_speed_radps": Series("/aux/wheel_speed_radps", "wheel ω [rad/s]", _SKY),
    "distance_m": Series("/aux/distance_m", "distance [m]", _GREY),
    "wake_lateness_us": Series("/timing/wake_lateness", "wake lateness [µs]", _ORANGE),
    "exec_time_us": Series("/timing/exec_time", "execution time [µs]", _BLUE),
    "abs_active": Series("/flags/abs_active", "ABS active", _GREEN, step=True, width=2.0),
    "ecu_mode": Series("/flags/ecu_mode", "ECU mode (0 passive, 1 active, 2 fail-safe)", _VERMILION, step=True,
                       width=2.0),
    # Extra trace.csv columns of the offline runner (plant_hil/runs/offline.py trace_columns).
    "slip_ecu": Series("/slip/ecu", "slip seen by the ECU", _SKY),
    "theta_ls": Series("/aux/theta_ls", "θ LS estimate", _GREY),
    "u_a_nm": Series("/aux/u_a_nm", "u_a (adaptive part) [N m]", _GREY),
    "u_s_nm": Series("/aux/u_s_nm", "u_s (switching part) [N m]", _GREY),
    "fallback_active": Series("/flags/fallback_active", "vehicle fallback braking", _GREY, step=True),
    # Bus-only signals (dbc/abs.dbc), logged by bus_listener; the trace.csv contract does not have them.
    "slip_true": Series("/slip/true", "true slip (vehicle)", _GREEN),
    "brake_demand_nm": Series("/torque/driver_demand", "driver demand [N m]", _GREY),
    "wake_lateness_max_us": Series("/timing/wake_lateness_max", "wake lateness, max of 10 cycles [µs]", _ORANGE),
    "exec_time_max_us": Series("/timing/exec_time_max", "execution time, max of 10 cycles [µs]", _BLUE),
    "period_max_us": Series("/aux/period_max_us", "period, max of 10 cycles [µs]", _GREY),
    "loop_overruns": Series("/counters/loop_overruns", "loop overruns (rolling, mod 256)", _VERMILION, step=True),
    "rejected_frames": Series("/counters/rejected_frames", "frames rejected by the ECU (rolling, mod 256)",
                              _ORANGE, step=True),
    "dash_rejected_frames": Series("/counters/dash_rejected_frames", "frames rejected by the dashboard", _GREY,
                                   step=True),
    "vehicle_time_s": Series("/aux/vehicle_time_s", "vehicle simulation time [s]", _GREY),
    # EcuRxDiag: the ECU's rejected frames by cause (rolling, mod 256)
    **{f"rx_{cause}": Series(f"/counters/rx/{cause}", f"ECU rejected: {cause.replace('_', ' ')} (mod 256)", _GREY,
                             step=True)
       for cause in ("unknown_id", "bad_dlc", "bad_crc", "counter_repeated", "counter_skipped", "out_of_range",
                     "non_finite", "decode_error")},
    # Fault/mode bits (0/1). Other "flag_*" columns get a default style (series_for_column).
    "flag_sensor_timeout": Series("/flags/sensor_timeout", "fault: sensor timeout", _SKY, step=True),
    "flag_bad_frames": Series("/flags/bad_frames", "fault: bad frames", _PURPLE, step=True),
    "flag_overrun": Series("/flags/overrun", "fault: loop overrun", _YELLOW, step=True),
    "flag_sensor_invalid": Series("/flags/sensor_invalid", "wheel-speed sensor invalid", _ORANGE, step=True),
    **{f"theta_err_model_{i}": Series(f"/aux/theta_err/model_{i}", f"θ̃ estimate, model {i}", _GREY)
       for i in range(5)},
}

#: Reference lines of the model bank in the mu plot: one entity per fixed model.
BANK_PATH_FMT = "/mu/bank/model_{index}"
#: Switching events (TextLog + machine-readable from/to/delta_v on the same entity).
SWITCH_EVENTS_PATH = "/switching/events"
#: DTC lists read by a tester (ReadDTCInformation responses sniffed off the bus: plant_hil.dashboard.dtc_sniffer).
DTC_PATH = "/diagnostics/dtcs"
#: Extra columns whose names start with this prefix are treated as mode/fault flags: "flag_x" -> /flags/x.
FLAG_PREFIX = "flag_"


def model_name(index: int, bank_mu: Sequence[float] = MODEL_BANK_MU) -> str:
    """Human name of controller model ``index`` (0 adaptive, 1..4 fixed bank)."""
    index = int(index)
    if index == 0:
        return "adaptive"
    if 1 <= index <= len(bank_mu):
        return f"M{index} (μ_H {bank_mu[index - 1]:g})"
    return f"model {index}"


def bank_series(bank_mu: Sequence[float] = MODEL_BANK_MU) -> dict[int, Series]:
    """Reference-line series of the fixed models, keyed by model index 1..N."""
    return {
        i: Series(BANK_PATH_FMT.format(index=i), f"bank μ_H {mu:g}", _GREY, width=0.75)
        for i, mu in enumerate(bank_mu, start=1)
    }


def series_for_column(name: str) -> Series | None:
    """Series for a column name (contract column, or ``flag_*`` extra flag); None if the column is not plotted."""
    s = SERIES.get(name)
    if s is not None:
        return s
    if name.startswith(FLAG_PREFIX) and len(name) > len(FLAG_PREFIX):
        flag = name[len(FLAG_PREFIX):]
        return Series(f"/flags/{flag}", flag.replace("_", " "), _YELLOW, step=True)
    return None


# ---------------------------------------------------------------------------------------------------------------
# Environment: rerun binary, analytics, display, ports
