"""`python -m plant_hil.faults.injector --bus SPEC --faults FILE.toml`: the fault-injection node (DBC node FAULT).

A bus participant like any other ECU on the bus: it listens to the frames its faults need, and sends

* babble: frames of one ID at a steady rate (a babbling node), whatever the traffic;
* corrupt: right after a genuine frame of the ECU's loop (WheelSpeed/BrakeCmd; on the four-wheel rig
  WheelSpeedFront/WheelSpeedRear/Inertial/BrakePressureCmd), a faulty copy (bad CRC, flipped bits, wrong DLC,
  out-of-range value with a valid CRC, stuck or skipped counter, duplicate, replay of an old frame).

It cannot remove or hold back a frame on a broadcast bus: drops, delays and reordering are path faults
(``[sensor_path]``/``[command_path]``, done in the vehicle's send/receive path by plant_hil.nodes.link_faults).
Scheduled events (``[[events]]``) are the runner's (`abs-hil run --faults`); alone, this node ignores them.

Time windows follow the plan's clock: ``sim`` is the vehicle's VehicleTruth.SimTime_s (VehicleTruth4W's on the
four-wheel rig), refined by the WheelSpeed (WheelSpeedFront) frames seen since (one per period); ``wall`` counts
from the first of those frames seen. The frames per vehicle: ``plant_hil.faults.vehicle_frames``.

On exit it writes ``injector_report.json`` to --out (frames seen, frames sent per fault table).
Exit codes: 0 stopped (signal or --duration-s), 2 bad fault file or arguments, 3 bus lost.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import random
import sys
import time
from collections import deque
from pathlib import Path

# isort: off
from ecu import lean_can  # noqa: F401 - first: python-can without asammdf (its doc: ~0.5 s a start)
# isort: on
import can

from ecu.comms import dbc, e2e
from ecu.log import configure_cli_logging
from ecu.process_guard import StopFlag, die_with_parent
from ecu.typed_config import ConfigError
from plant_hil.faults import mutate
from plant_hil.faults.config import BabbleFault, CorruptFault, FaultPlan, in_window, load_fault_plan
from plant_hil.faults.kinds import CorruptContext, corrupt_kinds
from plant_hil.faults.vehicle_frames import BY_VEHICLE, QUARTER_CAR, check_plan_vehicle, frames_for

logger = logging.getLogger(__name__)

#: Frames sent per babble source in one loop pass at most (bounded work after a stall).
MAX_BURST = 64
#: Genuine frames remembered per frame name for replays.
HISTORY = 64


class _Babbler:
    __slots__ = ("fault", "name", "arb_id", "interval_s", "next_s", "sent", "rng")

    def __init__(self, index: int, fault: BabbleFault, rng: random.Random):
        self.fault = fault
        self.name = f"babble[{index}]"
        self.arb_id = dbc.frame_id(fault.frame) if fault.frame else fault.id
        self.interval_s = 1.0 / fault.rate_hz
        self.next_s = math.nan  # monotonic time of the next frame (set when the window opens)
        self.sent = 0
        self.rng = rng


class _Corrupter:
    __slots__ = ("fault", "name", "seen", "sent", "stuck", "rng")

    def __init__(self, index: int, fault: CorruptFault, rng: random.Random):
        self.fault = fault
        self.name = f"corrupt[{index}]"
        self.seen = 0  # genuine frames seen inside the window
        self.sent = 0
        self.stuck: int | None = None  # stuck_counter: the frozen counter value
        self.rng = rng


class Injector:
    """The injector's logic without the bus: ``on_frame`` and ``babble_due`` return the frames to send."""

    def __init__(self, plan: FaultPlan, vehicle: str | None = None):
        """``vehicle``: whose loop the injector is in ("quarter_car" / "four_wheel"); None: the vehicle of the
        frames the plan names (the quarter car for a plan that names none)."""
        self.plan = plan
        own = plan.vehicle_frames
        if vehicle is not None:
            check_plan_vehicle(plan.source, plan.frames, vehicle)
            own = frames_for(vehicle)
        self.frames = vf = own if own is not None else QUARTER_CAR
        self._kinds = corrupt_kinds()
        rng = random.Random(plan.seed)
        # One generator per source, drawn from the plan's seed: adding a source does not change the others.
        self.babblers = [_Babbler(i, f, random.Random(rng.getrandbits(64))) for i, f in enumerate(plan.babble)]
        self.corrupters = [_Corrupter(i, f, random.Random(rng.getrandbits(64))) for i, f in enumerate(plan.corrupt)]
        self._ids = {dbc.frame_id(n): n for n in (*vf.e2e, vf.truth)}
        self._wheel_id = dbc.frame_id(vf.tick)
        self._period_s = dbc.cycle_time_s(vf.tick)
        self._truth_sig = dbc.message(vf.truth).get_signal_by_name("SimTime_s")
        self.history: dict[str, deque] = {n: deque(maxlen=HISTORY) for n in vf.e2e}
        self.seen = {n: 0 for n in (*vf.e2e, vf.truth)}
        self._sim_base = math.nan
        self._since_truth = 0
        self._wall_t0: float | None = None
        self.first_sim_s = math.nan
        self.last_sim_s = math.nan

    # ---- what this node needs to hear
    def listen_frames(self) -> list[str]:
        names = {c.fault.frame for c in self.corrupters}
        if self.plan.clock == "sim":
            names.add(self.frames.truth)
        names.add(self.frames.tick)  # the clock (sim refinement, wall start)
        return sorted(names)

    # ---- clock
    def now_s(self, mono_s: float) -> float:
        """Time on the plan's clock, NaN until it is known."""
        if self.plan.clock == "wall":
            return math.nan if self._wall_t0 is None else mono_s - self._wall_t0
        return self._sim_base + self._since_truth * self._period_s

    def _truth_time(self, data: bytes) -> float:
        s = self._truth_sig
        raw = (int.from_bytes(data, "little") >> s.start) & ((1 << s.length) - 1)
        return raw * s.scale + s.offset

    # ---- reactions
    def on_frame(self, msg: can.Message, mono_s: float) -> list[can.Message]:
        name = self._ids.get(msg.arbitration_id)
        if name is None or msg.is_extended_id or msg.is_remote_frame or len(msg.data) != 8:
            return []
        self.seen[name] += 1
        if name == self.frames.truth:
            self._sim_base = self._truth_time(bytes(msg.data))
            self._since_truth = 0
            if math.isnan(self.first_sim_s):
                self.first_sim_s = self._sim_base
            self.last_sim_s = self._sim_base
            return []
        if msg.arbitration_id == self._wheel_id:
            if self._wall_t0 is None:
                self._wall_t0 = mono_s
            if not math.isnan(self._sim_base):
                self._since_truth += 1
        out = []
        t = self.now_s(mono_s)
        hist = self.history[name]
        for c in self.corrupters:
            f = c.fault
            if f.frame != name or not in_window(t, f.start_s, f.stop_s):
                continue
            c.seen += 1
            fire = (c.seen % f.every_n == 0) if f.every_n else (c.rng.random() < f.probability)
            if f.kind == "stuck_counter" and c.stuck is None:
                c.stuck = e2e.counter_of(msg.data)
            if not fire:
                continue
            bad = self._make(c, name, msg, hist)
            if bad is not None:
                c.sent += 1
                out.append(bad)
        hist.append(msg)
        return out

    def _make(self, c: _Corrupter, name: str, msg: can.Message, hist: deque) -> can.Message | None:
        kind = self._kinds[c.fault.kind]
        return kind.make(CorruptContext(msg, name, c.fault, c.rng, hist, c.stuck))

    def babble_due(self, mono_s: float) -> list[can.Message]:
        out = []
        t = self.now_s(mono_s)
        for b in self.babblers:
            f = b.fault
            if not in_window(t, f.start_s, f.stop_s):
                b.next_s = math.nan
                continue
            if math.isnan(b.next_s):
                b.next_s = mono_s
            n = 0
            while b.next_s <= mono_s and n < MAX_BURST:
                out.append(mutate.babble(b.arb_id, f.payload, f.dlc, b.rng))
                b.next_s += b.interval_s
                n += 1
            if b.next_s < mono_s - 1.0:  # a long stall: do not try to catch up a whole second of frames
                b.next_s = mono_s
            b.sent += n
        return out

    def next_due_s(self) -> float:
        """Monotonic time of the next babble frame (inf if none is scheduled)."""
        due = [b.next_s for b in self.babblers if not math.isnan(b.next_s)]
        return min(due) if due else math.inf

    def report(self) -> dict:
        return {"faults": self.plan.source, "vehicle": self.frames.vehicle, "clock": self.plan.clock,
                "seed": self.plan.seed,
                "frames_seen": dict(self.seen),
                "sim_time_seen_s": [None if math.isnan(self.first_sim_s) else self.first_sim_s,
                                    None if math.isnan(self.last_sim_s) else self.last_sim_s],
                "sent": [{"table": b.name, "kind": "babble", "id": b.arb_id, "frame": b.fault.frame or None,
                          "sent": b.sent} for b in self.babblers]
                        + [{"table": c.name, "kind": c.fault.kind, "frame": c.fault.frame,
                            "genuine_in_window": c.seen, "sent": c.sent} for c in self.corrupters],
                "sent_total": sum(b.sent for b in self.babblers) + sum(c.sent for c in self.corrupters)}


def run(bus: can.BusABC, inj: Injector, *, stop, duration_s: float, poll_s: float = 0.05) -> tuple[str, str]:
    """Listen and inject until ``stop()`` or ``duration_s``; returns (outcome, error)."""
    clock = time.monotonic
    end = clock() + duration_s
    recv, send = bus.recv, bus.send
    try:
        while not stop():
            now = clock()
            if now >= end:
                return "duration", ""
            wait = min(poll_s, max(0.0, inj.next_due_s() - now))
            msg = recv(wait)
            now = clock()
            if msg is not None:
                for out in inj.on_frame(msg, now):
                    send(out)
                # drain what is already there without waiting, bounded
                for _ in range(MAX_BURST):
                    msg = recv(0.0)
                    if msg is None:
                        break
                    for out in inj.on_frame(msg, now):
                        send(out)
            for out in inj.babble_due(clock()):
                send(out)
    except (can.CanError, OSError, ConnectionError) as exc:
        return "bus_lost", f"{type(exc).__name__}: {exc}"
    return "stopped", ""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m plant_hil.faults.injector",
                                description="fault-injection node on the CAN bus (babble, corrupted copies, replays)")
    p.add_argument("--bus", default=None, help="remote[:URL] | socketcan[:vcan0] | virtual[:NAME]")
    p.add_argument("--faults", type=Path, required=True, help="fault file (TOML) or packaged name (soak, ...); see plant_hil/faults/config.py")
    p.add_argument("--vehicle", choices=sorted(BY_VEHICLE), default=None,
                   help="the vehicle whose loop this node is in (default: that of the frames the file names)")
    p.add_argument("--out", type=Path, default=None, help="folder for injector_report.json")
    p.add_argument("--duration-s", type=float, default=3600.0, help="upper bound on the run (s)")
    p.add_argument("--ready-file", type=Path, default=None, help="touched once the bus is open")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_cli_logging()
    die_with_parent()
    stop = StopFlag()
    try:
        plan = load_fault_plan(args.faults)
    except ConfigError as exc:
        print(f"abs-fault-injector: error: {exc}", file=sys.stderr)
        return 2
    if not math.isfinite(args.duration_s) or args.duration_s <= 0:
        print(f"abs-fault-injector: error: --duration-s: expected a number > 0, got {args.duration_s}", file=sys.stderr)
        return 2
    if plan.events:
        print(f"abs-fault-injector: note: {len(plan.events)} scheduled event(s) in {plan.source} are executed by "
              f"`abs-hil run --faults`, not by this node", file=sys.stderr)
    try:
        inj = Injector(plan, args.vehicle)
    except ValueError as exc:
        print(f"abs-fault-injector: error: {exc}", file=sys.stderr)
        return 2
    from ecu.comms.bus import open_bus, shutdown_quietly

    try:
        bus = open_bus(args.bus, can_filters=dbc.can_filters(*inj.listen_frames()))
    except Exception as exc:  # noqa: BLE001 - process boundary: any driver error opening the bus is exit 3 with its message
        logger.error(f"abs-fault-injector: error: cannot open bus: {exc}")
        return 3
    if args.ready_file:
        args.ready_file.write_text(str(time.time()))
    t0 = time.monotonic()
    try:
        outcome, error = run(bus, inj, stop=stop, duration_s=args.duration_s)
    finally:
        shutdown_quietly(bus)
    rep = inj.report()
    rep.update({"outcome": outcome, "error": error, "wall_s": time.monotonic() - t0})
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "injector_report.json").write_text(json.dumps(rep, indent=2) + "\n")
    per_table = ", ".join(f"{s['table']} {s['kind']}: {s['sent']}" for s in rep["sent"])
    logger.info(f"abs-fault-injector: {outcome}; sent {rep['sent_total']} frames ({per_table})")
    if outcome == "bus_lost":
        logger.error(f"abs-fault-injector: error: bus lost: {error}")
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
