"""The rig for a test: bus, ECU and the vehicle (or a stimulus node instead of it), with signal-level checks.

``Rig(scenario, mode=..., bus=...)`` starts what a test needs and :meth:`Rig.close` stops all of it (processes
terminated then killed, bus connections shut down, a bus server it started stopped), also after a failing or
interrupted test.

Lockstep (deterministic).  The vehicle (``plant="vehicle"``: ``plant_hil.nodes.vehicle_node.VehicleNode``, unchanged)
or the stimulus node (``plant="stimulus"``: an :class:`~plant_hil.testing.interaction.InteractionLayer`) runs in
a thread of the test process and is the lockstep's clock: it sends WheelSpeed k, waits for the ECU's answer,
integrates period k.  Every frame passes through the rig's tap on the way (sent frames on send, the ECU's
frames as the node reads them), stamped with the simulated time of the period it belongs to (``k * period``);
the ECU's other frames of cycle k arrive behind its BrakeCmd and are stamped ``(k + 1) * period``.  The node
only advances while the test waits: ``wait_for`` lets it run until the condition holds or the window ends, then
it stops at the start of the next period.  So the same test sees the same frames at the same simulated times
every run, and a stimulus set after a wait takes effect at a defined period (the next one), or at ``at_s``.

Real time (``plant_hil.testing.rt_rig``).  The ECU, the vehicle (or the stimulus node) and the rig's tap are
processes of their own with the real-time options of `abs-hil run --rt`; every frame is stamped by the bus's
clock as the tap receives it, in wall seconds since braking started (the vehicle cruises 50 ms first, at
negative rig time), and checks are judged on that record at the rig's cursor, not when the test process runs.
The rig measures its own timing (the plant's late periods, the tap's lateness and losses); a check over a window
in which the rig stalled beyond what the check tolerates is inconclusive (``rt_timing.Inconclusive``).

Buses: whatever ``ecu.comms.bus.open_bus`` opens; ``None`` = the runner's default (``RunOptions.bus``).  A bus
that needs a server (``remote`` without a URL) gets one for the rig, as ``abs-hil run`` does; ``virtual`` runs
the ECU as a thread too (lockstep only, fastest).
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import can

from ecu.comms import dbc
from ecu.comms.bus import shutdown_quietly
from plant_hil.faults.vehicle_frames import FOUR_WHEEL, QUARTER_CAR, sent_by_vehicle
from plant_hil.testing.bus_host import BusHost, default_bus
from plant_hil.testing.interaction import InteractionLayer, PeriodicFrame
from plant_hil.testing.monitors import CycleTimeMonitor, E2EMonitor
from plant_hil.testing.rig_config import MODES, PLANTS, Hit, Request, RigConfig, RigError, load_ecu_build
from plant_hil.testing.rig_nodes import RigNodes
from plant_hil.testing.rt_remote import RemoteFrame
from plant_hil.testing.rt_timing import Inconclusive
from plant_hil.testing.signals import Condition, Sample, SignalStore, WindowStats, as_condition, channel_of, split_name
from plant_hil.testing.watch import Coverage, ParticipantFailure, RigEvent


class Rig(RigNodes):
    """See the module docstring.  Use as a context manager, or call :meth:`start` / :meth:`close`."""

    def __init__(self, config: RigConfig, *, workdir: Path, bus_host: BusHost | None = None):
        if config.mode not in MODES:
            raise RigError(f"mode: one of {', '.join(MODES)}, got {config.mode!r}")
        if config.plant not in PLANTS:
            raise RigError(f"plant: one of {', '.join(PLANTS)}, got {config.plant!r}")
        self.config = config
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._own_host = bus_host is None
        self._host = bus_host
        self.mode = config.mode
        self.store = SignalStore()
        self.il = InteractionLayer(seed=config.seed)
        self.monitors: list = []
        self._monitor_until = math.inf  # monitors take frames they judge at or before it (rt_rig settling)
        self.frames: list[tuple[float, can.Message]] = []  # every frame observed, in order
        self._cv = threading.Condition()
        self._req: Request | None = None
        self._closing = False
        self._ended = ""
        self._error: BaseException | None = None
        self._paused = False
        self._k = 0
        self._sched: list[tuple[int, Any]] = []  # (period, action) applied at the start of that period
        self._threads: list[threading.Thread] = []
        self._buses: list[can.BusABC] = []
        self._procs = None
        self._ecu_stop = threading.Event()
        self._rt_stop = threading.Event()
        self._t0 = time.monotonic()
        self.node = None
        self.ecu_app = None
        self.events: list[RigEvent] = []  # what happened to the participants (watch), in order
        self._fatal: RigEvent | None = None
        self._fatal_reported = False
        self._ticks = 0  # LockstepTick frames sent (the ECU owes one cycle per tick)
        self._ecu_lost = False
        self._fallback = False
        self._ecu_cycle_count: int | None = None
        self.started = False
        self.closed = False
        self._holds_host = False
        self._rt_init()

    def start(self) -> Rig:
        if self.started:
            return self
        self.started = True
        try:
            self._load()
            if self._host is None:
                self._host = BusHost(self.config.bus, workdir=self.workdir, lockstep=self.mode == "lockstep")
            self._host.acquire()  # a SocketCAN link: one rig or run at a time (BusInUse names the holder)
            self._holds_host = True
            if self._host.in_process and self.mode != "lockstep":
                raise RigError(f"bus {self._host.spec}: the in-process virtual bus runs lockstep only; use a "
                               f"cross-process bus (the default, or socketcan:vcan0) for real time")
            self._start_ecu()
            if self.config.plant == "none":
                self._ecu_ready()
                self._t0, self._t0_wall = time.monotonic(), time.time()
            elif self.mode == "lockstep":
                self._start_lockstep()
            else:
                self._start_realtime()
        except BaseException:  # cleanup, then re-raise: a rig that did not start leaves no process or thread
            self.close()
            raise
        return self

    # ------------------------------------------------------------------ the test's side
    @property
    def now_s(self) -> float:
        """Rig time: simulated s of the current period (lockstep); in real time the cursor, wall s since braking
        started (the vehicle's rig time 0) up to which the record has been judged (see rt_rig)."""
        if self.mode == "lockstep":
            return self._k * self.period_s
        return self._cursor

    @property
    def timebase(self) -> str:
        return "simulated time, lockstep" if self.mode == "lockstep" else "wall time, real time"

    def _advance(self, duration_s: float, cond: Condition | None, inclusive: bool = True) -> Request:
        """Run the rig over [now, now + duration_s] (``inclusive=False``: up to just before the period at the
        end, so that ``run_until(t)`` leaves the rig standing at ``t``)."""
        if not self.started:
            self.start()
        self._raise_node_error()
        self.check_participants()
        if duration_s < 0 or not math.isfinite(duration_s):
            raise RigError(f"time window must be a finite duration >= 0 s, got {duration_s}")
        start = self.now_s
        end = start + duration_s
        stats = WindowStats(cond.signals) if cond is not None else None
        cover = Coverage(cond.frames, start, cond.signals) if cond is not None else None
        if self.mode != "lockstep":
            req = self._advance_rt(Request(start, end, 0, cond, stats, cover=cover))
            self._raise_node_error()
            self.check_participants()
            return req
        with self._cv:
            end_k = (int(math.floor(end / self.period_s + 1e-9)) if inclusive
                     else int(math.ceil(end / self.period_s - 1e-9)) - 1)
            req = Request(start, end, end_k, cond, stats, cover=cover)
            if self._ended:
                return req
            self._req = req
            self._cv.notify_all()
            bound = time.monotonic() + self.config.wall_bound_s
            while not req.done and not self._ended:
                if time.monotonic() > bound:
                    raise RigError(f"lockstep did not reach {end:.3f} s within {self.config.wall_bound_s} s "
                                   f"wall (stuck at {self.now_s:.3f} s)")
                self._cv.wait(0.1)
                self._poll_ecu()
        self._raise_node_error()
        self.check_participants()
        return req

    def check_participants(self) -> None:
        """ParticipantFailure if a participant exited, hung, fell silent or restarted (once per rig)."""
        self._poll_ecu()
        ev = self._fatal
        if ev is None or self._fatal_reported:
            return
        self._fatal_reported = True
        others = [str(e) for e in self.events if e is not ev]
        raise ParticipantFailure(f"{ev.who} {ev.what} (at {ev.time_s:.3f} s, {self.timebase}); the test cannot "
                                 f"be judged from there" + ("; rig events:\n  " + "\n  ".join(others) if others
                                                            else ""))

    def _gap(self, req: Request) -> str:
        """'' if the window's data was complete, else the first gap of a cyclic frame the condition reads."""
        if req.cover is None:
            return ""
        end = req.end_s if not self._ended_note(req) else min(req.end_s, self.now_s)
        gap = req.cover.finish(end)
        return "" if gap is None else gap.describe(self.timebase)

    def _ended_note(self, req: Request) -> str:
        if self._ended and (req.hit is None) and self.now_s < req.end_s - 1e-9:
            return f"; the rig ended at {self.now_s:.3f} s ({self._ended})"
        return ""

    def run_for(self, duration_s: float) -> None:
        """Let the rig run for ``duration_s`` (rig time)."""
        req = self._advance(duration_s, None, inclusive=False)
        if self._ended and self.now_s < req.end_s - 1e-9:
            raise RigError(f"run_for({duration_s}) from {req.start_s:.3f} s: the rig ended at {self.now_s:.3f} s "
                           f"({self._ended})")

    def run_until(self, time_s: float) -> None:
        """Let the rig run until rig time ``time_s``."""
        self.run_for(max(0.0, time_s - self.now_s))

    def wait_for(self, cond, within_s: float) -> Hit:
        """Run until ``cond`` holds, at most ``within_s``; the hit, or AssertionError naming what was seen."""
        cond = as_condition(cond)
        req = self._advance(within_s, cond)
        self._judge_rt(req, cond.text)
        if req.hit is None:
            gap = self._gap(req)
            if gap:
                raise AssertionError(f"{cond.text}: expected within {within_s:.3f} s, window {req.start_s:.3f}.."
                                     f"{req.end_s:.3f} s, not judged: {gap}")
            raise AssertionError(f"{cond.text}: expected within {within_s:.3f} s, window {req.start_s:.3f}.."
                                 f"{req.end_s:.3f} s ({self.timebase}); not seen: {req.stats.describe()}"
                                 f"{self._ended_note(req)}")
        return req.hit

    def assert_never(self, cond, for_s: float) -> None:
        """Run for ``for_s``; AssertionError at the first frame on which ``cond`` holds."""
        cond = as_condition(cond)
        req = self._advance(for_s, cond)
        self._judge_rt(req, cond.text)
        if req.hit is not None:
            raise AssertionError(f"{cond.text}: expected never during {req.start_s:.3f}..{req.end_s:.3f} s "
                                 f"({self.timebase}); seen: {req.hit} ({req.hit.elapsed_s:.3f} s into the window)")
        if self._ended_note(req):
            raise AssertionError(f"{cond.text}: expected never during {req.start_s:.3f}..{req.end_s:.3f} s "
                                 f"({self.timebase}), but the window was not completed{self._ended_note(req)}")
        gap = self._gap(req)
        if gap:
            raise AssertionError(f"{cond.text}: expected never during {req.start_s:.3f}..{req.end_s:.3f} s, not "
                                 f"judged: {gap}")
        if not req.stats.frames:
            raise AssertionError(f"{cond.text}: expected never during {req.start_s:.3f}..{req.end_s:.3f} s "
                                 f"({self.timebase}); {req.stats.describe()}: nothing was checked")

    def assert_always(self, cond, for_s: float) -> None:
        """Run for ``for_s``; AssertionError at the first frame on which ``cond`` does not hold."""
        cond = as_condition(cond)
        bad = ~cond
        req = self._advance(for_s, bad)
        self._judge_rt(req, cond.text)
        if req.hit is not None:
            raise AssertionError(f"{cond.text}: expected always during {req.start_s:.3f}..{req.end_s:.3f} s "
                                 f"({self.timebase}); violated: {req.hit} ({req.hit.elapsed_s:.3f} s into the "
                                 f"window, after {req.stats.frames - 1} frames that held)")
        if self._ended_note(req):
            raise AssertionError(f"{cond.text}: expected always during {req.start_s:.3f}..{req.end_s:.3f} s "
                                 f"({self.timebase}), but the window was not completed{self._ended_note(req)}")
        gap = self._gap(req)
        if gap:
            raise AssertionError(f"{cond.text}: expected always during {req.start_s:.3f}..{req.end_s:.3f} s, not "
                                 f"judged: {gap}")
        if not req.stats.frames:
            raise AssertionError(f"{cond.text}: expected always during {req.start_s:.3f}..{req.end_s:.3f} s "
                                 f"({self.timebase}); {req.stats.describe()}: nothing was checked")

    def last(self, name: str):
        """Newest value of signal ``"Frame.Signal"`` and its rig time (a ``Sample``), or None if never seen."""
        with self._cv:
            return self.store.get(name)

    def history(self, name: str, start_s: float = -math.inf, end_s: float = math.inf) -> list[Sample]:
        """Every value signal ``"Frame.Signal"`` took in [start_s, end_s] (rig time), oldest first: one Sample per
        frame that carried it (``frames``: its running count)."""
        frame, signal = split_name(name)
        m = dbc.message(frame)
        signal, bracket, label = signal.partition("[")
        channel = channel_of(m, label[:-1]) if bracket else None  # one channel of a multiplexed frame
        selector = next((s.name for s in m.signals if s.is_multiplexer), None)
        with self._cv:
            frames = [(t, msg) for t, msg in self.frames if msg.arbitration_id == m.frame_id
                      and not msg.is_extended_id and start_s <= t <= end_s]
        out = []
        for t, msg in frames:
            try:
                decoded = m.decode(bytes(msg.data), decode_choices=False)
            except Exception:  # noqa: BLE001 - a malformed frame carries no value (as in the signal store)
                continue
            if channel is not None and int(decoded[selector]) != channel:
                continue
            out.append(Sample(float(decoded[signal]), t, len(out) + 1))
        return out

    def value(self, name: str) -> float:
        """Newest value of a signal; AssertionError if it was never seen."""
        s = self.last(name)
        if s is None:
            raise AssertionError(f"{name}: never seen on the bus up to {self.now_s:.3f} s ({self.timebase})")
        return s.value

    # ------------------------------------------------------------------ stimuli
    def _at(self, at_s: float | None, action) -> None:
        if at_s is None or self.mode == "realtime":
            if at_s is not None:
                raise RigError("at_s= schedules on simulated time: lockstep only (in real time set it when due)")
            with self._cv:
                action()
            return
        k = int(math.ceil(at_s / self.period_s - 1e-9))
        if k < self._k:
            raise RigError(f"at_s={at_s:.3f} s is in the past (the rig is at {self.now_s:.3f} s)")
        with self._cv:
            if k == self._k:
                action()
            else:
                self._sched.append((k, action))
                self._sched.sort(key=lambda x: x[0])

    def frame(self, name: str) -> PeriodicFrame:
        """The frame a test controls: one the stimulus node sends, or (vehicle) one the vehicle sends,
        rewritten on its way to the bus: ``.set()``, ``.freeze_counter()``, ``.wrong_crc(n)``, ``.stop()``,
        ``.jitter(s)``, ``.corrupt(kind, n)``."""
        rt = self.mode == "realtime" and self.config.plant != "none"
        if name in self.il.frames:
            return RemoteFrame(self, self.il.frames[name]) if rt else self.il.frames[name]
        sender = dbc.message(name).senders
        if self.config.plant == "vehicle":  # a frame only the other vehicle kind sends would never reach the bus
            ours, other = (FOUR_WHEEL, QUARTER_CAR) if self.four_wheel else (QUARTER_CAR, FOUR_WHEEL)
            if name in sent_by_vehicle(other):
                raise RigError(f"{name}: the {'quarter car' if self.four_wheel else 'four-wheel vehicle'} sends it, "
                               f"not this rig's {'four-wheel vehicle' if self.four_wheel else 'quarter car'} (it "
                               f"sends {', '.join(sent_by_vehicle(ours))})")
        if self.config.plant == "vehicle" and "VEHICLE" in sender:
            return RemoteFrame(self, self.il.rewriter(name)) if rt else self.il.rewriter(name)
        raise RigError(f"{name} is sent by {', '.join(sender) or 'nobody'} in the DBC, not by this rig's "
                       f"{'vehicle' if self.config.plant == 'vehicle' else 'stimulus node'}; add it with "
                       f"rig.send_periodic({name!r}, values) to send it from the stimulus side")

    def send_periodic(self, name: str, values: dict | None = None, **kw) -> PeriodicFrame:
        """Send frame ``name`` from the stimulus side at its GenMsgCycleTime, counter and CRC filled in."""
        if name in self.vehicle_frames and self.config.plant == "vehicle" and self.mode == "lockstep":
            raise RigError(f"the vehicle already sends {name}; a second sender would break its alive-counter "
                           f"sequence (use rig.frame({name!r}) to set or disturb the vehicle's)")
        with self._cv:
            pf = self.il.add(name, values, phase_s=kw.pop("phase_s", self.now_s), **kw)
        if self.mode == "realtime":
            self._control("add", frame=name, values=dict(values or {}),
                          kw={"phase_s": pf.phase_s, "cycle_s": pf.cycle_s}, move_cursor=False)
            return RemoteFrame(self, pf)
        return pf

    def set(self, name: str, value: float, *, at_s: float | None = None) -> None:
        """Set a stimulus signal ``"Frame.Signal"`` (physical value) from now on, or from rig time ``at_s``.

        With the vehicle: ``WheelSpeed.BrakeDemand_Nm`` is the driver's pedal (the vehicle brakes with it);
        any other signal of a frame the vehicle sends is overwritten on the wire (counter and CRC refilled).
        With the stimulus node: the signal of the frame it sends.
        """
        frame, signal = split_name(name)
        if self.four_wheel and name == "WheelSpeed.BrakeDemand_Nm":
            raise RigError("WheelSpeed.BrakeDemand_Nm is the quarter car's pedal; the four-channel ECU reads "
                           "WheelSpeedFront.MasterCylPressure_bar (the vehicle's follows its scenario's [driver]; "
                           "set it to change what the ECU reads)")
        if self.mode == "realtime" and self.config.plant == "vehicle" and name == "WheelSpeed.BrakeDemand_Nm":
            if at_s is not None:
                raise RigError("at_s= schedules on simulated time: lockstep only (in real time set it when due)")
            self._control("demand", value=float(value))
            return
        if self.node is not None and name == "WheelSpeed.BrakeDemand_Nm":
            veh = self.node.veh

            def act(v=float(value)):
                veh.brake_demand_nm = v
            self._at(at_s, act)
            return
        pf = self.frame(frame)
        override = getattr(pf, "_local", pf) is not self.il.frames.get(frame)
        self._at(at_s, lambda: pf.set(signal, value, override=override))

    def clear(self, name: str, *, at_s: float | None = None) -> None:
        """Stop overriding signal ``name`` on the vehicle's frames (the genuine value passes again)."""
        frame, signal = split_name(name)
        pf = self.il.rewriter(frame)
        if self.mode == "realtime" and self.config.plant == "vehicle":
            if at_s is not None:
                raise RigError("at_s= schedules on simulated time: lockstep only (in real time set it when due)")
            with pf.lock:
                pf.overrides.pop(signal, None)
            self._control("frame", frame=frame, call="clear", args=[signal])
            return

        def act():
            with pf.lock:
                pf.overrides.pop(signal, None)
        self._at(at_s, act)

    def at(self, at_s: float, action) -> None:
        """Call ``action()`` at the start of the period of rig time ``at_s`` (lockstep: exact)."""
        self._at(at_s, action)

    # ------------------------------------------------------------------ monitors
    def monitor_cycle_time(self, frame: str, **kw) -> CycleTimeMonitor:
        """Count cycle-time violations of ``frame`` from now to the end of the test (see monitors)."""
        with self._cv:
            m = CycleTimeMonitor(frame, start_s=kw.pop("start_s", self.now_s), **kw)
            self.monitors.append(m)
        return m

    def monitor_e2e(self, frame: str, **kw) -> E2EMonitor:
        """Count E2E errors (CRC, counter, DLC, range) of ``frame`` from now to the end of the test."""
        with self._cv:
            m = E2EMonitor(frame, start_s=kw.pop("start_s", self.now_s), **kw)
            self.monitors.append(m)
        return m

    def check_monitors(self) -> None:
        """AssertionError listing every monitor with violations (times of the offending frames)."""
        end = self.now_s
        if self.mode == "realtime":
            self._settle_monitors_rt(end)
        with self._cv:
            self._monitor_until = math.inf
            bad = []
            failing = []
            for m in self.monitors:
                m.finish(end)
                if not m.ok:
                    bad.append(m.failure())
                    failing.append(m)
            self._monitors_checked = True
        why = self._judge_monitors_rt(failing)
        if why:
            raise Inconclusive(why + ":\n  " + "\n  ".join(bad))
        if bad:
            rt = f"\n  {self.timing.summary()}" if self.mode == "realtime" else ""
            raise AssertionError("monitor violations up to " f"{end:.3f} s ({self.timebase}):\n  " + "\n  ".join(bad)
                                 + rt)

    # ------------------------------------------------------------------ tear down
    def write_log(self, path: str | Path) -> Path:
        """Every frame the rig observed as a candump log (timestamps = rig time), e.g. a reference for replay."""
        path = Path(path)
        w = can.CanutilsLogWriter(str(path), channel="can0")
        try:
            with self._cv:
                frames = list(self.frames)
            for t, msg in frames:
                w.on_message_received(can.Message(timestamp=t, arbitration_id=msg.arbitration_id,
                                                  is_extended_id=msg.is_extended_id, dlc=msg.dlc,
                                                  data=bytes(msg.data)))
        finally:
            w.stop()
        return path

    def pids(self) -> list[int]:
        """Processes this rig started (ECU, vehicle, bus server)."""
        out = [c.proc.pid for c in (self._procs.children if self._procs is not None else [])]
        if self._own_host and self._host is not None and self._host.server is not None:
            out.append(self._host.server.pid)
        return [p for p in out if p]

    def close(self) -> None:
        """Stop everything this rig started. Safe to call twice, and after a failed start."""
        self.closed = True
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._rt_stop.set()
        for th in self._threads:
            th.join(self.config.answer_timeout_s + 5.0)
        self._ecu_stop.set()
        th = getattr(self, "_ecu_thread", None)
        if th is not None:
            th.join(0.5 if self._ecu_lost else 5.0)  # a hung ECU's thread is a daemon: not waited for
        ecu = getattr(self, "ecu_child", None)
        if self._ecu_lost and ecu is not None and ecu.proc.poll() is None:
            ecu.proc.kill()  # hung or silent, the test failed on it: a hung loop never reads a SIGTERM's flag
        if self._procs is not None:
            self._procs.stop_all()
        self._rt_close()
        for bus in self._buses:
            shutdown_quietly(bus)
        self._buses.clear()
        if self._holds_host and self._host is not None:
            self._holds_host = False
            self._host.release()
        if self._own_host and self._host is not None:
            self._host.close()

    def __enter__(self) -> Rig:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["BusHost", "Hit", "Inconclusive", "ParticipantFailure", "Rig", "RigEvent", "RigConfig", "RigError", "default_bus", "load_ecu_build"]
