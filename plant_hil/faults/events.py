"""Scheduled events of a fault file, as the runner executes them: the run's clock and the event log.

The runner (``plant_hil.runs.runner.run``) owns the processes, so it executes the events in its wait loop; this
module gives it the clock the plan's times are on:

* ``sim``: a listen-only bus client that reads VehicleTruth.SimTime_s (10 ms cycle): the time reported is the
  newest truth frame seen, so an event fires at most one VehicleTruth period plus one poll late (the event log
  records the time it actually fired at);
* ``wall``: seconds since the vehicle process was ready.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import can

from ecu.comms import codec, dbc
from plant_hil.can_logs import log_reader


class RunClock:
    """Time on the plan's clock for the runner's wait loop. ``now_s()`` is NaN until the clock is known."""

    def __init__(self, clock: str, bus_spec: str | None = None, truth: str = "VehicleTruth"):
        """``truth``: the frame whose SimTime_s is the simulated clock (VehicleTruth4W on the four-wheel rig)."""
        self.clock = clock
        self._t0: float | None = None
        self.sim_s = math.nan
        self.lost = ""
        self._bus = None
        if clock == "sim":
            from ecu.comms.bus import open_bus

            self._bus = open_bus(bus_spec, can_filters=dbc.can_filters(truth))
        self._truth = codec.frame_codec(truth)

    def start_wall(self) -> None:
        """Mark t = 0 of the wall clock (the vehicle is ready)."""
        self._t0 = time.monotonic()

    def wall_s(self) -> float:
        return math.nan if self._t0 is None else time.monotonic() - self._t0

    def poll(self, limit: int = 256) -> None:
        """Read the truth frames already received (non-blocking, bounded)."""
        bus = self._bus
        if bus is None or self.lost:
            return
        try:
            for _ in range(limit):
                msg = bus.recv(0.0)
                if msg is None:
                    break
                res = self._truth.decode(msg)
                sim = getattr(res, "sim_time_s", None)  # a RejectReason has none
                if sim is not None:
                    self.sim_s = sim
        except (can.CanError, OSError, ConnectionError) as exc:
            self.lost = f"{type(exc).__name__}: {exc}"

    def now_s(self) -> float:
        if self.clock == "wall":
            return self.wall_s()
        self.poll()
        return self.sim_s

    def close(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except Exception:  # noqa: BLE001 - closing: the events are recorded; a driver's shutdown error changes nothing
                pass
            self._bus = None


@dataclass
class EventRecord:
    """What happened when one scheduled event fired."""

    action: str
    at_s: float  # planned, on the plan's clock
    fired_s: float  # on the plan's clock, when it actually fired
    sim_s: float | None  # newest simulated time seen then (None if unknown)
    wall_s: float  # since the vehicle was ready
    detail: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"action": self.action, "at_s": self.at_s, "fired_s": self.fired_s, "sim_s": self.sim_s,
                "wall_s": self.wall_s, **self.detail}


def accepted_command_sim_times(bus_log, period_s: float) -> list[float]:
    """Simulated times of the BrakeCmd frames in a bus log that the vehicle's receiver would accept.

    Sim time is reconstructed from the log itself: the newest VehicleTruth.SimTime_s plus one period per
    WheelSpeed frame since (the vehicle sends VehicleTruth of period k, then WheelSpeed of period k + 1; a command
    after it is applied in period k + 1). After a real-time stall the vehicle integrates several periods per
    WheelSpeed frame, so these times can only be early: a latency computed from them is an upper bound.
    """
    from pathlib import Path

    path = Path(bus_log)
    rx = codec.Receiver(["BrakeCmd"])
    truth_id, wheel_id, cmd_id = (dbc.frame_id(n) for n in ("VehicleTruth", "WheelSpeed", "BrakeCmd"))
    sim = math.nan
    out: list[float] = []
    for msg in log_reader(path):
        fid = msg.arbitration_id
        if fid == truth_id:
            res = codec.decode_plant_truth(msg)
            if type(res) is codec.VehicleTruth:
                sim = res.sim_time_s
        elif fid == wheel_id:
            sim += period_s
        elif fid == cmd_id and type(rx.decode(msg)) is codec.BrakeCmd and not math.isnan(sim):
            out.append(sim)
    return out
