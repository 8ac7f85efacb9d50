"""The four-channel ABS: the paper's MMAC slip controller once per wheel, and the logic of a production ABS around
it.  Pure: numbers in, numbers out; one :meth:`FourChannelAbs.update` is one control period (the caller owns the
clock, the bus and the files).  Wheel order 0 FL, 1 FR, 2 RL, 3 RR.

Per period, in this order:

1. **Input supervision** (:mod:`ecu.core.input_supervision`): a wheel-speed sensor is lost (``sensor_fault[i]``,
   latched) when the frames that came had no usable sample for ``sensor_timeout_cycles``, or it reads ~0 while the
   wheel is not braked (no pedal, or its channel released), or its value stays frozen while the car decelerates;
   a wheel's frame is lost (``comm_lost[i]``, ends with the next frame) after
   ``frame_timeout_cycles`` periods without one (``wheel_received``); the inertial sensor's last valid sample is
   held for ``inertial_timeout_cycles``, its frame lost (``inertial_comm_lost``) after as long without one
   (``inertial_received``), the sensor (``inertial_fault``, latched) after its frames came as long without a valid
   in-range sample.
2. **Degraded mode** (ECE R13-H: a failure of the ABS is signalled by a warning lamp, and braking stays), a wheel
   whose sensor or frame is lost counting as lost:
   0 normal; 1 one wheel lost: ABS on the other channels, the lost wheel takes
   ``lost_sensor_pressure_frac`` of the pressure of the other wheel of its axle (that wheel's ABS limits both, and
   the share keeps the blind wheel below its neighbour's lock pressure); while samples are missing but the wheel
   is not yet lost, it holds its last command; 2 two or more lost but one per axle left: EBD only;
   3 no axle pair left: no ABS and no EBD, the driver's pressure passes (``mode`` FAILSAFE).  The ABS lamp is on
   in 1-3, the EBD lamp in 3.  Without the inertial sensor the reference comes from the wheels only.
3. **Reference speed** (:mod:`ecu.core.reference_speed`) and the **dynamic wheel loads** from its deceleration:
   ``Fz_front = (m g b / L - m a h / L) / 2``, ``Fz_rear = (m g a / L + m a h / L) / 2``.
4. **One MMAC core per wheel** (``cores[i]``, :class:`ecu.core.controller.AbsController`): its wheel speed
   (radius-corrected), the REFERENCE speed, and its brake demand ``pedal x brake gain of the axle``.  Each core is
   the paper's quarter car (``ControllerConfig.vehicle``, F_z = m g); its torques are scaled by
   ``Fz_nominal / Fz_i`` on the way in and back on the way out, so every core identifies mu (not mu Fz_i / Fz_nom)
   and its bank keeps meaning road friction.  The command goes back to pressure through the same gain.  A wheel
   that an axle strategy (steps 6-8) held below its core's command gets, as the core's demand, the pressure it was
   held at (+ ``held_margin_bar``): the core's command is then what the wheel gets (its actuator model and
   estimator stay true) and its adaptation pauses while clipped (the core's anti-windup).
5. **Activation and release per wheel.**  ABS takes a wheel over when its slip reaches ``activate_slip``, or when
   its circumferential deceleration passes ``-activate_decel_mps2`` (the -a threshold) with at least
   ``activate_decel_min_slip``.  It leaves it after ``release_s`` during which the core asked no less than the
   driver, the slip stayed below ``release_slip`` and the wheel's acceleration below ``+release_accel_mps2``
   (the +a threshold: a wheel still spinning up is still in a control cycle); at once when the pedal is released
   or the reference falls below ``abs_min_speed_mps``.  An ABS wheel gets ``min(pedal, core command)``; a wheel
   ABS has left gets the driver's pressure back at ``handback_rate_bar_per_s`` from its last command (a jump to the
   master cylinder's pressure near standstill would yaw a split-mu car whose driver still counter-steers).
   Each core's slip target is :mod:`ecu.core.peak_seek`'s (``peak_seek``): the front wheels seek the peak of the
   front axle's force-slip curve with a dither, the force measured by the car's deceleration (the inertial
   sensor's a_x, offset removed), the rear wheels take their side's front target; ``targets`` there.
6. **Rear axle select-low:** while a rear wheel is in ABS, both rear wheels get the lower of their pressures (the
   rear axle keeps its side force: the car stays stable).  Off split mu (the front mu-hat as in 8.), a rear wheel
   a re-anchoring (9.) freed gets its core's pressure, at most ``anchor_recover_lead_frac`` above the other's
   (which keeps at most its pressure of then), until its slip is back at ``anchor_recover_slip_frac`` of the
   other's: at the other's it would creep up a low-mu curve's flat top for seconds.
7. **EBD** while no rear wheel is in ABS: a rear slip ``ebd_slip_diff_on`` above the mean front slip holds the rear
   pressure, ``ebd_slip_diff_dump`` above lowers it at ``ebd_dump_rate_bar_per_s``; once the difference is below
   ``ebd_slip_diff_on`` again the limit rises at ``ebd_rise_rate_bar_per_s`` until the driver's pressure is reached.
8. **Front yaw-moment build-up delay** (split-mu): while one front wheel is in ABS above
   ``yaw_delay_min_speed_mps``, the other front wheel's pressure may lead it by at most ``yaw_delay_rate x (time
   since the first entered ABS)`` (at most ``yaw_delay_lead_max_bar``): the yaw moment of the brake-force
   difference builds up slowly enough for the driver's counter-steering.  On a split surface (the cores' mu-hat:
   the ABS wheel's at most ``split_mu_low_max``, the other's at least ``split_mu_ratio`` times it) the high-mu
   wheel's slip is also governed to at most ``split_slip_max`` (its pressure moves at
   ``split_governor_rate_bar_per_s``, never above what it lets through nor below the low-mu wheel's): near the peak
   a tyre loses little braking force at lower slip but keeps far more lateral force, which is what the driver
   steers with.  ``front_strategy`` "individual" drops the delay, "select_low" gives both front wheels the lower
   pressure while either is in ABS (the two comparisons of a split-mu report).
9. **Re-anchoring:** the rear wheel the reference names (``reference.anchor_wheel``) gets
   ``anchor_pressure_frac`` of its pressure for that short time, plus the pressure whose torque decelerates the
   wheel's own inertia with the car (``J |a_ref| / (r gain)``: the tyre then carries no force, so the wheel reads
   the car's speed with no slip either way); its core is not updated meanwhile (its command is
   not what the wheel gets) and forgets its estimator window afterwards (``torque_unknown``).
10. **Low-speed floor** (:mod:`ecu.core.low_speed_floor`): below the cores' adaptation speed a wheel in ABS gets
    at least ``low_speed_floor_frac`` of its mean command above it, until its slip or deceleration heads to a lock.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from ecu.config import ControllerConfig
from ecu.config4w import FRONT_STRATEGIES, FourChannelConfig
from ecu.core.controller import AbsController, EcuMode
from ecu.core.degraded import Degraded
from ecu.core.ebd import RearEbd
from ecu.core.input_supervision import InputSupervision
from ecu.core.low_speed_floor import LowSpeedFloor
from ecu.core.peak_seek import PeakSeek
from ecu.core.reference_speed import ReferenceSpeed

try:  # the compiled update (setup.py builds it where a C compiler is found; four_channel_kernel.c)
    from ecu.core._native import four_channel_kernel as _kernel
except ImportError:  # pragma: no cover - depends on the install
    _kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # run the Python reference (A/B runs, bisecting a difference)
    _kernel = None  # type: ignore[assignment]
#: Which update the four-channel logic runs: "compiled" (four_channel_kernel.c) or "python" (PyFourChannelAbs).
KERNEL = "compiled" if _kernel is not None else "python"

CONTROLLERS = ("acs", "acm")
_LOAD_SCALE_MIN = 0.2
_NOT_HELD = 1e9


_DEGRADED = tuple(Degraded)
_ACTIVE, _PASSIVE, _FAILSAFE = EcuMode.ACTIVE, EcuMode.PASSIVE, EcuMode.FAILSAFE


class PyFourChannelAbs(InputSupervision, RearEbd, LowSpeedFloor):
    """Four MMAC cores, the reference speed and the production logic (module docstring). The reference of the
    compiled ``FourChannelAbs`` (four_channel_kernel.c; bit-identical, tests/test_four_channel_kernel.py)."""

    def __init__(self, config: FourChannelConfig, controller: ControllerConfig, kind: str = "acm") -> None:
        if kind not in CONTROLLERS:
            raise ValueError(f"controller: expected one of {CONTROLLERS}, got {kind!r}")
        self.config = config
        self.controller = controller
        self.kind = kind
        c = config
        car = c.car
        self.cores = [AbsController(controller, multiple_models=(kind == "acm")) for _ in range(4)]
        self.reference = ReferenceSpeed(config)
        self._dt = c.period_s
        self._gain = (car.brake_gain_front_nm_per_bar, car.brake_gain_front_nm_per_bar,
                      car.brake_gain_rear_nm_per_bar, car.brake_gain_rear_nm_per_bar)
        wb = car.wheelbase_m
        m, g = car.mass_kg, car.gravity_mps2
        self._fz_static = (0.5 * m * g * car.cog_to_rear_axle_m / wb, 0.5 * m * g * car.cog_to_front_axle_m / wb)
        self._fz_shift_per_mps2 = 0.5 * m * car.cog_height_m / wb  # per wheel
        self._fz_nom = controller.vehicle.normal_load_n
        self._core_r = controller.vehicle.wheel_radius_m
        self._car_r = car.wheel_radius_m
        self._decel_max = 1.2 * g
        self._release_n = max(1, int(round(c.release_s / self._dt)))
        self._thresholds = (c.activate_slip, -c.activate_decel_mps2, c.activate_decel_min_slip, c.release_slip,
                            c.release_accel_mps2)
        self._abs_min_v = c.abs_min_speed_mps
        self._yaw_min_v = c.yaw_delay_min_speed_mps
        self._idle = c.reference.pedal_idle_bar
        self._front = FRONT_STRATEGIES.index(c.front_strategy)
        self._lost_frac = c.lost_sensor_pressure_frac
        self._anchor_frac = c.reference.anchor_pressure_frac
        self._anchor_inertia = controller.vehicle.wheel_inertia_kgm2 / controller.vehicle.wheel_radius_m
        self._yaw_step = c.yaw_delay_rate_bar_per_s * self._dt
        self._lead_max = c.yaw_delay_lead_max_bar
        self._ebd_dump = c.ebd_dump_rate_bar_per_s * self._dt
        self._ebd_on, self._ebd_diff_dump = c.ebd_slip_diff_on, c.ebd_slip_diff_dump
        self._degraded_members, self._modes = _DEGRADED, (_ACTIVE, _PASSIVE, _FAILSAFE)  # what the kernel sets
        self._ebd_rise = c.ebd_rise_rate_bar_per_s * self._dt
        self.pressure_cmd_bar = [0.0] * 4
        self.slip = [0.0] * 4
        self.mu_hat = [0.0] * 4
        self.active_model = [0] * 4
        self.abs_active = [False] * 4
        self.switches = [0] * 4
        self.switch_events: list[tuple[int, int, int]] = []  # (cycle, wheel, model switched to)
        self.load_n = [0.0] * 4
        self._release_run = [0] * 4
        self._core_p = [0.0] * 4
        self._held = [_NOT_HELD] * 4
        self._handback = [-1.0] * 4
        self._handback_step = c.handback_rate_bar_per_s * self._dt
        self._held_margin = c.held_margin_bar
        self._lead = [0.0, 0.0]
        self._gov = [-1.0, -1.0]
        self._split_on = c.split_slip_max < 1.0
        self._split_slip = c.split_slip_max
        self._split_ratio = c.split_mu_ratio
        self._split_low = c.split_mu_low_max
        self._gov_down = c.split_governor_rate_bar_per_s * self._dt
        self._gov_up = c.split_governor_rate_bar_per_s * self._dt
        self._recover_lead = 1.0 + c.anchor_recover_lead_frac
        self._recover_slip = c.anchor_recover_slip_frac
        self.seek = PeakSeek(c, controller)
        self._supervision_init(c)
        self._floor_init(c, controller)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Power-up: no faults, no ABS, reference and cores at their power-up state."""
        for core in self.cores:
            core.reset()
        self.reference.reset()
        for i in range(4):
            self.pressure_cmd_bar[i] = 0.0
            self.slip[i] = 0.0
            self.mu_hat[i] = self.cores[i].mu_hat
            self.active_model[i] = 0
            self.abs_active[i] = False
            self.switches[i] = 0
            self.load_n[i] = self._fz_static[i // 2]
            self._release_run[i] = 0
            self._core_p[i] = 0.0
            self._held[i] = _NOT_HELD
            self._handback[i] = -1.0
        self.seek.reset()
        self._supervision_reset()
        self._floor_reset()
        self.switch_events.clear()
        self._lead[0] = self._lead[1] = 0.0
        self._gov[0] = self._gov[1] = -1.0
        self.ebd_active = False
        self._ebd_limit = 0.0
        self.degraded = Degraded.NORMAL
        self.abs_warning_lamp = False
        self.ebd_warning_lamp = False
        self.mode = EcuMode.PASSIVE
        self.cycle = 0
        self._prev_anchor = -1
        self._recover, self._recover_cap = -1, 0.0  # the freed rear wheel; the other's pressure then (its cap)

    @property
    def reference_speed_mps(self) -> float:
        return self.reference.speed_mps

    @property
    def reference_accel_mps2(self) -> float:
        return self.reference.accel_mps2

    @property
    def accel_offset_mps2(self) -> float:
        return self.reference.offset_mps2

    @property
    def radius_scale(self) -> list[float]:
        return self.reference.radius_scale

    @property
    def anchor_wheel(self) -> int:
        return self.reference.anchor_wheel

    # ------------------------------------------------------------------ cycle
    def update(self, wheel_speed_radps: Sequence[float], wheel_valid: Sequence[bool], pedal_pressure_bar: float,
               accel_x_mps2: float, accel_y_mps2: float, yaw_rate_radps: float, inertial_valid: bool,
               wheel_received: Sequence[bool] | None = None, inertial_received: bool | None = None, /) -> list[float]:
        """One period; returns the four pressure commands in bar (a list this object owns and reuses).
        ``wheel_received[i]`` / ``inertial_received``: the wheel's / the inertial sensor's frame came this period
        (None: it did, as in an offline run, whose samples always come); a missing frame is judged as a comm
        fault, not the sensor's (:mod:`ecu.core.input_supervision`)."""
        self.cycle += 1
        pedal = pedal_pressure_bar if pedal_pressure_bar == pedal_pressure_bar and pedal_pressure_bar > 0.0 else 0.0
        braking = pedal > self._idle
        ok = self._wheel_ok
        ref = self.reference
        lost = self._lost  # a wheel whose sensor or frame is lost
        active = self.abs_active
        # 1. input supervision
        self._supervise_wheels(wheel_speed_radps, wheel_valid, wheel_received, braking)
        inertial_ok = self._supervise_inertial(accel_x_mps2, accel_y_mps2, yaw_rate_radps, inertial_valid,
                                               inertial_received)
        # 2. degraded mode (0 normal .. 3 no function)
        f0, f1, f2, f3 = lost
        n_lost = f0 + f1 + f2 + f3
        if n_lost == 0:
            deg = 0
        elif n_lost == 1:
            deg = 1
        elif not (f0 and f1) and not (f2 and f3):
            deg = 2
        else:
            deg = 3
        self.degraded = _DEGRADED[deg]
        self.abs_warning_lamp = deg != 0
        self.ebd_warning_lamp = deg == 3
        # 3. reference speed and dynamic loads
        abs_any = active[0] or active[1] or active[2] or active[3]
        v_ref = ref.update(wheel_speed_radps, ok, self._ax, self._ay, inertial_ok, braking, abs_any)
        a = ref.accel_mps2
        if a < -self._decel_max:
            a = -self._decel_max
        elif a > 0.0:
            a = 0.0
        shift = self._fz_shift_per_mps2 * a  # < 0 while braking: the front gains, the rear loses
        out = self.pressure_cmd_bar
        core_p = self._core_p
        v_wheel = ref.wheel_speed_mps
        w_acc = ref.wheel_accel_mps2
        regulate = deg <= 1 and braking and v_ref >= self._abs_min_v
        aw = ref.anchor_wheel
        pw = self._prev_anchor
        if pw >= 0 and pw != aw:
            # the torque of the anchored period was not the core's: its estimator forgets that window
            self.cores[pw].torque_unknown()
            self.cores[pw].sample_gap()
            if pw >= 2:
                self._recover = pw
                self._recover_cap = out[pw ^ 1]
        self._prev_anchor = aw
        on_slip, on_decel, on_decel_slip, off_slip, off_accel = self._thresholds
        pk = self.seek
        seek = pk.enabled
        if seek:
            pk.begin(self.cycle, braking, active[0] or active[1], self.mu_hat, inertial_ok)
            seek = pk.on
        fz_nom, core_r, held_margin = self._fz_nom, self._core_r, self._held_margin
        slips, mu_hat, models = self.slip, self.mu_hat, self.active_model
        held_p, release_run, handback = self._held, self._release_run, self._handback
        # 4.-5. per wheel: core, activation, release
        for i in range(4):
            gain = self._gain[i]
            fz0 = self._fz_static[i >> 1]
            fz = fz0 - shift if i < 2 else fz0 + shift
            if fz < _LOAD_SCALE_MIN * fz0:
                fz = _LOAD_SCALE_MIN * fz0
            self.load_n[i] = fz
            was = active[i]
            if not ok[i]:
                core_p[i] = pedal
                self.cores[i].sample_gap()  # it does not run now: its next difference spans more than a period
                if lost[i] or not regulate:  # a sample missing, the wheel not lost: stays in ABS, holds (below)
                    active[i] = False
                release_run[i] = 0
                continue
            if i == aw:
                continue  # the re-anchored wheel is not what its core commands: the core waits (its last state)
            s = fz / fz_nom
            core = self.cores[i]
            if pk.enabled:
                core.slip_target = pk.target(i, active[i], v_ref)
            # a wheel an axle strategy held below its core's command last period: the core's demand is that pressure
            # (+ one period's build), so its command is what the wheel gets and its adaptation stops while clipped
            held = held_p[i] + held_margin
            demand = pedal if held > pedal else held
            u = core.update(v_wheel[i] / core_r, v_ref, demand * gain / s)
            p = u * s / gain
            core_p[i] = p
            slip = core.slip
            slips[i] = slip
            mu_hat[i] = core.mu_hat
            models[i] = core.active_model
            if core.switched_to:
                self.switches[i] += 1
                self.switch_events.append((self.cycle, i, core.switched_to))
            if not regulate:
                active[i] = False
                release_run[i] = 0
            elif not active[i]:
                if slip >= on_slip or (w_acc[i] <= on_decel and slip >= on_decel_slip):
                    active[i] = True
                    release_run[i] = 0
            elif p >= pedal - 1e-9 and slip < off_slip and w_acc[i] < off_accel:
                release_run[i] += 1
                if release_run[i] >= self._release_n:
                    active[i] = False
                    release_run[i] = 0
            else:
                release_run[i] = 0
            if was and not active[i] and braking:
                handback[i] = out[i]  # last period's command: the driver's pressure returns from there
        if seek and active[0] and active[1] and held_p[0] == _NOT_HELD and held_p[1] == _NOT_HELD and aw < 0:
            # the car's deceleration measures the tyres' force (peak_seek), no brake gain in it; not while a rear
            # wheel is re-anchored (its force drops by what the ECU took from it, not by the front slip)
            ld = self.load_n
            pk.record(0.5 * (slips[0] + slips[1]), ref.offset_mps2 - self._ax,
                      (ld[0] + ld[1]) / (ld[0] + ld[1] + ld[2] + ld[3]), v_ref)
        for i in range(4):
            hb = handback[i]
            if hb >= 0.0:
                hb += self._handback_step
                handback[i] = hb if hb < pedal and braking else -1.0
            if not ok[i] and not lost[i] and regulate:
                # a sample missing, the wheel not yet lost: hold the last command (``out`` still holds it)
                if out[i] > pedal:
                    out[i] = pedal
                continue
            p = core_p[i]
            p = p if active[i] and p < pedal else pedal
            out[i] = p if handback[i] < 0.0 or p < handback[i] else handback[i]
        # reduced strategy: a lost wheel gets a share of the other wheel of its axle
        if deg == 1:
            for i in range(4):
                if lost[i]:
                    out[i] = self._lost_frac * out[i ^ 1]
        # 6.-7. rear axle: select-low in ABS, else EBD
        rear_abs = active[2] or active[3]
        if deg <= 1 and rear_abs:
            lo = out[2] if out[2] < out[3] else out[3]
            rc = self._recover
            m0, m1, sr, sl = mu_hat[0], mu_hat[1], self._split_ratio, self._split_low
            if rc >= 0 and (deg or aw >= 0 or not active[rc] or slips[rc] >= self._recover_slip * slips[rc ^ 1] or
                            (m0 >= sr * m1 and m1 <= sl) or (m1 >= sr * m0 and m0 <= sl)):
                rc = self._recover = -1
            if rc >= 0:
                # the re-anchored rear wheel spins back down on its own core's pressure (module docstring, 6.)
                out[rc ^ 1] = lo = lo if lo < self._recover_cap else self._recover_cap
                top = lo * self._recover_lead
                out[rc] = out[rc] if out[rc] < top else top
            else:
                out[2] = out[3] = lo
            self.ebd_active = False
            self._ebd_limit = lo
        elif deg <= 2 and braking:
            self._ebd(out, pedal)
        else:
            self.ebd_active = False
        # 8. front yaw-moment build-up delay (or the comparison strategies)
        if self._front == 2:
            if active[0] or active[1]:
                lo = out[0] if out[0] < out[1] else out[1]
                out[0] = out[1] = lo
        elif self._front == 0 and deg == 0 and v_ref >= self._yaw_min_v:
            for i in range(2):
                j = 1 - i
                if active[j] and braking:
                    lead = self._lead[i] + self._yaw_step
                    self._lead[i] = lead if lead < self._lead_max else self._lead_max
                    lim = out[j] + self._lead[i]
                    if out[i] > lim:
                        out[i] = lim
                    mj = mu_hat[j]
                    if self._split_on and mu_hat[i] >= self._split_ratio * mj and mj <= self._split_low:
                        # split mu: the high-mu wheel's slip is governed below the core's target, where its tyre
                        # still has lateral force for the driver's counter-steering
                        gv = self._gov[i]
                        if gv < 0.0:
                            gv = out[i]
                        if slips[i] > self._split_slip:
                            gv -= self._gov_down
                        else:
                            # rises with the pressure it lets through, not above it: it must bite at once
                            top = out[i] + self._gov_up
                            gv = gv + self._gov_up if gv + self._gov_up < top else top
                        gv = out[j] if gv < out[j] else (pedal if gv > pedal else gv)
                        self._gov[i] = gv
                        if out[i] > gv:
                            out[i] = gv
                    else:
                        self._gov[i] = -1.0
                else:
                    self._lead[i] = 0.0
                    self._gov[i] = -1.0
        else:
            self._lead[0] = self._lead[1] = 0.0
        # 9. re-anchoring of the reference
        if aw >= 0 and regulate:
            # the torque that decelerates the wheel's own inertia with the car: the tyre then carries no force
            # and the wheel no slip (a wheel with no torque would be driven by its tyre, ~0.5 % fast on snow)
            p_inertia = self._anchor_inertia * (-a) / self._gain[aw]
            p = self._anchor_frac * out[aw] + p_inertia
            if p < out[aw]:
                out[aw] = p
        if self._floor_frac > 0.0:  # 10. low-speed floor
            self._floor(out, pedal, v_ref, active, slips, w_acc, on_decel, aw)
        held_p = self._held
        for i in range(4):
            held_p[i] = out[i] if ok[i] and active[i] and out[i] < core_p[i] - 1e-9 and i != aw else _NOT_HELD
        if pk.enabled:
            pk.end()
        if deg == 3:
            for i in range(4):
                out[i] = pedal
            self.mode = _FAILSAFE
        elif rear_abs or self.ebd_active or active[0] or active[1]:
            self.mode = _ACTIVE
        else:
            self.mode = _PASSIVE
        return out


if _kernel is not None:
    class FourChannelAbs(_kernel.FourChannelCore, PyFourChannelAbs):
        """:class:`PyFourChannelAbs` whose update is compiled (four_channel_kernel.c; bit-identical to it)."""
else:  # pragma: no cover - depends on the install
    FourChannelAbs = PyFourChannelAbs  # type: ignore[misc]
