"""The ECU's calibration: what the controller knows of the vehicle, and every gain of the paper's controller.

ACS and ACM are built from one :class:`ControllerConfig`, so every common gain is shared and the comparison is
fair; ACS simply ignores the model bank and the estimator.  Values may be overridden from a TOML table (section
``[controller]`` of a scenario or a file of its own) through :func:`load_controller_config`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ecu.typed_config import from_mapping, load_toml, param


@dataclasses.dataclass(frozen=True)
class VehicleCalibration:
    """Quarter-car data the ECU is calibrated with (may differ from the true vehicle on purpose)."""

    mass_kg: float = param(273.0, gt=0, unit="kg", source="CommonRoad vehicle 2 (BMW 320i) 1093 kg / 4")
    wheel_inertia_kgm2: float = param(1.7, gt=0, unit="kg m^2", source="CommonRoad vehicle 2")
    wheel_radius_m: float = param(0.344, gt=0, unit="m", source="CommonRoad vehicle 2")
    gravity_mps2: float = param(9.81, gt=0, unit="m/s^2", source="standard gravity")

    @property
    def normal_load_n(self) -> float:
        """F_z = m g, the paper's quarter-car form."""
        return self.mass_kg * self.gravity_mps2


@dataclasses.dataclass(frozen=True)
class TyreShape:
    """Magic Formula shape the ECU assumes: mu = theta * g(lambda), g = sin(C atan(B l - E (B l - atan(B l)))).

    D is the unknown theta = mu_H (the paper's Assumption 2: f linear in theta).  B, C, E: dry tarmac,
    MathWorks "Tire-Road Interaction (Magic Formula)" (docs/sources.md).
    """

    b: float = param(10.0, gt=0, source="MathWorks MF dry tarmac B")
    c: float = param(1.9, gt=0, source="MathWorks MF dry tarmac C")
    e: float = param(0.97, le=1.0, source="MathWorks MF dry tarmac E")


@dataclasses.dataclass(frozen=True)
class SurfaceModel:
    """One surface of the bank of ``slip_target = "peak"``: a Magic Formula shape and the peaks it may have.

    Every (shape, peak) pair is one fixed model of the multiple-model bank: mu = theta g_s(lambda), theta = the
    peak.  Shapes: MathWorks "Tire-Road Interaction (Magic Formula)" table (docs/sources.md); peaks: a spread around
    each surface's nominal D, so the switching identifies the surface and its grip.
    """

    name: str = param("dry")
    b: float = param(10.0, gt=0)
    c: float = param(1.9, gt=0)
    e: float = param(0.97, le=1.0)
    peaks: tuple[float, ...] = param((0.9,), source="peak friction D of each model of this surface")

    def __post_init__(self) -> None:
        if not self.peaks:
            raise ValueError("peaks: at least one peak per surface")


DEFAULT_SURFACES = (
    SurfaceModel("dry", 10.0, 1.9, 0.97, (0.2, 0.35, 0.5, 0.7, 0.9, 1.1)),
    SurfaceModel("wet", 12.0, 2.3, 1.0, (0.5, 0.65, 0.82)),
    SurfaceModel("snow", 5.0, 2.0, 1.0, (0.2, 0.35)),
    SurfaceModel("ice", 4.0, 2.0, 1.0, (0.05, 0.15)),
)

SLIP_TARGETS = ("fixed", "peak")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Gains of the adaptive controller, eqs. (12)-(14), (34)-(35) and the switching estimator (37)-(42).

    The error is e = lambda_d - lambda (paper, eq. 6); n = 1, so P, Q, Gamma, Lambda are scalars.
    """

    period_s: float = param(1e-3, gt=0, le=0.05, unit="s", source="requirement: fixed control period 1 ms")
    target_slip: float = param(0.2, gt=0, lt=1, source="paper sec. 4: maintain slip 0.2")
    lambda_1: float = param(40.0, gt=0, unit="1/s", source="tuned here: error pole, well below actuator 1/tau=100")
    q: float = param(1.0, gt=0, source="Lyapunov eq. (18) Q; P = Q / (2 lambda_1) for n = 1")
    gamma: float = param(60.0, gt=0, source="tuned here: adaptation gain, shared by ACS and ACM")
    theta_max: float = param(1.2, gt=0, source="M_theta of the projection (34)-(35): above any road's mu_H")
    theta_min: float = param(0.05, ge=0, source="physical floor of mu_H; projection set [theta_min, M_theta]")
    theta_init: float = param(0.9, gt=0, source="nominal dry road, the first model of the paper's Fig. 8")
    v_c: float = param(5.625e-4, gt=0,
                       source="supervisory threshold V_c = P e_s^2 / 2 with e_s = 0.3, P = 1/80: u_s acts for |e| > 0.3")
    d_m: float = param(0.0, ge=0, unit="1/s", source="disturbance bound d_m of (14)")
    models: tuple[float, ...] = param((0.2, 0.5, 0.7, 0.9), source="paper sec. 4: mu^i = {0.2, 0.5, 0.7, 0.9}")
    filter_a: float = param(100.0, gt=0, unit="rad/s", source="tuned here: H(s) = a/(s+a) of (37), 16 Hz")
    window_s: float = param(0.05, gt=0, unit="s", source="tuned here: LS window T of (40)")
    delta: float = param(1e-4, gt=0,
                         source="switching margin delta of (42); must stay below (model spacing)^2 / (2 Gamma) = 3.3e-4")
    excitation_min: float = param(1e-4, gt=0, unit="s^-1", source="tuned here: min integral of zeta^2 over T before V estimates are trusted")
    switch_dwell_s: float = param(0.05, ge=0, unit="s",
                                  source="no second switch within one window T of a switch: the window then holds only data after it")
    ls_spread_max: float = param(0.05, gt=0,
                                 source="the paper's 'if the estimation converges': RMS misfit of the best model over T, in mu units")
    ls_bias_max: float = param(0.05, gt=0,
                               source="bound on the LS bias from the torque the ECU does not know (delay, onset), mu units")
    ls_theta_margin: float = param(0.3, ge=0,
                                   source="theta_LS farther than this outside [theta_min, theta_max] is not a road: ignored")
    actuator_delay_s: float = param(0.0, ge=0, le=0.02, unit="s",
                                    source="nominal transport delay of the command; 0 offline and in lockstep")
    command_delay_max_s: float = param(0.002, ge=0, le=0.02, unit="s",
                                       source="bound on the command's transport delay (real time on this rig: 1-2 periods)")
    slip_target: str = param("fixed", source='"fixed": the paper\'s target_slip; "peak": the identified surface\'s peak slip')
    peak_slip_fraction: float = param(1.0, gt=0.5, le=1.0,
                                      source="slip target = this fraction of the identified surface's peak slip")
    shape_misfit_min: float = param(0.002, gt=0,
                                    source="tuned here: a shape stays in the running while its mean square misfit is within "
                                           "4x the best one's + (this theta_LS)^2 (RMS, relative to the grip)")
    shape_spread_max: float = param(0.01, gt=0,
                                    source="tuned here: a surface (shape) change needs a window the best shape fits within this RMS")
    noisy_fallback_s: float = param(0.3, gt=0, unit="s",
                                    source="tuned here: 'peak' falls back to the fixed target after this long without a clean window (noise)")
    probe_slip_min: float = param(0.03, gt=0,
                                  source="tuned here: after a surface switch, probe the peak slip of a running shape this far off")
    delta_shape: float = param(1e-8, gt=0,
                               source="'peak': (42)'s margin for a switch that changes the surface; below the least "
                                      "V gain when the shape in force drops out, shape_misfit_min^2 / (2 Gamma) = 3.3e-8")
    surface_changes_max: int = param(2, ge=1, source="tuned here: 'peak' allows this many changes of surface within "
                                                     "surface_chatter_s, then holds the fixed target that long")
    surface_chatter_s: float = param(1.0, gt=0, unit="s",
                                     source="tuned here: about the shortest road patch at speed worth identifying")
    ls_reset_min: float = param(0.075, gt=0,
                                source="'peak': theta_LS of a shape farther than this from each of its models resets "
                                       "theta_hat to theta_LS (clipped), not to a model: half the bank's 0.15 spacing")
    peak_climb_step: float = param(0.08, gt=0, lt=0.5,
                                   source="'peak': the climb's step beyond the bank's latest peak slip (ice 0.39, "
                                          "ecu/core/peak_climb.py): the bank's ice curve keeps 99.6 % of its peak "
                                          "there, a curve peaking at 0.60 gains 2 %")
    peak_climb_gain_min: float = param(0.002, ge=0,
                                       source="tuned here: the friction measured at the step must exceed the first "
                                              "point's by this fraction for the climb to go on")
    peak_climb_settle_s: float = param(0.1, gt=0, unit="s",
                                       source="a climb's plateau is measured this long after the target moved: the "
                                              "slip loop settles in ~2 / lambda_1 = 50 ms, then a window T = 50 ms")
    peak_slip_max: float = param(0.65, gt=0, lt=1.0,
                                 source="ceiling of the climbed target: covers curves peaking up to 0.65 (the flattest "
                                        "checked, offbank_tyres); under the similarity method (docs/sources.md) "
                                        "a tyre's lateral share of force falls as 1 / lambda, a third of slip 0.2's "
                                        "at 0.65, so the climb trades no more steering than that; at or below "
                                        "the bank's latest peak slip there is no climb")
    surfaces: tuple[SurfaceModel, ...] = param(DEFAULT_SURFACES, source="bank of slip_target = 'peak' (MathWorks shapes)")
    torque_max_nm: float = param(2000.0, gt=0, unit="N m", source="MathWorks sldemo_absbrake PBmax*Kf ~ 2034 N m")
    actuator_tau_s: float = param(0.01, ge=0, unit="s", source="ECU's model of its hydraulic lag; MathWorks TB = 0.01 s")
    actuator_tau_max_s: float = param(0.0, ge=0, le=0.2, unit="s",
                                      source="slowest hydraulic lag the data gate allows for (0: the nominal only); "
                                             "the torque error between the two lags bounds the LS bias like the delay")
    adaptation_min_speed_mps: float = param(3.0, ge=0, unit="m/s",
                                            source="below it theta_hat and the model are frozen: a 48-tooth ring gives an edge only every ~20 ms at 2 m/s")
    abs_min_speed_mps: float = param(1.0, gt=0, unit="m/s", source="ABS hands back to the driver below walking pace")
    slip_speed_floor_mps: float = param(0.1, gt=0, unit="m/s", source="denominator floor so slip stays defined near standstill")
    vehicle: VehicleCalibration = dataclasses.field(default_factory=VehicleCalibration)
    tyre: TyreShape = dataclasses.field(default_factory=TyreShape)

    def __post_init__(self) -> None:
        if self.theta_min >= self.theta_max:
            raise ValueError(f"theta_min: < theta_max ({self.theta_max})")
        if not self.theta_min <= self.theta_init <= self.theta_max:
            raise ValueError(f"theta_init: within [theta_min, theta_max] = [{self.theta_min}, {self.theta_max}]")
        if not self.models:
            raise ValueError("models: at least one fixed model")
        for m in self.models:
            if not (self.theta_min <= m <= self.theta_max) or not math.isfinite(m):
                raise ValueError(f"models: every model within [theta_min, theta_max], got {m}")
        if self.window_s < 2 * self.period_s:
            raise ValueError(f"window_s: at least two control periods ({2 * self.period_s} s)")
        if self.slip_target not in SLIP_TARGETS:
            raise ValueError(f"slip_target: one of {SLIP_TARGETS}, got {self.slip_target!r}")
        if self.actuator_delay_s > self.command_delay_max_s + 1e-12:
            raise ValueError(f"actuator_delay_s: at most command_delay_max_s ({self.command_delay_max_s} s)")
        if self.slip_target == "peak":
            if not self.surfaces:
                raise ValueError("surfaces: at least one surface for slip_target = 'peak'")
            for s in self.surfaces:
                for m in s.peaks:
                    if not (self.theta_min <= m <= self.theta_max) or not math.isfinite(m):
                        raise ValueError(f"surfaces: every peak within [theta_min, theta_max], got {m} ({s.name})")

    def _mus_by_shape(self) -> list[tuple[float, ...]]:
        if self.slip_target == "peak":
            return [s.peaks for s in self.surfaces]
        return [tuple(self.models)]

    @property
    def delta_max(self) -> float:
        """Largest delta with which (42) can still fire between every two neighbouring models of one shape.

        With theta_LS on model j and theta_hat on model i, V_20 - V_2j = (m_j - m_i)^2 / (2 Gamma): for
        delta >= that the switch i -> j never fires (with delta = 0.0005, Gamma = 60 the 0.7 -> 0.9 switch could
        not).  A delta above this is legal (it disables those switches), and ``delta_max`` says so.
        """
        best = math.inf
        for mus in self._mus_by_shape():
            ms = sorted(mus)
            for a, b in zip(ms, ms[1:]):
                best = min(best, (b - a) ** 2 / (2.0 * self.gamma))
        return best

    @property
    def bank(self) -> tuple[tuple[int, float], ...]:
        """The fixed models as (shape index, mu): shape 0 = ``tyre`` in "fixed" mode, ``surfaces[i]`` in "peak"."""
        if self.slip_target == "peak":
            return tuple((i, m) for i, s in enumerate(self.surfaces) for m in s.peaks)
        return tuple((0, m) for m in self.models)

    @property
    def shapes(self) -> tuple[tuple[float, float, float], ...]:
        """(B, C, E) of each regressor: the ECU's ``tyre`` in "fixed" mode, every surface in "peak"."""
        if self.slip_target == "peak":
            return tuple((s.b, s.c, s.e) for s in self.surfaces)
        return ((self.tyre.b, self.tyre.c, self.tyre.e),)

    @property
    def n_models(self) -> int:
        """Number of fixed models in the bank (V columns of the trace)."""
        return len(self.bank)

    @property
    def supervisor_error(self) -> float:
        """|e| above which u_s acts: V1 = P e^2 / 2 > V_c  <=>  |e| > sqrt(2 V_c / P)."""
        return math.sqrt(2.0 * self.v_c / self.p)

    @property
    def p(self) -> float:
        """P solving Lambda^T P + P Lambda = -Q with Lambda = -lambda_1 (eq. 18, n = 1)."""
        return self.q / (2.0 * self.lambda_1)

    @property
    def window_samples(self) -> int:
        """Length of the LS window T in control periods."""
        return max(2, round(self.window_s / self.period_s))


def load_controller_config(table: Mapping[str, Any] | None = None, *, source: str = "<controller>") -> ControllerConfig:
    """Build a ControllerConfig from a TOML table (None: the defaults)."""
    return from_mapping(ControllerConfig, table or {}, source=source)


def load_controller_file(path: str | Path) -> ControllerConfig:
    """Read a controller TOML file (its top level, or its ``[controller]`` table)."""
    data = load_toml(path)
    return load_controller_config(data.get("controller", data), source=str(path))
