"""Deliberately broken ECU builds for tests/test_hil_examples.py (loaded with [ecu] build = "builds.py:Class")."""

from ecu.app import EcuApplication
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

    def cycle(self, *a, **kw):
        out = super().cycle(*a, **kw)
        out[0] = mutate.counter_set("BrakeCmd", out[0], 0)
        return out


class FailSafeHoldsTorqueEcu(EcuApplication):
    """In FailSafe keeps commanding its last regulated torque instead of passing the driver's demand through."""

    held_nm = 0.0

    def cycle(self, *a, **kw):
        out = super().cycle(*a, **kw)
        cmd = codec.decode_brake_cmd(out[0])
        if cmd.ecu_mode == codec.EcuMode.FAIL_SAFE:
            out[0] = codec.encode_brake_cmd(self.held_nm, cmd.abs_active, int(cmd.ecu_mode), cmd.alive_counter,
                                            cmd.sensor_counter_echo, cmd.sensor_echo_valid)
        else:
            self.held_nm = cmd.brake_torque_cmd_nm
        return out
