"""The vehicle as a bus participant: answers the ECU's frames like a real car would.

Each control period the vehicle applies the latest valid BrakeCmd through its actuator (or, with no valid
command for ``command_timeout_s``, or an ECU that says FailSafe, the driver's demand: conventional braking),
integrates one period, and sends the WheelSpeed frame its sensor reads, plus PlantTruth at its DBC cycle time.

* real time: paced by ``FixedRateLoop`` on wall-clock time; a short pre-roll (cruising, no brake demand) lets
  the ECU's command stream start before braking does;
* lockstep: the vehicle sends WheelSpeed k and waits for the ECU's next BrakeCmd before integrating period k,
  so the run is deterministic and equal to the offline runner's with the DBC link.  If no command comes
  within ``lockstep_timeout_s`` (the ECU died), it falls back to conventional braking and stops waiting.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can

from ecu.comms import codec, dbc
from ecu.rt.fixed_rate_loop import FixedRateLoop, LoopRecord
from plant_hil.rig_vehicle import VehicleSim
from plant_hil.scenario import Scenario

FAILSAFE = int(codec.EcuMode.FAIL_SAFE)


@dataclass
class NodeStats:
    """Frames and events of one vehicle run, for the run's report."""

    sent_wheel: int = 0
    sent_truth: int = 0
    commands_used: int = 0
    fallback_periods: int = 0
    caught_up_periods: int = 0
    first_fallback_s: float | None = None
    latency_ns: list = field(default_factory=list)
    error: str = ""
    outcome: str = ""


class VehicleNode:
    """The vehicle on the bus. ``bus`` must deliver BrakeCmd frames (filters set by the caller)."""

    def __init__(self, scenario: Scenario, bus: can.BusABC, *, command_timeout_s: float = 0.005,
                 lockstep_timeout_s: float = 2.0):
        self.scenario = scenario
        self.bus = bus
        self.veh = VehicleSim(scenario)
        self.receiver = codec.Receiver(["BrakeCmd"])
        self.period_s = scenario.run.control_period_s
        self.command_timeout_s = command_timeout_s
        self.lockstep_timeout_s = lockstep_timeout_s
        self.stats = NodeStats()
        self._truth_every = max(1, round(dbc.cycle_time_s("PlantTruth") / self.period_s))
        self._counter = 0
        self._cmd: codec.BrakeCmd | None = None
        self._cmd_time_s = -1e9  # sim time of the last valid command
        self._sent_ns = [0] * 16  # send time of WheelSpeed by alive counter, for the latency figure
        self._lock_free_running = False

    # ------------------------------------------------------------------ frames
    def _send_wheel(self, demand_override: float | None = None) -> None:
        w, v, d = self.veh.measure()
        if demand_override is not None:
            d = demand_override
        msg = codec.encode_wheel_speed(w, v, d, True, self._counter)
        self._sent_ns[self._counter] = time.monotonic_ns()
        self.bus.send(msg)
        self._counter = (self._counter + 1) & 0x0F
        self.stats.sent_wheel += 1

    def _send_truth(self, fallback: bool) -> None:
        veh = self.veh
        car = veh.car
        self.bus.send(codec.encode_plant_truth(veh.time_s, car.distance_m, veh.mu_true, car.slip_now(),
                                               car.actuator.torque_nm, fallback))
        self.stats.sent_truth += 1

    def _take(self, msg: can.Message) -> bool:
        res = self.receiver.decode(msg)
        if type(res) is codec.BrakeCmd:
            self._cmd = res
            self._cmd_time_s = self.veh.time_s
            return True
        return False

    def _drain(self, limit: int = 64) -> None:
        recv = self.bus.recv
        for _ in range(limit):
            msg = recv(0.0)
            if msg is None:
                return
            self._take(msg)

    def _apply(self) -> None:
        """Integrate one period with the command in force, or conventional braking."""
        veh = self.veh
        cmd = self._cmd
        stale = veh.time_s - self._cmd_time_s > self.command_timeout_s + 1e-12
        if cmd is None or stale or int(cmd.ecu_mode) == FAILSAFE:
            fb = True
            torque, abs_active, mode = veh.brake_demand_nm, False, FAILSAFE if cmd is not None else 0
        else:
            fb = False
            torque, abs_active, mode = cmd.brake_torque_cmd_nm, cmd.abs_active, int(cmd.ecu_mode)
            self.stats.commands_used += 1
        if fb:
            self.stats.fallback_periods += 1
            if self.stats.first_fallback_s is None and veh.k > 0:
                self.stats.first_fallback_s = veh.time_s
        if veh.k % self._truth_every == 0:
            self._send_truth(fb)
        veh.apply(torque, abs_active, mode, fb)

    # ------------------------------------------------------------------ loops
    def run_lockstep(self, stop) -> str:
        """Send, wait for the answer, integrate; until the vehicle stops. Returns the outcome."""
        veh = self.veh
        recv = self.bus.recv
        timeout = self.lockstep_timeout_s
        while not veh.finished:
            if stop():
                return "stopped"
            self._send_wheel()
            if self._lock_free_running:
                self._drain()
            else:
                deadline = time.monotonic() + timeout
                got = False
                while not got:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    msg = recv(left)
                    if msg is None:
                        break
                    got = self._take(msg)
                    if got:
                        self.stats.latency_ns.append(time.monotonic_ns() - self._sent_ns[(self._counter - 1) & 0x0F])
                if not got:
                    # The ECU did not answer in wall time: conventional braking from here on, without waiting.
                    self._lock_free_running = True
                    self._cmd_time_s = -1e9
            self._apply()
        return "finished"

    def run_realtime(self, stop, preroll_s: float = 0.05, mode: str = "sleep") -> tuple[str, LoopRecord]:
        """Wall-clock paced run; returns the outcome and the loop's timing record."""
        n_pre = int(round(preroll_s / self.period_s))
        n = n_pre + self.veh.max_periods + 1
        loop = FixedRateLoop(self.period_s, n, mode=mode)
        state = {"pre": n_pre, "prev_k": -1}
        max_catch_up = 50  # periods integrated in one cycle after a stall (bounded work)

        def cycle(k: int, deadline_ns: int) -> bool:
            try:
                if state["pre"] > 0:
                    # Cruising before braking starts: the car is not integrated, the sensor frames flow.
                    self._drain()
                    self._send_wheel(demand_override=0.0)
                    state["pre"] -= 1
                    state["prev_k"] = k
                    return not stop()
                # After skipped deadlines (a stall), integrate the missed periods too, so simulated time keeps
                # pace with the wall clock; the ECU sees the gap as lost WheelSpeed frames.
                steps = k - state["prev_k"] if state["prev_k"] >= 0 else 1
                state["prev_k"] = k
                self._drain_with_latency()
                for _ in range(min(max(steps, 1), max_catch_up)):
                    self._apply()
                    if self.veh.finished:
                        return False
                if steps > 1:
                    self.stats.caught_up_periods += steps - 1
                self._send_wheel()
            except (can.CanError, OSError, ConnectionError) as exc:
                self.stats.error = f"{type(exc).__name__}: {exc}"
                return False
            return not stop()

        record = loop.run(cycle)
        if self.stats.error:
            return "bus_lost", record
        return ("finished" if self.veh.finished else "stopped"), record

    def _drain_with_latency(self, limit: int = 64) -> None:
        recv = self.bus.recv
        for _ in range(limit):
            msg = recv(0.0)
            if msg is None:
                return
            if self._take(msg):
                # Latency from the newest WheelSpeed sent before this command to its arrival here.
                self.stats.latency_ns.append(time.monotonic_ns() - self._sent_ns[(self._counter - 1) & 0x0F])
