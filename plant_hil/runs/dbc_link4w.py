"""What the four-wheel rig's bus does to the numbers, without a bus: the frames of the DBC, encoded and decoded.

``simulate_4w(..., link=DbcLink4W())`` then equals a lockstep bus run (``plant_hil.nodes.vehicle4w_node`` with
``ecu.app4w``) bit for bit: the ECU sees every wheel speed and the pedal pressure through WheelSpeedFront/Rear,
the inertial sensor through the Inertial frame, sent (like the vehicle node sends it) in the periods
``k % n == 0`` with n its GenMsgCycleTime in periods and held in between, when the core is told "no new inertial
sample" (``inertial_valid`` False, as ``ecu.app4w`` tells it); the commands come back through BrakePressureCmd,
None (conventional braking) when the ECU says FailSafe, as the vehicle node reads it.
"""

from __future__ import annotations

from collections.abc import Sequence

from ecu.comms import codec, dbc
from ecu.core.controller import EcuMode

_FAILSAFE = int(EcuMode.FAILSAFE)


def inertial_every(period_s: float) -> int:
    """Periods between two Inertial frames (the DBC's GenMsgCycleTime over the control period)."""
    return max(1, round(dbc.cycle_time_s("Inertial") / period_s))


class DbcLink4W:
    """Offline stand-in for the four-wheel rig's bus (``plant_hil.runs.offline4w.Link4W``)."""

    def __init__(self, period_s: float = 1e-3) -> None:
        self._front = codec.frame_codec("WheelSpeedFront")
        self._rear = codec.frame_codec("WheelSpeedRear")
        self._inertial = codec.frame_codec("Inertial")
        self._cmd = codec.frame_codec("BrakePressureCmd")
        self._every = inertial_every(period_s)
        self._k = 0
        self._counter = 0
        self._w = [0.0] * 4
        self._valid = [False] * 4
        self._acc = [0.0, 0.0, 0.0]
        self._pedal = 0.0
        self._p = [0.0] * 4

    def to_ecu(self, wheel_speed_radps: Sequence[float], wheel_valid: Sequence[bool], pedal_pressure_bar: float,
               accel_x_mps2: float, accel_y_mps2: float, yaw_rate_radps: float, inertial_valid: bool
               ) -> tuple[list[float], list[bool], float, float, float, float, bool, None, bool]:
        """The ECU's inputs of this period as the frames deliver them (arguments and result in
        ``FourChannelAbs.update`` order: both wheel-speed frames come every period, the Inertial frame in its
        periods)."""
        k, ctr = self._k, self._counter
        w, v = wheel_speed_radps, wheel_valid
        f = self._front.decode(self._front.encode((w[0], w[1], pedal_pressure_bar, v[0], v[1], True, ctr)))
        r = self._rear.decode(self._rear.encode((w[2], w[3], v[2], v[3], k, ctr)))
        ow, ov = self._w, self._valid
        ow[0], ow[1], ow[2], ow[3] = f.wheel_speed_fl_radps, f.wheel_speed_fr_radps, r.wheel_speed_rl_radps, \
            r.wheel_speed_rr_radps
        ov[0], ov[1], ov[2], ov[3] = f.wheel_valid_fl, f.wheel_valid_fr, r.wheel_valid_rl, r.wheel_valid_rr
        self._pedal = f.master_cyl_pressure_bar
        fresh = False
        came = k % self._every == 0
        if came:
            i = self._inertial.decode(self._inertial.encode((accel_x_mps2, accel_y_mps2, yaw_rate_radps,
                                                             inertial_valid, (k // self._every) & 0x0F)))
            if i.inertial_valid:
                a = self._acc
                a[0], a[1], a[2] = i.accel_x_mps2, i.accel_y_mps2, i.yaw_rate_radps
                fresh = True
        self._k = k + 1
        self._counter = (ctr + 1) & 0x0F
        a = self._acc
        return ow, ov, self._pedal, a[0], a[1], a[2], fresh, None, came

    def to_plant(self, pressure_cmd_bar: Sequence[float], mode: int) -> list[float] | None:
        """The pressures the modulator receives, or None (conventional braking) when the ECU says FailSafe."""
        p = pressure_cmd_bar
        cmd = self._cmd.decode(self._cmd.encode((p[0], p[1], p[2], p[3], True, mode, 0, 0, False)))
        if int(cmd.ecu_mode) == _FAILSAFE or not cmd.pressure_cmd_valid:
            return None
        out = self._p
        out[0], out[1], out[2], out[3] = (cmd.pressure_cmd_fl_bar, cmd.pressure_cmd_fr_bar, cmd.pressure_cmd_rl_bar,
                                          cmd.pressure_cmd_rr_bar)
        return out


class DelayedCommandLink4W:
    """``DbcLink4W`` with the command path held a fixed ``command_delay_ms``: whole periods (lockstep rounding).

    Exactly what the lockstep rig does with a fixed ``[command_path] delay_ms`` (``plant_hil.nodes.vehicle4w_node``):
    the ECU sees every sensor frame on time, the vehicle takes the pressures computed n periods before and, in the
    first n periods (no command yet), brakes conventionally (None). A sensor-path delay has no offline equal: the
    bus's ECU runs an empty cycle when no frame came, the offline run updates its core every period.
    """

    def __init__(self, command_delay_ms: float, period_s: float = 1e-3) -> None:
        from plant_hil.nodes.link_faults import delay_periods

        self.inner = DbcLink4W(period_s)
        self.to_ecu = self.inner.to_ecu
        self.delay_periods = delay_periods(round(command_delay_ms * 1e6), round(period_s * 1e9))
        n = self.delay_periods
        self._ring = [[0.0] * 4 for _ in range(n)]  # preallocated: one slot per period in flight
        self._held = [False] * n  # slot i holds a command (False: conventional braking, or not yet one)
        self._i = 0
        self._out = [0.0] * 4

    def to_plant(self, pressure_cmd_bar: Sequence[float], mode: int) -> list[float] | None:
        """The pressures decided ``delay_periods`` periods ago (None before the first, or where that was None)."""
        cmd = self.inner.to_plant(pressure_cmd_bar, mode)
        if not self.delay_periods:
            return cmd
        i = self._i
        slot, out = self._ring[i], self._out
        was = self._held[i]
        out[0], out[1], out[2], out[3] = slot
        if cmd is not None:
            slot[0], slot[1], slot[2], slot[3] = cmd
        self._held[i] = cmd is not None
        self._i = (i + 1) % self.delay_periods
        return out if was else None
