"""The vehicle as a bus participant: answers the ECU's frames like a real car would.

Each control period the vehicle applies the latest valid BrakeCmd through its actuator (or, with no valid
command for ``command_timeout_s``, or an ECU that says FailSafe, the driver's demand: conventional braking),
integrates one period, and sends the WheelSpeed frame its sensor reads, plus VehicleTruth at its DBC cycle time.
The loops that pace it, lockstep and real time, are ``plant_hil.nodes.vehicle_runtime``'s.

* real time: paced by ``FixedRateLoop`` on wall-clock time; a short pre-roll (cruising, no brake demand) lets
  the ECU's command stream start before braking does;
* lockstep: the vehicle sends WheelSpeed k (and, with a fault file, the injector's copies, which run in this
  loop on simulated time: ``_inject``), then ``LockstepTick`` k, and waits for the ECU's BrakeCmd before
  integrating period k, so the run is deterministic and equal to the offline runner's with the DBC link. The
  ECU runs exactly one cycle per tick on what it received before it (``ecu.runtime.run_lockstep``) and sends
  exactly one BrakeCmd, so the first BrakeCmd after tick k is the answer to period k whatever else was on the
  bus (an ECU cycling per WheelSpeed frame would answer once more per injected copy, and the vehicle would take
  that answer for the next period's, one period of lag more per copy; a rejected or lost sensor frame is an
  empty ECU cycle, as in real time). The commands the injector copies reach our own receiver
  right after the genuine one (``_answer``), never the wait. If no answer comes within ``lockstep_timeout_s``
  (the ECU died), it falls back to conventional braking and stops waiting.

The rig is also the fault-insertion unit for timing (``plant_hil.nodes.link_faults``): with ``link_faults`` every
WheelSpeed frame passes the sensor path (delay / jitter / drop) before it goes on the bus, every BrakeCmd
received passes the command path before the vehicle takes it into force.  In lockstep the delays are whole
periods on simulated time (exact); the vehicle then waits for as many answers as it put frames on the bus.  In
real time the sensor path runs on the vehicle's cycle deadlines (a delay is rounded up to whole periods: the
vehicle only acts once per period) and the command path on each command's bus receive time (it takes effect at
the first vehicle cycle at or after receive time + delay).

End-to-end latency, per WheelSpeed frame (``latency_arrays``): BrakeCmd carries ``SensorCounterEcho``, the alive
counter of the sensor frame it was computed from; the first command naming a frame answers it.  Times on
CLOCK_MONOTONIC (ns): ``produced`` (the vehicle's send call, before the sensor path), ``wire`` (put on the bus,
after it), ``arrival`` (the answer's receive timestamp from python-can -- wall clock, converted -- plus the
command-path delay drawn for it), ``applied`` (the vehicle cycle that took it into force).  Matching is by a
4-bit counter: a command is attributed to the newest frame with its echo that was on the wire before the command
was on the bus, so an ECU answering a frame more than 16 frames older than that is timed against the newer one
(understated); the injected command-path delay never causes aliasing (the echo is resolved on arrival).
"""

from __future__ import annotations

import time
from array import array
from dataclasses import dataclass

import can
import numpy as np

from ecu.comms import codec, dbc
from ecu.rt.wall_clock import wall_minus_monotonic_ns
from ecu.rx_guard import GuardedReceiver
from plant_hil.nodes.link_faults import LinkFaults, LinkFaultsConfig
from plant_hil.vehicle.rig_vehicle import VehicleSim
from plant_hil.vehicle.scenario import Scenario

FAILSAFE = int(codec.EcuMode.FAIL_SAFE)
_BrakeCmd = codec.BrakeCmd
_from_bytes = int.from_bytes
_NONE = -1  # "not yet" in the per-frame latency arrays


@dataclass
class NodeStats:
    """Frames and events of one vehicle run, for the run's report."""

    sent_wheel: int = 0
    sent_truth: int = 0
    produced_wheel: int = 0
    commands_used: int = 0
    fallback_periods: int = 0
    caught_up_periods: int = 0
    stalls: int = 0  # real time: cycles that found deadlines skipped (the process or the machine stalled)
    longest_stall_periods: int = 0  # the most periods one stall skipped
    held_command_periods: int = 0  # periods integrated after a stall on the command held from before it
    first_fallback_s: float | None = None
    answers: int = 0  # commands that answered a sensor frame for the first time
    echo_repeats: int = 0  # valid commands naming a frame already answered (ECU held its command)
    echo_unmatched: int = 0  # valid echo naming no frame that was on the wire before the command was on the bus
    no_echo: int = 0  # valid commands without an echo (ECU had no sample yet)
    rx_timestamp_missing: int = 0  # commands whose bus gave no receive timestamp (pickup time used)
    error: str = ""
    outcome: str = ""


class VehicleNode:
    """The vehicle on the bus. ``bus`` must deliver BrakeCmd frames (filters set by the caller).

    ``link_faults``: timing faults on the sensor and command paths (None: a perfect link, the frames go straight
    to and from the bus).
    """

    #: the ECU's command frame this vehicle takes (its bus filter), and its decoded type
    COMMAND_FRAME = "BrakeCmd"
    COMMAND_TYPE: type = _BrakeCmd

    def __init__(self, scenario: Scenario, bus: can.BusABC, *, command_timeout_s: float = 0.005,
                 lockstep_timeout_s: float = 2.0, link_faults: LinkFaultsConfig | None = None, injector=None):
        self.scenario = scenario
        self.bus = bus
        self.veh = VehicleSim(scenario)
        # Rejected commands (an injector's copies, replays) move nothing, not even the counter check.
        self.receiver = GuardedReceiver([self.COMMAND_FRAME])
        self.period_s = scenario.run.control_period_s
        self.period_ns = round(self.period_s * 1e9)
        self.command_timeout_s = command_timeout_s
        self.lockstep_timeout_s = lockstep_timeout_s
        self.link_config = link_faults
        # Lockstep: the fault injector runs in the rig's loop (plant_hil.faults.injector.Injector), on simulated
        # time, so that its copies follow their genuine frame at once (see _inject).
        self.injector = injector
        self.links: LinkFaults | None = None
        self.stats = NodeStats()
        self._truth_every = max(1, round(dbc.cycle_time_s("VehicleTruth") / self.period_s))
        self.alive_counter = 0
        self.cmd: codec.BrakeCmd | None = None
        self.cmd_time_s = -1e9  # sim time of the last valid command
        self.lock_free_running = False
        self._wall_off_ns = wall_minus_monotonic_ns()
        self._clock = time.monotonic_ns
        self.sim_now_ns = 0  # lockstep: the paths run on simulated time
        self.cycle_deadline_ns = 0  # real time: the current cycle's absolute deadline (sensor path time base)
        self._lockstep = False
        self._last_wired = -1
        self._brake_codec = codec.frame_codec("BrakeCmd")
        self.brake_id = self._brake_codec.frame_id
        self._encode_wheel = codec.frame_codec("WheelSpeed").encode
        self._spare: VehicleSim | None = None  # real time: the pre-roll's rehearsal vehicle (rehearse)
        self.alloc(self.veh.max_periods + 16)

    # ------------------------------------------------------------------ bookkeeping
    def alloc(self, frames: int) -> None:
        """Preallocate the per-frame latency record (one slot per WheelSpeed frame produced)."""
        self._cap = frames
        blank = array("q", [_NONE]) * frames
        self._produced_ns = array("q", blank)
        self._wire_ns = array("q", blank)
        self._arrival_ns = array("q", blank)
        self._applied_ns = array("q", blank)
        self._k_produced = array("q", blank)
        self._k_applied = array("q", blank)
        self._ctr_of_seq = array("b", [-1]) * frames  # alive counter each produced frame carried
        self._payload = array("q", blank)  # the 8 bytes each produced frame carried (little endian, signed)

    def setup_links(self, lockstep: bool) -> None:
        self._lockstep = lockstep
        if self.link_config is not None and not self.link_config.is_identity:
            self.links = LinkFaults(self.link_config, quantum_ns=self.period_ns if lockstep else None,
                                    capacity=self._cap)
        else:
            self.links = None

    def _path_now(self) -> int:
        return self.sim_now_ns if self._lockstep else self._clock()

    def latency_arrays(self) -> dict[str, np.ndarray]:
        """Per WheelSpeed frame produced (index = frame sequence number), int64; -1 where it never happened.

        produced_ns / wire_ns / arrival_ns / applied_ns: CLOCK_MONOTONIC, see the module docstring;
        k_produced / k_applied: vehicle period index at production and when its answer took effect;
        payload: the frame's 8 data bytes as a little-endian int64 (what a receiver may accept as genuine).
        """
        n = min(self.stats.produced_wheel, self._cap)
        view = lambda a: np.frombuffer(a, dtype=np.int64)[:n].copy()  # noqa: E731
        return {"produced_ns": view(self._produced_ns), "wire_ns": view(self._wire_ns),
                "arrival_ns": view(self._arrival_ns), "applied_ns": view(self._applied_ns),
                "k_produced": view(self._k_produced), "k_applied": view(self._k_applied),
                "payload": view(self._payload)}

    # ------------------------------------------------------------------ frames
    def send_wheel(self, demand_override: float | None = None) -> int:
        """Produce this period's WheelSpeed frame; returns how many frames went on the bus now (link faults)."""
        w, v, d = self.veh.measure()
        if demand_override is not None:
            d = demand_override
        counter = self.alive_counter
        msg = self._encode_wheel((w, v, d, True, counter))
        self.alive_counter = (counter + 1) & 0x0F
        st = self.stats
        seq = st.produced_wheel
        st.produced_wheel = seq + 1
        if seq < self._cap:
            self._ctr_of_seq[seq] = counter
            self._produced_ns[seq] = self._clock()
            self._k_produced[seq] = self.veh.k
            self._payload[seq] = _from_bytes(msg.data, "little", signed=True)
        links = self.links
        if links is None:  # _wire, inlined (the common case: a perfect link)
            if seq < self._cap:
                self._wire_ns[seq] = self._clock()
            if seq > self._last_wired:
                self._last_wired = seq
            self.bus.send(msg)
            st.sent_wheel += 1
            if self.injector is not None:
                for bad in self._inject(msg):
                    self.bus.send(bad)
            return 1
        path = links.sensor
        if path is None:
            self._wire(msg, seq)
            return 1
        # Lockstep: simulated time. Real time: this cycle's deadline, so a delay of n periods is released exactly
        # n cycles later (the vehicle acts once per period; other delays are rounded up to its next cycle).
        now = self.sim_now_ns if self._lockstep else self.cycle_deadline_ns
        path.push((msg, seq), now)
        sent = 0
        for (m, s), _, _ in path.pop_ready(now):
            self._wire(m, s)
            sent += 1
        return sent

    def _wire(self, msg: can.Message, seq: int) -> None:
        if seq < self._cap:
            self._wire_ns[seq] = self._clock()
        if seq > self._last_wired:
            self._last_wired = seq
        self.bus.send(msg)
        self.stats.sent_wheel += 1
        if self.injector is not None:
            for bad in self._inject(msg):
                self.bus.send(bad)

    def _truth_frame(self, veh: VehicleSim, fallback: bool) -> can.Message:
        car = veh.car
        return codec.encode_plant_truth(veh.time_s, car.distance_m, veh.mu_true, car.slip_now(),
                                        car.actuator.torque_nm, fallback)

    def _send_truth(self, fallback: bool) -> None:
        msg = self._truth_frame(self.veh, fallback)
        self.bus.send(msg)
        self.stats.sent_truth += 1
        if self.injector is not None:
            self._inject(msg)  # the injector's simulated clock

    def _inject(self, msg: can.Message) -> list:
        """Lockstep fault injection: the copies the injector makes of ``msg``, on simulated time.

        As a separate node the injector lags under load, and a copy that arrives frames late is no longer the
        fault its file describes: a skip_counter copy (counter + 5) delivered 3-4 frames late lands inside the
        receiver's counter window and is accepted as genuine; the order also varies from run to run.
        In the rig's loop every copy follows its genuine frame at once and the run is repeatable.
        """
        return self.injector.on_frame(msg, self.sim_now_ns * 1e-9)

    def _rx_ns(self, msg: can.Message, now_ns: int) -> int:
        """The frame's bus receive time on CLOCK_MONOTONIC (python-can's wall-clock timestamp, converted)."""
        ts = getattr(msg, "timestamp", 0.0)
        if not ts:
            self.stats.rx_timestamp_missing += 1
            return now_ns
        return round(ts * 1e9) - self._wall_off_ns

    def _resolve_echo(self, echo: int, rx_ns: int) -> int:
        """Sequence number of the frame a command names: the newest frame with alive counter ``echo`` that was on
        the wire before the command was on the bus (``rx_ns``); -1 if there is none.

        The rx bound matters after a stall: by the time the vehicle drains a command it may have sent 16 more
        frames, and the newest one with that counter would then postdate the command.
        """
        # The alive counter counts sensor periods, and periods integrated after a stall send no frame, so the
        # counter is not the sequence number mod 16: look the counter up, newest frame first (bounded).
        wire, ctr = self._wire_ns, self._ctr_of_seq
        seq = min(self._last_wired, self._cap - 1)
        if self._last_wired >= self._cap:
            return self._last_wired  # beyond the record: counted, not timed
        for _ in range(256):
            if seq < 0:
                return -1
            if ctr[seq] == echo:
                w = wire[seq]
                if 0 <= w <= rx_ns:
                    return seq
            seq -= 1
        return -1

    def _receive(self, msg: can.Message) -> bool:
        """A frame from the bus: through the command path (if faulty) into force. True if a valid command took
        effect now."""
        now = self._clock()
        rx = self._rx_ns(msg, now)
        path = self.links.command if self.links is not None else None
        if path is None:
            return self._take(msg, rx, None)
        # The echo is resolved on arrival at the rig, before the path's delay, so that the 4-bit counter only
        # has to span the ECU's response time, not the injected delays.
        peek = self._brake_codec.decode(msg)  # no counter check: that is the receiver's, after the path
        seq = self._resolve_echo(peek.sensor_counter_echo, rx) if (
            type(peek) is self.COMMAND_TYPE and peek.sensor_echo_valid) else None
        path.push((msg, rx, seq), self.sim_now_ns if self._lockstep else rx)
        return self.release_commands() > 0

    def release_commands(self) -> int:
        path = self.links.command if self.links is not None else None
        if path is None:
            return 0
        taken = 0
        for (msg, rx, seq), _, d in path.pop_ready(self._path_now()):
            taken += self._take(msg, rx + d, seq)
        return taken

    def _take(self, msg: can.Message, arrival_ns: int, seq: int | None) -> bool:
        """Validate a command and put it in force; the first command naming a sensor frame answers it."""
        res = self.receiver.decode(msg)
        if type(res) is not self.COMMAND_TYPE:
            return False
        self.cmd = res
        veh = self.veh
        self.cmd_time_s = veh.k * veh.period_s  # veh.time_s
        st = self.stats
        if not res.sensor_echo_valid:
            st.no_echo += 1
            return True
        if seq is None:
            echo, last = res.sensor_counter_echo, self._last_wired
            # the usual answer names the newest frame on the wire: _resolve_echo's first candidate, taken here
            if 0 <= last < self._cap and self._ctr_of_seq[last] == echo and 0 <= self._wire_ns[last] <= arrival_ns:
                seq = last
            else:
                seq = self._resolve_echo(echo, arrival_ns)
        if seq < 0:
            st.echo_unmatched += 1
        elif seq < self._cap and self._k_applied[seq] == _NONE:
            self._arrival_ns[seq] = arrival_ns
            self._applied_ns[seq] = self._clock()
            self._k_applied[seq] = veh.k
            st.answers += 1
        else:
            st.echo_repeats += 1
        return True

    def drain(self, limit: int = 64) -> None:
        recv = self.bus.recv
        for _ in range(limit):
            msg = recv(0.0)
            if msg is None:
                break
            self._receive(msg)
        self.release_commands()

    # ------------------------------------------------------------------ real time: the pre-roll's rehearsal
    def prepare_rehearsal(self) -> None:
        """Build the spare vehicle ``rehearse`` brakes (before the loop: building it costs more than a period)."""
        self._spare = type(self.veh)(self.scenario)

    def rehearse(self) -> None:
        """One braking period of the spare vehicle, its truth frame encoded, nothing sent: run in the last
        periods of the pre-roll, after their sensor frame, it leaves the braking path's code and data warm, so
        the first real braking period costs about a warm one (in-process after a 0.8 ms sleep: 55-66 us against
        95-135 us cold), not enough later to make its sensor frame miss the ECU's deadline 0.3 periods after its
        phase."""
        spare = self._spare
        if spare is None or spare.finished:
            return
        self._truth_frame(spare, True)
        self._brake_spare(spare)
        spare.measure()

    def _brake_spare(self, spare: VehicleSim) -> None:
        spare.apply(spare.brake_demand_nm, False, 0, True)

    def apply_period(self) -> None:
        """Integrate one period with the command in force, or conventional braking."""
        veh = self.veh
        cmd = self.cmd
        stale = veh.k * veh.period_s - self.cmd_time_s > self.command_timeout_s + 1e-12  # veh.time_s
        mode = int(cmd.ecu_mode) if cmd is not None else 0
        if cmd is None or stale or mode == FAILSAFE:
            fb = True
            torque, abs_active, mode = veh.brake_demand_nm, False, FAILSAFE if cmd is not None else 0
        else:
            fb = False
            abs_active = cmd.abs_active
            # An ECU that is not modulating leaves the driver's pressure through (open inlet valves): passive
            # or still waiting for its first sensor frame, the wheel gets the driver's demand.
            torque = cmd.brake_torque_cmd_nm if abs_active else veh.brake_demand_nm
            self.stats.commands_used += 1
        if fb:
            self.stats.fallback_periods += 1
            if self.stats.first_fallback_s is None and veh.k > 0:
                self.stats.first_fallback_s = veh.time_s
        if veh.k % self._truth_every == 0:
            self._send_truth(fb)
        veh.apply(torque, abs_active, mode, fb)


    # ------------------------------------------------------------------ lockstep answers
    def answer(self, msg: can.Message, inject: bool = True) -> None:
        """Lockstep: a BrakeCmd from the bus: takes it (or puts it on the command path), then the injector's copies.

        The copies reach our own receiver right after the genuine command (and the bus, for the log); the receive
        check rejects them and they move nothing (``ecu.rx_guard``).
        """
        path = self.links.command if self.links is not None else None
        if path is None:
            ts = getattr(msg, "timestamp", 0.0)  # _rx_ns, inlined: the clock is read only without a timestamp
            self._take(msg, round(ts * 1e9) - self._wall_off_ns if ts else self._rx_ns(msg, self._clock()), None)
        else:
            self._receive(msg)
        if inject and self.injector is not None:
            # the command's copies reach our receiver right after it (and the bus, for the log)
            for bad in self._inject(msg):
                self.bus.send(bad)
                self.answer(bad, inject=False)

