"""The four-wheel vehicle as a bus participant: the rig's I/O of a four-channel ABS ECU.

The shape of ``plant_hil.nodes.vehicle_node.VehicleNode`` (and paced by the same loops,
``plant_hil.nodes.vehicle_runtime.run_lockstep`` / ``run_realtime``): each period it sends what its sensors read,
WheelSpeedFront (FL, FR, master-cylinder pressure) and WheelSpeedRear (RL, RR) every period and Inertial in the
periods ``k % n == 0`` (n = its GenMsgCycleTime in periods), then integrates one period holding the four pressures
of the newest valid BrakePressureCmd; VehicleTruth4W at its cycle time. Without a valid command for
``command_timeout_s``, or with one that says FailSafe or PressureCmdValid 0, ``veh.apply(None)``: the modulators
pass the master-cylinder pressure through (conventional braking, counted as fallback periods).

End-to-end latency is timed per WheelSpeedFront frame: BrakePressureCmd echoes the alive counter of the period's
WheelSpeedRear, which the pair shares (``SensorCounterEcho``), matched as the quarter car's node does. Sensor faults per wheel-speed sensor and for the
inertial sensor (``plant_hil.faults.wheel_sensor``) alter the measurements before they are encoded. In lockstep a
fault file's injector (``plant_hil.faults.injector``, on the four-wheel rig's frames) runs in this loop on
simulated time, as the quarter car's does: its copies follow each sensor frame and each command at once.

The rig is the fault-insertion unit for timing here too (``link_faults``, ``plant_hil.nodes.link_faults``): the
**sensor path** carries the period's WheelSpeedFront + WheelSpeedRear (and Inertial, in its periods) as one unit,
as a harness delay holds every sensor frame of a period alike (one draw per period: delayed, reordered or dropped
together, so the ECU never pairs a front frame with another period's rear one); the **command path** carries
BrakePressureCmd. Same model and time bases as the quarter car's: whole periods on simulated time in lockstep
(exact, repeatable), the cycle deadlines (sensor) and receive times (command) in real time. A delayed command's
echo is resolved on arrival at the rig, before the delay, so the latency record counts the delay in full.
"""

from __future__ import annotations

import time
from typing import Any

import can

from ecu.comms import codec, dbc
from ecu.rt.wall_clock import wall_minus_monotonic_ns
from ecu.rx_guard import GuardedReceiver
from plant_hil.faults.injector import Injector
from plant_hil.faults.wheel_sensor import SensorFaults
from plant_hil.nodes.link_faults import LinkFaultsConfig
from plant_hil.nodes.vehicle_node import NodeStats, VehicleNode
from plant_hil.runs.dbc_link4w import inertial_every
from plant_hil.vehicle.four_wheel import FourWheelVehicle
from plant_hil.vehicle.scenario import Scenario
from plant_hil.vehicle.scenario4w import FourWheelScenario

FAILSAFE = int(codec.EcuMode.FAIL_SAFE)
_Cmd = codec.BrakePressureCmd
_from_bytes = int.from_bytes


class VehicleNode4W(VehicleNode):
    """The four-wheel vehicle on the bus. ``bus`` must deliver BrakePressureCmd frames (filters set by the caller)."""

    COMMAND_FRAME = "BrakePressureCmd"
    COMMAND_TYPE = _Cmd

    def __init__(self, scenario: FourWheelScenario, bus: can.BusABC, *, command_timeout_s: float = 0.005,
                 lockstep_timeout_s: float = 2.0, sensor_faults: SensorFaults | None = None,
                 injector: Injector | None = None, link_faults: LinkFaultsConfig | None = None) -> None:
        # Not VehicleNode.__init__: that builds the quarter car. The attributes below are the ones its methods use.
        self.scenario = scenario  # type: ignore[assignment]
        self.bus = bus
        self.veh = FourWheelVehicle(scenario)  # type: ignore[assignment]
        self.receiver = GuardedReceiver([self.COMMAND_FRAME])
        self.period_s = scenario.run.control_period_s
        self.period_ns = round(self.period_s * 1e9)
        self.command_timeout_s = command_timeout_s
        self.lockstep_timeout_s = lockstep_timeout_s
        self.link_config = link_faults
        if injector is not None and injector.frames.vehicle != "four_wheel":
            raise ValueError(f"injector: one on the four-wheel rig's frames, got one on the {injector.frames.vehicle}'s")
        self.injector = injector
        self.links = None
        self.stats = NodeStats()
        self._truth_every = max(1, round(dbc.cycle_time_s("VehicleTruth4W") / self.period_s))
        self._inertial_every = inertial_every(self.period_s)
        self.alive_counter = 0
        self._period = 0  # frame pairs produced (the Inertial schedule: every n-th pair)
        self.cmd: codec.BrakePressureCmd | None = None  # type: ignore[assignment]
        self.cmd_time_s = -1e9
        self.lock_free_running = False
        self._wall_off_ns = wall_minus_monotonic_ns()
        self._clock = time.monotonic_ns
        self.sim_now_ns = 0
        self.cycle_deadline_ns = 0
        self._lockstep = False
        self._last_wired = -1
        self._brake_codec = codec.frame_codec("BrakePressureCmd")
        self.brake_id = self._brake_codec.frame_id
        self._encode_front = codec.frame_codec("WheelSpeedFront").encode
        self._encode_rear = codec.frame_codec("WheelSpeedRear").encode
        self._encode_inertial = codec.frame_codec("Inertial").encode
        self._encode_truth = codec.frame_codec("VehicleTruth4W").encode
        self._pressures = [0.0] * 4
        #: per-sensor faults applied to the measurements before they are encoded (plant_hil.faults.wheel_sensor)
        self.sensor_faults = sensor_faults
        self._w = [0.0] * 4
        self._valid = [True] * 4
        self._ivalid = [True]
        self._spare: FourWheelVehicle | None = None  # type: ignore[assignment]
        self.alloc(self.veh.max_periods + 16)

    # ------------------------------------------------------------------ frames
    def send_wheel(self, demand_override: float | None = None) -> int:
        """Produce this period's sensor frames (the pedal as measured: a four-wheel run rolls unbraked first, so
        ``demand_override`` is not needed); returns how many periods' frames went on the bus now (1 without a
        sensor path; with one 0 or more)."""
        del demand_override
        veh = self.veh
        veh.measure()
        w, valid, ivalid = self._w, self._valid, self._ivalid
        w[0], w[1], w[2], w[3] = veh.wheel_speed_radps
        valid[0] = valid[1] = valid[2] = valid[3] = ivalid[0] = True
        if self.sensor_faults is not None:
            self.sensor_faults(veh.k, w, valid, ivalid)
        counter = self.alive_counter
        k = self._period
        front = self._encode_front((w[0], w[1], veh.pedal_pressure_bar, valid[0], valid[1], True, counter))
        # RigPeriod: the vehicle period whose start state these frames measured (pre-roll frames: 0), so a run's
        # report can pair each vehicle period with the ECU cycle that used its frames, stalls included
        rear = self._encode_rear((w[2], w[3], valid[2], valid[3], veh.k & 0xFFFF, counter))
        self.alive_counter = (counter + 1) & 0x0F
        self._period = k + 1
        st = self.stats
        seq = st.produced_wheel
        st.produced_wheel = seq + 1
        if seq < self._cap:
            self._ctr_of_seq[seq] = counter
            self._produced_ns[seq] = self._clock()
            self._k_produced[seq] = veh.k
            self._payload[seq] = _from_bytes(front.data, "little", signed=True)
        ine = None
        if k % self._inertial_every == 0:
            ine = self._encode_inertial((veh.accel_x_mps2, veh.accel_y_mps2, veh.yaw_rate_radps, ivalid[0],
                                         (k // self._inertial_every) & 0x0F))
        links = self.links
        if links is None and self.injector is None:  # _wire_unit, inlined (a perfect link, no copies)
            if seq < self._cap:
                self._wire_ns[seq] = self._clock()
            if seq > self._last_wired:
                self._last_wired = seq
            send = self.bus.send
            send(front)
            st.sent_wheel += 1
            send(rear)
            if ine is not None:
                send(ine)
            return 1
        path = links.sensor if links is not None else None
        if path is None:
            self._wire_unit(front, rear, ine, seq)
            return 1
        # the period's frames as one unit; lockstep: simulated time, real time: this cycle's deadline (a delay of
        # n periods leaves exactly n cycles later, as the quarter car's does)
        now = self.sim_now_ns if self._lockstep else self.cycle_deadline_ns
        path.push((front, rear, ine, seq), now)
        sent = 0
        for (f, r, i, s), _, _ in path.pop_ready(now):
            self._wire_unit(f, r, i, s)
            sent += 1
        return sent

    def _wire_unit(self, front: can.Message, rear: can.Message, ine: can.Message | None, seq: int) -> None:
        """One period's sensor frames onto the bus, each followed by the injector's copies of it."""
        self._wire(front, seq)  # the latency record's wire time, and the injector's copies
        self._send_sensor(rear)
        if ine is not None:
            self._send_sensor(ine)

    def _send_sensor(self, msg: can.Message) -> None:
        self.bus.send(msg)
        if self.injector is not None:
            for bad in self._inject(msg):
                self.bus.send(bad)

    def _truth_frame(self, veh: FourWheelVehicle, fallback: bool) -> can.Message:  # type: ignore[override]
        return self._encode_truth((veh.time_s, veh.speed_mps, veh.yaw_rate_true_radps, veh.steering_angle_rad,
                                   veh.lateral_offset_m, fallback))

    def _brake_spare(self, spare: FourWheelVehicle) -> None:  # type: ignore[override]
        spare.apply(None)  # conventional braking: the driver's pressure on all four

    def _send_truth(self, fallback: bool) -> None:
        msg = self._truth_frame(self.veh, fallback)
        self.bus.send(msg)
        self.stats.sent_truth += 1
        if self.injector is not None:
            self._inject(msg)  # the injector's simulated clock

    def apply_period(self) -> None:
        """Integrate one period with the four pressures in force, or conventional braking (``apply(None)``)."""
        veh = self.veh
        cmd = self.cmd
        stale = veh.k * veh.period_s - self.cmd_time_s > self.command_timeout_s + 1e-12
        if cmd is None or stale or int(cmd.ecu_mode) == FAILSAFE or not cmd.pressure_cmd_valid:
            fb = True
            pressures: list[float] | None = None
        else:
            fb = False
            p = pressures = self._pressures
            p[0], p[1], p[2], p[3] = (cmd.pressure_cmd_fl_bar, cmd.pressure_cmd_fr_bar, cmd.pressure_cmd_rl_bar,
                                      cmd.pressure_cmd_rr_bar)
            self.stats.commands_used += 1
        if fb:
            self.stats.fallback_periods += 1
            if self.stats.first_fallback_s is None and veh.k > 0:
                self.stats.first_fallback_s = veh.time_s
        if veh.k % self._truth_every == 0:
            self._send_truth(fb)
        veh.apply(pressures)


def vehicle_node_class(four_wheel: bool) -> type[VehicleNode]:
    """The vehicle node class of a four-wheel or a quarter-car scenario (its ``COMMAND_FRAME``: the bus filter)."""
    return VehicleNode4W if four_wheel else VehicleNode


def vehicle_node(scenario: Scenario | FourWheelScenario, bus: can.BusABC, *,
                 sensor_faults: SensorFaults | None = None, **options: Any) -> VehicleNode:
    """The vehicle node of the scenario's kind on ``bus`` (filtered on its ``COMMAND_FRAME``); ``options`` are
    the nodes' common keywords (command_timeout_s, lockstep_timeout_s, link_faults, injector). Sensor faults per
    wheel exist on the four-wheel rig only."""
    if isinstance(scenario, FourWheelScenario):
        return VehicleNode4W(scenario, bus, sensor_faults=sensor_faults, **options)
    if sensor_faults is not None:
        raise ValueError("sensor faults: only with a four-wheel scenario (the quarter car has one wheel-speed "
                         "frame and no per-wheel sensors)")
    return VehicleNode(scenario, bus, **options)
