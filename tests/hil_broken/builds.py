"""Deliberately broken ECU builds for tests/test_hil_examples.py (loaded with [ecu] build = "builds.py:Class").

They break the cycle where a real ECU would: its command (``command``, the cycle's critical path) or its
transmit path (``run_cycle``'s ``send``); ``cycle()`` goes through both."""

import threading
import time

from ecu.app import EcuApplication
from ecu.app4w import FourWheelEcuApplication
from ecu.comms import codec
from plant_hil.faults import mutate


class PedalStuckEcu(EcuApplication):
    """Reads the brake pedal as pressed (at least 500 N m) even when it is released."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        update = self.ctrl.update
        self.ctrl.update = lambda w, v, demand: update(w, v, max(demand, 500.0))


class FrozenCounterEcu(EcuApplication):
    """Sends every BrakeCmd with alive counter 0 (its E2E counter never runs)."""

    def command(self):
        return mutate.counter_set("BrakeCmd", super().command(), 0)


class FailSafeHoldsTorqueEcu(EcuApplication):
    """In FailSafe keeps commanding its last regulated torque instead of passing the driver's demand through."""

    held_nm = 0.0

    def command(self):
        msg = super().command()
        cmd = codec.decode_brake_cmd(msg)
        if cmd.ecu_mode == codec.EcuMode.FAIL_SAFE:
            return codec.encode_brake_cmd(self.held_nm, cmd.abs_active, int(cmd.ecu_mode), cmd.alive_counter,
                                          cmd.sensor_counter_echo, cmd.sensor_echo_valid)
        self.held_nm = cmd.brake_torque_cmd_nm
        return msg


#: cycles each broken build below runs normally first (20 ms at the 1 ms period)
HEALTHY_CYCLES = 20


class ExitsEcu(EcuApplication):
    """The application exits (status 3) in its cycle at 20 ms, as a crashing ECU process would."""

    def command(self):
        if self.cycle_count >= HEALTHY_CYCLES:
            raise SystemExit(3)
        return super().command()


_NEVER = threading.Event()


class HungEcu(EcuApplication):
    """Stops cycling at 20 ms: its cycle never returns (a bounded wait stands for forever)."""

    def command(self):
        if self.cycle_count >= HEALTHY_CYCLES:
            _NEVER.wait(60.0)
        return super().command()


class SlowEcu(EcuApplication):
    """Takes 3 ms of processor time in every 1 ms cycle (a busy loop): right answers, far too late."""

    def command(self):
        end = time.thread_time_ns() + 3_000_000
        for _ in range(100_000_000):  # bounded: a few hundred thousand turns reach the 3 ms
            if time.thread_time_ns() >= end:
                break
        return super().command()


class SilentEcu(EcuApplication):
    """Keeps cycling but sends nothing after 20 cycles (its transmit path dies)."""

    def run_cycle(self, send, *a, **kw):
        super().run_cycle(send if self.cycle_count < HEALTHY_CYCLES else _drop, *a, **kw)


def _drop(msg):
    """The dead transmit path: the frame goes nowhere."""


class HighSideUnmodulatedEcu(FourWheelEcuApplication):
    """Four channels: never modulates the front-left wheel (it gets the driver's pressure, whatever its slip), so
    on split mu with the left side on the high-mu surface the car yaws towards it."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        update = self.abs4.update

        def update_fl_unmodulated(w, valid, pedal_bar, *rest):
            cmd = update(w, valid, pedal_bar, *rest)
            cmd[0] = pedal_bar
            return cmd
        self.abs4.update = update_fl_unmodulated


class SilentEcu4W(FourWheelEcuApplication):
    """Four channels: keeps cycling but sends nothing after 20 cycles (its transmit path dies)."""

    def run_cycle(self, send, *a, **kw):
        super().run_cycle(send if self.cycle_count < HEALTHY_CYCLES else _drop, *a, **kw)


class NoFrontLeftStatusEcu4W(FourWheelEcuApplication):
    """Four channels: after 20 cycles its AbsWheelStatus round leaves out the front-left wheel (the frame keeps
    coming, for the other three)."""

    def run_cycle(self, send, *a, **kw):
        from ecu.comms import dbc

        status = dbc.message("AbsWheelStatus")

        def without_fl(msg):
            if (self.cycle_count >= HEALTHY_CYCLES and msg.arbitration_id == status.frame_id
                    and status.decode(bytes(msg.data), decode_choices=False)["WheelIndex"] == 0):
                return None
            return send(msg)

        super().run_cycle(without_fl, *a, **kw)


class HungEcu4W(FourWheelEcuApplication):
    """Four channels: stops cycling at 20 ms (its cycle never returns; a bounded wait stands for forever)."""

    def command(self):
        if self.cycle_count >= HEALTHY_CYCLES:
            _NEVER.wait(60.0)
        return super().command()
