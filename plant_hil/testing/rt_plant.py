"""The real-time rig's plant: the vehicle (or the stimulus node instead of it) as a process of its own, paced by
its own fixed-rate loop, with the real-time options `abs-hil run --rt` gives its vehicle (SCHED_FIFO below the
ECU, CPU affinity, mlockall, gc freeze, a CPU latency request; each where the system grants it).

``python -m plant_hil.testing.rt_plant --scenario FILE --plant vehicle|stimulus --bus SPEC --control-fd N``; a
four-wheel scenario file (``vehicle = "four_wheel"``) runs the four-wheel vehicle (with ``--sensor-faults FILE``
its wheel-sensor faults) on the four-wheel rig's frames; with ``--wait-for-go-s S`` its loop starts on the rig's
``{"op": "go"}`` (the rig's other processes are ready by then), not as soon as it is built.
The test controls it over the control socket (``plant_hil.testing.rt_link``): signals set or overridden on
the frames it sends, disturbances (counter, CRC, stop, ...), frames added beside it, the driver's demand.  A
request is applied at the start of the first period at or after its rig time and acknowledged with the rig time
of that period.  The plant reports rig time 0 (braking starts, after the vehicle's pre-roll; the stimulus's first
frames, after a pre-roll of silent periods) on the bus's clock, and every period that started late (``late``), so
that the test process can tell a stall of the rig from a fault of the ECU.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

# isort: off
from ecu import lean_can  # noqa: F401 - first: python-can without asammdf (its doc: ~0.5 s a start)
# isort: on
import can

from ecu.comms.bus import open_bus, shutdown_quietly
from ecu.process_guard import StopFlag, die_with_parent
from ecu.rt.fixed_rate_loop import FixedRateLoop
from plant_hil.testing.interaction import InteractionLayer
from plant_hil.testing.rt_link import PROGRESS_PERIODS, REPORT_LATE_S, recv_msg, send_msg
from plant_hil.vehicle.scenario import load_scenario


class RewritingBus:
    """The vehicle's bus with the test's rewrites of its frames applied on send (as the lockstep rig's tap)."""

    def __init__(self, bus: can.BusABC, il: InteractionLayer, now_s):
        self._bus, self._il, self._now_s = bus, il, now_s
        self.channel_info = getattr(bus, "channel_info", "rt_plant")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        out = self._il.rewrite(msg, self._now_s())
        if out is not None:
            self._bus.send(out)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._bus.recv(timeout)

    def __getattr__(self, name):
        return getattr(self._bus, name)


def warm_up(four_wheel: bool = False) -> None:
    """Run the rewrite and disturbance paths once before the loop: their first call (the codec's, the mutations')
    costs more than a period and would be the plant's first overrun; and build every DBC frame once, so that a
    frame the test adds costs its period ~50 us, not its codec's first build."""
    from plant_hil.faults.vehicle_frames import FOUR_WHEEL, QUARTER_CAR, sent_by_vehicle
    from plant_hil.testing.interaction import PeriodicFrame

    for name in sent_by_vehicle(FOUR_WHEEL if four_wheel else QUARTER_CAR):
        src = PeriodicFrame(name)
        pf = PeriodicFrame(name)
        msg = src.build(0.0)
        for sig in list(pf.values)[2:3]:
            pf.set(sig, pf.values[sig], override=True)
        if pf.e2e is not None:
            pf.wrong_crc(1)
            pf.rewrite(msg, 0.0)
            pf.freeze_counter()
            pf.rewrite(msg, 0.0)
            for kind in ("bit_flip", "wrong_dlc", "out_of_range", "skip_counter", "duplicate"):
                pf.corrupt(kind, 1)
                pf.rewrite(msg, 0.0)
        pf.rewrite(msg, 0.0)
        pf.due(0.0)
    from ecu.comms import dbc

    for name in dbc.messages():  # any frame a test may add: its codec built once here (~2 ms for all)
        PeriodicFrame(name).build(0.0)
    json.loads(json.dumps({"op": "frame", "args": [1.0], "kw": {}}))


#: Requests that act on this period's sensor frame or on the vehicle's integration: applied at the period's start.
#: From the first due request of another op on (a frame the test adds, a query of what a frame sent), the due
#: requests are applied after the sensor frame went out, still in the order they came.
_BEFORE_SENSOR = frozenset({"frame", "demand"})


#: The stimulus node's pre-roll: periods before rig time 0 that send nothing; the bus lists its peers this many
#: periods before 0, late enough that no participant joins after it and early enough that the ~1 ms it takes is
#: over by 0 (the unixdgram bus looks again 20 ms after, when the first frames are out).
STIMULUS_PREROLL_S = 0.1
STIMULUS_REFRESH_PERIODS = 10


class Plant:
    """Control requests and timing reports around one plant loop (see the module docstring)."""

    def __init__(self, control: socket.socket, il: InteractionLayer, period_s: float, n_pre: int):
        self.control = control
        self.il = il
        self.period_s = period_s
        self.n_pre = n_pre
        self.pending: list[dict] = []
        self._rx_buf = bytearray(1 << 20)  # a request's largest datagram (rt_link.recv_msg's bound)
        self._closed = False
        self.node = None
        self.bus: can.BusABC | None = None
        self.t_s = -n_pre * period_s  # rig time of the current period
        self._prev_k = -1
        self._period_ns = int(round(period_s * 1e9))
        self._late_ns = int(REPORT_LATE_S * 1e9)

    def poll_control(self) -> None:
        """The test's requests that came since the last period, queued for the period they are due at.  Read in
        the loop without waiting (a control thread would hold the interpreter when the loop wakes: a request
        then made the period it arrived in late by half a period), into a buffer allocated once (with the
        memory locked, a fresh receive buffer of its size is faulted in on every call)."""
        if self._closed:
            return
        buf, recv_into = self._rx_buf, self.control.recv_into
        for _ in range(64):  # bounded per period: a burst of requests is taken over several
            try:
                n = recv_into(buf, 0, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError:
                self._closed = True
                return
            if not n:  # the test process closed its end
                self._closed = True
                return
            self.pending.append(json.loads(buf[:n]))

    def on_cycle(self, k: int, deadline_ns: int) -> None:
        """Start of period slot ``k``: timing, due requests, the interaction layer's due frames."""
        now_ns = time.monotonic_ns()
        self.t_s = t = (k - self.n_pre) * self.period_s
        if self._prev_k < 0:
            wall0 = time.time() - (now_ns - deadline_ns) * 1e-9 - k * self.period_s
            send_msg(self.control, ev="t0", wall=wall0 + self.n_pre * self.period_s)
        else:
            missed = k - self._prev_k - 1
            late_ns = now_ns - deadline_ns + missed * self._period_ns
            if late_ns > self._late_ns:
                send_msg(self.control, ev="late", t_s=(self._prev_k + 1 - self.n_pre) * self.period_s,
                         late_s=late_ns * 1e-9)
        self._prev_k = k
        if k % PROGRESS_PERIODS == 0:
            send_msg(self.control, ev="at", t_s=t)
        self.poll_control()
        if self.pending:
            self._apply(t, before_sensor=True)
        if self.node is None:  # the stimulus node: its frames are all there is, from rig time 0
            if k >= self.n_pre:
                self.send_due()
            elif k == self.n_pre - STIMULUS_REFRESH_PERIODS and self.bus is not None:
                # its pre-roll sends nothing; the unixdgram bus lists its peers here (the directory has been
                # still since the pre-roll began), not in the period of the first frame
                refresh = getattr(self.bus, "refresh_peers", None)
                if refresh is not None:
                    refresh()

    def send_due(self) -> None:
        """The requests that do not change this period's sensor frame, then the frames the test added (``il``)
        due in this period; in the vehicle after its own sensor frame, so that a babbler sharing its process (or
        the first build of its codec) does not move the sensor frame's phase (the ECU follows that phase)."""
        if self.pending:
            self._apply(self.t_s, before_sensor=False)
        if self.il.frames:
            for msg in self.il.due(self.t_s):
                self.bus.send(msg)

    def _apply(self, t: float, before_sensor: bool) -> None:
        """The pending requests due by ``t``, in the order they came; ``before_sensor``: only those up to the
        first one whose op is not in ``_BEFORE_SENSOR``."""
        due: list[dict] = []
        later: list[dict] = []
        held = False  # a due request waits for the sensor frame: so do all due after it
        for m in self.pending:
            if m.get("at_s", -1e9) > t + 1e-9:
                later.append(m)
                continue
            held = held or (before_sensor and m.get("op") not in _BEFORE_SENSOR)
            (later if held else due).append(m)
        self.pending = later
        for m in due:
            reply: dict = {"ev": "ack", "id": m.get("id"), "t_s": t}
            try:
                op = m["op"]
                if op == "frame":
                    pf = self.il.frames.get(m["frame"]) or self.il.rewriter(m["frame"])
                    if m["call"] == "clear":
                        with pf.lock:
                            pf.overrides.pop(m["args"][0], None)
                    else:
                        getattr(pf, m["call"])(*m.get("args", ()), **m.get("kw", {}))
                elif op == "add":
                    self.il.add(m["frame"], m.get("values"), **m.get("kw", {}))
                elif op == "demand":  # the quarter car's pedal (the rig refuses it on a four-wheel scenario)
                    self.node.veh.brake_demand_nm = float(m["value"])
                elif op == "sent":
                    pf = self.il.frames.get(m["frame"]) or self.il.rewriter(m["frame"])
                    reply["sent"] = [[s.time_s, s.counter, s.disturbance] for s in pf.sent]
                else:
                    raise ValueError(f"unknown request {op!r}")
            except Exception as exc:  # noqa: BLE001 - handed back to the test, which raises it there
                reply["error"] = f"{type(exc).__name__}: {exc}"
            send_msg(self.control, **reply)


def wait_for_go(control: socket.socket, stop, timeout_s: float) -> bool:
    """Block until the rig's {"op": "go"} (its other processes are ready, its tap reading): True; False when the
    rig closed its end, stopped this process or sent nothing within ``timeout_s``."""
    end = time.monotonic() + timeout_s
    control.settimeout(0.1)  # between waits: a SIGTERM's flag is read
    try:
        while not stop() and time.monotonic() < end:
            try:
                msg = recv_msg(control)
            except TimeoutError:
                continue
            if msg is None:
                return False
            if msg.get("op") == "go":
                return True
        return False
    finally:
        control.settimeout(None)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rt_plant", description="the real-time rig's vehicle or stimulus node")
    p.add_argument("--scenario", type=Path, required=True)
    p.add_argument("--plant", choices=("vehicle", "stimulus"), default="vehicle")
    p.add_argument("--bus", required=True)
    p.add_argument("--control-fd", type=int, required=True)
    p.add_argument("--stimulus", default="{}", help="stimulus node: JSON {frame: {signal: value}}")
    p.add_argument("--link-faults", type=Path, default=None)
    p.add_argument("--sensor-faults", type=Path, default=None, help="the four-wheel vehicle's wheel-sensor faults")
    p.add_argument("--preroll-s", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rt", action="store_true")
    p.add_argument("--priority", type=int, default=70)
    p.add_argument("--cpu", type=int, default=None)
    p.add_argument("--cpu-latency-us", type=int, default=0)
    p.add_argument("--ready-file", type=Path, default=None)
    p.add_argument("--wait-for-go-s", type=float, default=0.0,
                   help="once ready, wait up to this long for the rig's {\"op\": \"go\"} before the first period "
                        "(0: start at once)")
    args = p.parse_args(argv)
    die_with_parent()
    stop = StopFlag()
    control = socket.socket(fileno=args.control_fd)
    from plant_hil.vehicle.scenario4w import is_four_wheel_file, load_scenario4w

    four_wheel = is_four_wheel_file(args.scenario)
    scenario = load_scenario4w(args.scenario) if four_wheel else load_scenario(args.scenario)
    period = scenario.run.control_period_s
    il = InteractionLayer(seed=args.seed)
    n_pre = int(round((args.preroll_s if args.plant == "vehicle" else STIMULUS_PREROLL_S) / period))
    plant = Plant(control, il, period, n_pre)
    raw = open_bus(args.bus)
    try:
        if args.plant == "vehicle":
            from ecu.comms import dbc

            shutdown_quietly(raw)
            from plant_hil.nodes.vehicle4w_node import vehicle_node, vehicle_node_class

            raw = open_bus(args.bus, can_filters=dbc.can_filters(vehicle_node_class(four_wheel).COMMAND_FRAME))
            link = None
            if args.link_faults is not None:
                from plant_hil.nodes.link_faults import load_link_faults

                link = load_link_faults(args.link_faults)
            plant.bus = raw
            bus = RewritingBus(raw, il, lambda: plant.t_s)
            faults = None
            if args.sensor_faults is not None:  # the rig refuses them on the quarter car before it starts this
                from plant_hil.faults.wheel_sensor import load_sensor_faults

                faults = load_sensor_faults(args.sensor_faults, period)
            plant.node = vehicle_node(scenario, bus, sensor_faults=faults, link_faults=link)
        else:
            from ecu.comms import dbc

            for name, values in json.loads(args.stimulus).items():
                il.add(name, values)
            shutdown_quietly(raw)
            raw = open_bus(args.bus, can_filters=dbc.can_filters("LockstepTick"))  # it reads nothing
            plant.bus = raw
        warm_up(four_wheel)
        rt = None
        if args.rt:
            from ecu.rt.rt_options import apply_rt_options

            rt = apply_rt_options(cpu=args.cpu, fifo_priority=args.priority, lock_memory=True, freeze_gc=True,
                                  cpu_latency_us=args.cpu_latency_us if args.cpu_latency_us >= 0 else None)
        if args.ready_file:
            args.ready_file.write_text(json.dumps(rt.to_dict() if rt is not None else {}))
        if args.wait_for_go_s > 0 and not wait_for_go(control, stop, args.wait_for_go_s):
            return 0  # the rig closed its end or stopped this process before it let the loop start
        if args.plant == "vehicle":
            from plant_hil.nodes.vehicle_runtime import run_realtime

            outcome, _ = run_realtime(plant.node, stop, preroll_s=args.preroll_s, on_cycle=plant.on_cycle,
                                      after_cycle=plant.send_due)
            veh = plant.node.veh
            stopped = veh.stopped if four_wheel else veh.car.stopped
            send_msg(control, ev="end", outcome=outcome, sim_s=veh.time_s, stopped=bool(stopped))
        else:
            n = 2 * int(round(scenario.run.max_time_s / period)) + 1000

            def cycle(k: int, deadline_ns: int) -> bool:
                plant.on_cycle(k, deadline_ns)
                return not stop()
            FixedRateLoop(period, n).run(cycle)
            send_msg(control, ev="end", outcome="stopped" if stop() else "reached max_time_s", sim_s=plant.t_s,
                     stopped=False)
    except (can.CanError, OSError, ConnectionError) as exc:
        try:
            send_msg(control, ev="end", outcome=f"bus lost: {type(exc).__name__}: {exc}", sim_s=plant.t_s,
                     stopped=False)
        except OSError:
            pass
        return 3
    finally:
        shutdown_quietly(raw)
    return 0


if __name__ == "__main__":
    sys.exit(main())
