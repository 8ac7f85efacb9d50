"""The ECU's loops: the only code in the ECU that knows time and the bus.

* ``run_realtime``: read -> update -> write at a fixed rate on absolute deadlines (``ecu.rt.FixedRateLoop``),
  draining received frames without blocking, overruns detected and skipped, per-cycle timing recorded.
* ``run_lockstep``: one cycle per *accepted* WheelSpeed frame, on simulated time: deterministic and as fast as
  the bus goes. A rejected frame (a fault injector's copy, a babbling node) is counted and nothing else: it
  runs no cycle and sends no answer, so it can neither add ECU time nor put an extra BrakeCmd in front of the
  vehicle (issue 14: every copy used to add a cycle and an answer, and the vehicle took that answer for the
  next period's, one period of lag more per copy).

No rerun import, no helper thread: nothing competes with the loop for the GIL.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import can

from ecu.app import EcuApplication
from ecu.rt.fixed_rate_loop import FixedRateLoop, LoopRecord


class BusLost(RuntimeError):
    """The bus failed under the ECU (server gone, interface down)."""


@dataclass
class RunOutcome:
    """How a loop ended: reason ('stopped', 'idle', 'duration', 'bus_lost'), the loop record if real time."""

    reason: str
    record: LoopRecord | None = None
    error: str = ""


def _drain(bus: can.BusABC, app: EcuApplication, limit: int) -> int:
    """Hand every frame already received to the application, without blocking; at most ``limit``."""
    n = 0
    recv = bus.recv
    while n < limit:
        msg = recv(0.0)
        if msg is None:
            break
        app.on_frame(msg)
        n += 1
    return n


def run_realtime(app: EcuApplication, bus: can.BusABC, *, duration_s: float, stop, mode: str = "sleep",
                 precise_margin_s: float = 100e-6, max_frames_per_cycle: int = 64) -> RunOutcome:
    """Run the ECU at its period until ``stop()`` is true or ``duration_s`` has passed."""
    period_s = app.config.period_s
    n = max(1, int(duration_s / period_s))
    loop = FixedRateLoop(period_s, n, mode=mode, precise_margin_s=precise_margin_s)
    clock = time.monotonic_ns
    state = {"prev_k": -1, "prev_wake": 0, "prev_exec": 0, "error": ""}
    send = bus.send

    def cycle(k: int, deadline_ns: int) -> bool:
        wake = clock()
        if state["prev_k"] >= 0 and k != state["prev_k"] + 1:
            app.overruns += 1
        period = wake - state["prev_wake"] if state["prev_k"] >= 0 else 0
        try:
            _drain(bus, app, max_frames_per_cycle)
            for msg in app.cycle(wake - deadline_ns, state["prev_exec"], period):
                send(msg)
        except (can.CanError, OSError, ConnectionError) as exc:
            state["error"] = f"{type(exc).__name__}: {exc}"
            return False
        state["prev_k"] = k
        state["prev_wake"] = wake
        state["prev_exec"] = clock() - wake
        return not stop()

    record = loop.run(cycle)
    if state["error"]:
        return RunOutcome("bus_lost", record, state["error"])
    return RunOutcome("stopped" if record.stopped_by == "cycle_fn" else "duration", record)


def run_lockstep(app: EcuApplication, bus: can.BusABC, *, stop, idle_timeout_s: float = 30.0,
                 poll_s: float = 0.05) -> RunOutcome:
    """One ECU cycle per WheelSpeed frame the receive check accepts, until stopped or idle for too long.

    The vehicle (``plant_hil.vehicle_node``) sends frame k and waits for the command naming it
    (SensorCounterEcho); the frames it puts on the bus are the only ones the ECU accepts, one cycle each.
    """
    idle_since = time.monotonic()
    recv, send = bus.recv, bus.send
    rx = app.receiver
    try:
        while not stop():
            msg = recv(poll_s if app.diag is None else min(poll_s, 0.001))
            if msg is None:
                if app.diag is not None:  # no sensor frame: diagnostics still answer (ISO-TP timing)
                    for out in app.diag_service():
                        send(out)
                if time.monotonic() - idle_since > idle_timeout_s:
                    return RunOutcome("idle")
                continue
            idle_since = time.monotonic()
            accepted = rx.accepted
            app.on_frame(msg)
            if rx.accepted != accepted:
                for out in app.cycle():
                    send(out)
            elif app.diag is not None:
                for out in app.diag_service():
                    send(out)
    except (can.CanError, OSError, ConnectionError) as exc:
        return RunOutcome("bus_lost", None, f"{type(exc).__name__}: {exc}")
    return RunOutcome("stopped")
