"""The ECU's loops: the only code in the ECU that knows time and the bus.

* ``run_realtime``: read -> update -> write once per sensor period. Default (``SyncConfig.mode = "sensor"``,
  ``ecu.rt.sensor_sync``): the cycle is phase-locked to the WheelSpeed frame and released by its arrival, with
  a deadline of its own (a lost frame still gives an on-time cycle, on the fail-safe path). ``"free"``: a
  free-running fixed-rate loop on absolute deadlines (``ecu.rt.FixedRateLoop``), draining received frames
  without blocking. Both detect overruns and skip, and record per-cycle timing.
* ``run_lockstep``: one cycle per ``LockstepTick`` frame, on simulated time: deterministic and as fast as the bus
  goes. The vehicle ends each of its periods with a tick (after every frame it sent for that period); the ECU
  takes in what arrived before it, as the real-time loop drains what arrived before its deadline, and runs
  exactly one cycle. So a frame the receive check rejects (a fault injector's copy, a babbling node, a wrong CRC)
  adds no ECU cycle and no answer (a cycle per WheelSpeed frame would add one per copy, and the vehicle would
  take that answer for the next period's), and a lost or rejected sensor frame is an empty cycle the
  sensor supervision counts, as in real time. EcuTiming's execution time is then the cycle's processor time.

No rerun import, and one helper thread only: the NVM writer (``ecu.diag.nvm``), asleep in a blocking queue
get until a DTC or calibration block is handed over, and then mostly in file syscalls (which release the GIL).
"""

from __future__ import annotations

import select as _select
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Union

import can

from ecu.app import EcuApplication, overrides_cycle_only
from ecu.comms import dbc
from ecu.errors import AbsHilError
from ecu.rt.fixed_rate_loop import FixedRateLoop, LoopRecord
from ecu.rt.sensor_sync import SensorSyncedLoop, SyncConfig
from ecu.rt.wall_clock import wall_minus_monotonic_ns  # noqa: F401 - also this module's API

if TYPE_CHECKING:
    from ecu.app4w import FourWheelEcuApplication


#: Either ECU application: the quarter car's (ecu.app) or the four-channel one (ecu.app4w); the loops use what
#: both have (on_frame, cycle, receiver, config, diag, overruns, diag_service).
#: (The four-channel module is imported only where it is used: a quarter-car ECU does not load it.)
EcuApp = Union[EcuApplication, "FourWheelEcuApplication"]


def _sync_frame(app: EcuApp) -> str:
    """The frame whose arrival releases a sensor-synchronised cycle: the last sensor frame of a period."""
    return str(getattr(app, "sync_frame", "WheelSpeed"))


def _sensor_ids(app: EcuApp) -> frozenset[int]:
    """IDs of the sensor frames the application takes (every other frame may be a tester's)."""
    names: tuple[str, ...] = getattr(app, "rx_frames", ("WheelSpeed",))
    return frozenset(dbc.frame_id(n) for n in names)


class BusLost(AbsHilError, RuntimeError):
    """The bus failed under the ECU (server gone, interface down)."""


@dataclass
class RunOutcome:
    """How a loop ended: reason ('stopped', 'idle', 'duration', 'bus_lost'), the loop record if real time."""

    reason: str
    record: LoopRecord | None = None
    error: str = ""


def _run_cycle(app: EcuApp) -> Callable[..., None]:
    """What a loop calls once per cycle: ``app.run_cycle`` (the command sent first), or for a build that overrides
    ``cycle()`` alone (``ecu.app.overrides_cycle_only``) one that sends what its ``cycle()`` returns."""
    if not overrides_cycle_only(type(app)):
        return app.run_cycle
    cycle = app.cycle

    def run_cycle(send: Callable[[can.Message], object], lateness_ns: int = 0, exec_ns: int = 0,
                  period_ns: int = 0) -> None:
        for msg in cycle(lateness_ns, exec_ns, period_ns):
            send(msg)

    return run_cycle


def _drain(bus: can.BusABC, app: EcuApp, limit: int) -> int:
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


def _cycle_fn(app: EcuApp, bus: can.BusABC, state: dict[str, Any], stop: Callable[[], bool],
              clock: Callable[[], int], *, drain_limit: int | None) -> Callable[[int, int], bool]:
    """One real-time ECU cycle for a loop (``k``, and the ns the cycle's lateness counts from: its deadline, or
    the sensor frame that released it): receive what is queued (``drain_limit`` frames at most; None: the loop's
    wait already did), compute and send the command, then the cycle's bookkeeping and its frames
    (``run_cycle``). A bus error ends the run (``state["error"]``)."""
    send, run_cycle = bus.send, _run_cycle(app)
    # The previous cycle's slot, wake time and execution time are closure variables, not dict items: the cycle
    # reads and writes them on its own time.
    prev_k = -1
    prev_wake = prev_exec = 0

    def cycle(k: int, ref_ns: int) -> bool:
        nonlocal prev_k, prev_wake, prev_exec
        if state["error"]:
            return False
        wake = clock()
        if prev_k >= 0:
            if k != prev_k + 1:
                app.overruns += 1
            period = wake - prev_wake
        else:
            period = 0
        try:
            if drain_limit is not None:
                _drain(bus, app, drain_limit)
            run_cycle(send, wake - ref_ns, prev_exec, period)  # the command first, at once
        except (can.CanError, OSError, ConnectionError) as exc:
            state["error"] = f"{type(exc).__name__}: {exc}"
            return False
        prev_k = k
        prev_wake = wake
        prev_exec = clock() - wake
        return not stop()

    return cycle


def _outcome(record: LoopRecord, state: dict[str, Any]) -> RunOutcome:
    if state["error"]:
        return RunOutcome("bus_lost", record, state["error"])
    return RunOutcome("stopped" if record.stopped_by == "cycle_fn" else "duration", record)


def run_realtime(app: EcuApp, bus: can.BusABC, *, duration_s: float, stop: Callable[[], bool],
                 mode: str = "sleep",
                 precise_margin_s: float = 100e-6, max_frames_per_cycle: int = 64,
                 sync: SyncConfig | None = None) -> RunOutcome:
    """Run the ECU at its period until ``stop()`` is true or ``duration_s`` has passed.

    ``sync``: how the cycle follows the sensor (None: ``SyncConfig()``, phase-locked and frame-triggered).
    """
    sync = sync if sync is not None else SyncConfig()
    if sync.mode == "sensor":
        return _run_synced(app, bus, duration_s=duration_s, stop=stop, mode=mode, precise_margin_s=precise_margin_s,
                           max_frames_per_cycle=max_frames_per_cycle, sync=sync)
    period_s = app.config.period_s
    n = max(1, int(duration_s / period_s))
    loop = FixedRateLoop(period_s, n, mode=mode, precise_margin_s=precise_margin_s)
    clock = time.monotonic_ns
    state: dict[str, Any] = {"error": ""}
    record = loop.run(_cycle_fn(app, bus, state, stop, clock, drain_limit=max_frames_per_cycle))
    return _outcome(record, state)


def _run_synced(app: EcuApp, bus: can.BusABC, *, duration_s: float, stop: Callable[[], bool], mode: str,
                precise_margin_s: float, max_frames_per_cycle: int, sync: SyncConfig) -> RunOutcome:
    """The sensor-synchronised real-time loop (``ecu.rt.sensor_sync``): the cycle is released by the first
    accepted WheelSpeed frame of its window, or by its own deadline."""
    period_s = app.config.period_s
    n = max(1, int(duration_s / period_s))
    loop = SensorSyncedLoop(period_s, n, sync, mode=mode, precise_margin_s=precise_margin_s)
    period_ns = loop.period_ns
    clock = time.monotonic_ns
    recv = bus.recv
    receiver = app.receiver
    on_frame = app.on_frame
    sync_name = _sync_frame(app)
    wheel_id = dbc.frame_id(sync_name)
    sync_tracker = receiver.trackers[sync_name]  # accepted frames of the releasing frame alone
    wall_off = wall_minus_monotonic_ns()
    state: dict[str, Any] = {"error": "", "multi": 0}

    try:
        fd = bus.fileno()  # wait in select(): microsecond timeouts (a socket timeout is rounded up to 1 ms)
    except Exception:  # NotImplementedError, or a bus without one: its own blocking receive
        fd = -1
    select = _select.select

    def wait(deadline_ns: int) -> int:
        """Receive until an accepted WheelSpeed frame (its arrival, ns) or the deadline (-1); every frame goes
        to the application as it comes."""
        accepted = sync_tracker.accepted
        try:
            while True:
                if fd >= 0:
                    msg = recv(0.0)
                    if msg is None:
                        left = deadline_ns - clock()
                        if left <= 0 or not select((fd,), (), (), left / 1e9)[0]:
                            return -1
                        continue
                else:
                    left = deadline_ns - clock()
                    msg = recv(left / 1e9 if left > 0 else 0.0)
                    if msg is None:
                        return -1
                on_frame(msg)
                if msg.arbitration_id == wheel_id and sync_tracker.accepted != accepted:
                    now = clock()
                    _drain(bus, app, max_frames_per_cycle)  # what else is already here (diagnostics)
                    if sync_tracker.accepted - accepted > 1:
                        state["multi"] += 1  # a stall queued two sensor frames: only the newer is answered
                    ts = msg.timestamp
                    if ts:  # the bus's timestamp (unixdgram: the sender's send time), wall clock
                        t = round(ts * 1e9) - wall_off
                        if now - period_ns < t <= now:
                            return t
                    return now
        except (can.CanError, OSError, ConnectionError) as exc:
            state["error"] = f"{type(exc).__name__}: {exc}"
            return -1

    record = loop.run(wait, _cycle_fn(app, bus, state, stop, clock, drain_limit=None))
    assert record.sync is not None  # the synced loop always fills it
    record.sync["cycles_with_two_or_more_sensor_frames"] = state["multi"]
    return _outcome(record, state)

def run_lockstep(app: EcuApp, bus: can.BusABC, *, stop: Callable[[], bool], idle_timeout_s: float = 30.0,
                 poll_s: float = 0.05) -> RunOutcome:
    """One ECU cycle per ``LockstepTick`` frame, until stopped or idle for too long (see the module docstring).

    ``bus`` must let the tick through its filters (``dbc.can_filters(..., "LockstepTick")``).
    """
    idle_since = time.monotonic()
    recv, send = bus.recv, bus.send
    tick_id, sensor_ids = dbc.frame_id("LockstepTick"), _sensor_ids(app)
    run_cycle, on_frame, monotonic = _run_cycle(app), app.on_frame, time.monotonic
    # The cycle's execution time is its processor time (its sends included): on simulated time wall time says
    # nothing about the ECU, while the processor time of a cycle that needs more than its period still shows in
    # EcuTiming.ExecTimeMax_us (each cycle reports the previous one's, as in real time).
    cpu_ns = time.thread_time_ns
    exec_ns = 0
    diag = app.diag
    short = min(poll_s, 0.001)
    # Block on the bus for up to poll_s; only while diagnostics have work of their own (an ISO-TP transfer, a
    # pending job, the actuator ramp) wake every ms to serve it. The same timeout call after call: the bus
    # sets it once.
    wait = poll_s if diag is None or diag.idle() else short
    try:
        while not stop():
            msg = recv(wait)
            if msg is None:
                if diag is not None:  # no frame: diagnostics still answer (ISO-TP timing)
                    for out in app.diag_service():
                        send(out)
                    wait = poll_s if diag.idle() else short
                if monotonic() - idle_since > idle_timeout_s:
                    return RunOutcome("idle")
                continue
            idle_since = monotonic()
            if msg.arbitration_id == tick_id and not msg.is_extended_id:
                t0 = cpu_ns()
                run_cycle(send, 0, exec_ns)
                exec_ns = cpu_ns() - t0
                if diag is not None:
                    wait = poll_s if diag.idle() else short
                continue
            on_frame(msg)
            if diag is not None and msg.arbitration_id not in sensor_ids:  # a tester's frame: answer between cycles
                for out in app.diag_service():
                    send(out)
                wait = poll_s if diag.idle() else short
    except (can.CanError, OSError, ConnectionError) as exc:
        return RunOutcome("bus_lost", None, f"{type(exc).__name__}: {exc}")
    return RunOutcome("stopped")
