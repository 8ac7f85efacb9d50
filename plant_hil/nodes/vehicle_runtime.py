"""The vehicle's loops: the only code of the vehicle node that knows time (like ``ecu.runtime`` for the ECU).

The node (``plant_hil.nodes.vehicle_node.VehicleNode``) does one period's work: ``drain`` what came, ``apply_period``
(integrate with the command in force or conventional braking), ``send_wheel`` what its sensor reads, ``answer``
a lockstep command. These functions pace it:

* ``run_lockstep``: send WheelSpeed k and the ``LockstepTick``, wait for the ECU's answer (at most
  ``lockstep_timeout_s`` of wall time, then conventional braking without waiting), integrate period k;
  deterministic, and equal to the offline runner's with the DBC link;
* ``run_realtime``: ``FixedRateLoop`` on the wall clock, a short pre-roll cruising before braking starts, and
  after a stall the missed periods integrated on the command held from before it.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from ecu.comms import codec
from ecu.rt.fixed_rate_loop import FixedRateLoop, LoopRecord
from plant_hil.nodes.vehicle_node import VehicleNode


def run_lockstep(node: VehicleNode, stop: Callable[[], bool]) -> str:
    """Send, tick, wait for the answer, integrate; until the vehicle stops. Returns the outcome."""
    node.setup_links(lockstep=True)
    veh = node.veh
    recv, send = node.bus.recv, node.bus.send
    brake_id = node.brake_id
    tick = codec.frame_codec("LockstepTick").encode
    timeout = node.lockstep_timeout_s
    monotonic = time.monotonic
    period_ns = node.period_ns
    links = node.links  # fixed for the run (setup_links above)
    send_wheel, answer, apply = node.send_wheel, node.answer, node.apply_period
    injector = node.injector  # fixed for the run
    while not veh.finished:
        if stop():
            return "stopped"
        node.sim_now_ns = veh.k * period_ns
        if links is not None:
            node.release_commands()  # delayed commands due this period
        if injector is not None:
            for bad in injector.babble_due(node.sim_now_ns * 1e-9):  # babble on simulated time
                send(bad)
                if bad.arbitration_id == brake_id:
                    node.answer(bad, inject=False)  # our own receiver hears it too
        send_wheel()
        send(tick((veh.k,)))  # end of period k: the ECU runs one cycle and answers once
        if node.lock_free_running:
            node.drain()
        else:
            # One blocking receive with the same timeout every period (the bus then sets its socket timeout
            # once, not per call); only a frame other than the answer (a copy, babble) costs a second one
            # on what is left of the deadline.
            deadline = monotonic() + timeout
            msg = recv(timeout)
            while True:
                if msg is not None and msg.arbitration_id != brake_id:
                    left = deadline - monotonic()
                    msg = recv(left) if left > 0 else None
                    continue
                if msg is None:
                    # The ECU did not answer in wall time: conventional braking from here on, without waiting.
                    node.lock_free_running = True
                    node.cmd_time_s = -1e9
                    break
                answer(msg)
                break
        apply()
    return "finished"



#: pre-roll periods (the last ones) that rehearse a braking period on a spare vehicle (VehicleNode.rehearse)
REHEARSAL_PERIODS = 20


def run_realtime(node: VehicleNode, stop: Callable[[], bool], preroll_s: float = 0.05,
                 mode: str = "sleep", on_cycle: Callable[[int, int], None] | None = None,
                 after_cycle: Callable[[], None] | None = None) -> tuple[str, LoopRecord]:
    """Wall-clock paced run; returns the outcome and the loop's timing record.  ``on_cycle(k, deadline_ns)``, if
    given, runs at the start of every cycle (slot ``k``; the first ``preroll_s`` of slots cruise), and
    ``after_cycle()`` after the cycle's sensor frame went out."""
    n_pre = int(round(preroll_s / node.period_s))
    # Slots to spare (the run ends when the vehicle does): stalls skip deadlines, and a catch-up integrates at
    # most max_catch_up periods at once, so an overloaded vehicle needs more slots than periods.
    n = 2 * (n_pre + node.veh.max_periods + 1) + 1000
    node.alloc(n + 16)
    node.setup_links(lockstep=False)
    node.prepare_rehearsal()
    loop = FixedRateLoop(node.period_s, n, mode=mode)
    state = {"pre": n_pre, "prev_k": -1}
    max_catch_up = 50  # periods integrated in one cycle after a stall (bounded work)

    def cycle(k: int, deadline_ns: int) -> bool:
        node.cycle_deadline_ns = deadline_ns
        try:
            if on_cycle is not None:
                on_cycle(k, deadline_ns)
            steps = k - state["prev_k"] if state["prev_k"] >= 0 else 1
            state["prev_k"] = k
            if steps > 1:
                # The alive counter counts sensor periods (slots), in the pre-roll too: the periods skipped
                # without a frame, also those beyond the catch-up's bound, show as lost frames to the ECU (E2E:
                # a jump beyond max delta is rejected once, then resynced), and a receiver can tell each frame's
                # slot from it.
                node.alive_counter = (node.alive_counter + steps - 1) & 0x0F
            node.drain()
            if k < state["pre"]:
                # Cruising before braking starts: the car is not integrated, the sensor frames flow; the last
                # periods rehearse a braking period on a spare car after their frame (node.rehearse).
                node.send_wheel(demand_override=0.0)
                if state["pre"] - k <= REHEARSAL_PERIODS:
                    node.rehearse()
            else:
                if node.links is not None and k - steps < state["pre"]:
                    node.links.start_clock(deadline_ns - (k - state["pre"]) * node.period_ns)  # vehicle time 0
                # After skipped deadlines (a stall), integrate the missed periods too, so simulated time keeps
                # pace with the wall clock; the ECU sees the gap as lost WheelSpeed frames.
                n_int = min(steps, max_catch_up)
                for j in range(n_int):
                    node.apply_period()
                    if node.veh.finished:
                        return False
                    if j < n_int - 1 and node.cmd is not None:
                        # A period integrated after a stall of the rig: the vehicle was not there to receive a
                        # command, so the one in force is held (the valves hold their state) and does not age
                        # towards the command timeout. The stall is counted (stalls, caught_up_periods,
                        # held_command_periods); a command missing while the vehicle ran still falls back.
                        node.cmd_time_s += node.period_s
                        node.stats.held_command_periods += 1
                if steps > 1:
                    node.stats.caught_up_periods += steps - 1
                    node.stats.stalls += 1
                    if steps - 1 > node.stats.longest_stall_periods:
                        node.stats.longest_stall_periods = steps - 1
                node.send_wheel()
            if after_cycle is not None:
                after_cycle()
        except (can.CanError, OSError, ConnectionError) as exc:
            node.stats.error = f"{type(exc).__name__}: {exc}"
            return False
        return not stop()

    # Frames queued while this process started (the ECU already cycles; the kernel queue holds a few and drops
    # the rest) answer no sensor frame and end in an alive-counter gap, which cost the first answers: discard
    # them and start the command counter check afresh.
    try:
        for _ in range(4096):
            if node.bus.recv(0.0) is None:
                break
    except (can.CanError, OSError, ConnectionError) as exc:
        node.stats.error = f"{type(exc).__name__}: {exc}"
        return "bus_lost", loop.run(lambda k, d: False, n_cycles=1)
    node.receiver.reset_counters()
    # slots on whole periods of the monotonic clock (the loop's): a rig's stall probes wake half a period
    # after them (plant_hil.testing.rt_link.PROBE_PHASE), away from the sensor frame and its answer
    period_ns = round(node.period_s * 1e9)
    record = loop.run(cycle, t0_ns=(time.monotonic_ns() // period_ns + 2) * period_ns)
    if node.stats.error:
        return "bus_lost", record
    return ("finished" if node.veh.finished else "stopped"), record
