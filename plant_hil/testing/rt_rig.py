"""The real-time side of the rig (a base of :class:`plant_hil.testing.rig.Rig`): its processes, its record, its
own timing.

Participants, each a process of its own: the ECU (``python -m ecu --mode realtime``, with ``--rt``), the plant
(``plant_hil.testing.rt_plant``: the vehicle, or the stimulus node) and the tap (``plant_hil.testing.rt_tap``),
with the real-time options `abs-hil run --rt` uses (SCHED_FIFO where the system grants it: ECU 80, vehicle 70,
tap 60; the ECU on the last CPU, the plant on another, the tap unpinned).  They start at once; the plant's loop
waits for the rig's "go" until every one of them is ready.  The test process only reads: the tap's records (every
frame with its bus stamp) and the plant's reports (rig time 0, late periods, acks).

The record.  A check is judged on the stamped record, never on when the test process got to run: the rig keeps
a cursor (``now_s``) and consumes the record in order up to it, exactly as the lockstep rig consumes simulated
periods; ``run_until(t)`` moves the cursor to ``t`` once the tap's record is complete up to ``t``, and a window
check reads the frames stamped inside its window, however late the test process looks at them.  A stimulus
(``set``, ``frame(...).wrong_crc(n)``, ...) is applied by the plant at the first period at or after the cursor it
could still reach; the plant acknowledges the rig time it took effect, and the cursor moves there (the windows
after it count from the stimulus, as the lockstep rig's start at the period after a wait).

Cycle-time monitors time a frame that answers a sensor frame (the command, BrakeCmd or BrakePressureCmd:
``SensorEchoValid``, ``SensorCounterEcho``) net of that sensor frame's lateness against its period slot: the ECU's
cycle follows its sensor frames (``ecu.rt.sensor_sync``; the four-wheel ECU's cycle is released by the period's
WheelSpeedRear, whose alive counter its command echoes), so the vehicle process's send jitter would otherwise be counted as the
ECU's; the monitor then measures what a bench with an exact sensor clock would.  A violation is placed at the
frame's own stamp, where the rig's stalls are.  A command that repeats its predecessor's echo ran at the ECU's
deadline without a new sensor frame: the frame that missed it is the sensor's stall (``SensorSlots.answer``).

The rig's own timing (``plant_hil.testing.rt_timing``, the CPUs' stall probes ``rt_probe``) decides when a check
is inconclusive (``plant_hil.testing.rt_verdicts``).
"""

from __future__ import annotations

import collections
import functools
import itertools
import json
import os
import socket
import threading
import time
from pathlib import Path

import can

from ecu.comms import dbc
from plant_hil.testing import rt_link
from plant_hil.testing.rig_config import Request, RigError
from plant_hil.testing.rig_files import dumps
from plant_hil.testing.rt_timing import CpuProbes, RigTiming, SensorSlots, signal_bit
from plant_hil.testing.rt_verdicts import ACK_TIMEOUT_S, HORIZON_S, RealTimeVerdicts
from plant_hil.testing.watch import RigEvent

#: how far beyond a monitor's end the real-time record is read before it is judged: the answer to the window's
#: last sensor frame (up to the sensor-lateness tolerance, 1 ms, plus the ECU's response) is stamped after it
MONITOR_SETTLE_S = 0.003

#: an ECU that sends no command for this long of rig time while the sensor frames keep coming has stopped
#: answering (hung or silent); a rig stall over the same time explains it instead
SILENT_S = 0.1
#: a stimulus that took effect later than this after the cursor is listed as a rig event (the test process
#: was late to ask for it)
LATE_STIMULUS_S = 0.005

class RealTimeSide(RealTimeVerdicts):
    """Start, record and timing of the real-time rig (see the module docstring)."""

    def _rt_init(self) -> None:
        self.timing = RigTiming()
        self.probes = CpuProbes(self.timing)
        self._cursor = 0.0
        self._rt_pending: collections.deque = collections.deque()
        self._rt_horizon = -1e9  # rig time up to which the tap's record is complete (its newest read)
        self._t0_wall: float | None = None
        self._acks: dict[int, dict] = {}
        self._ids = itertools.count(1)
        self._rt_end_s: float | None = None
        self._last_cmd_s: float | None = None
        self._first_wheel_s: float | None = None
        self._silence_checked = False
        self._clock_skew_s = 0.0  # largest (bus stamp - tap read): a sender's clock ahead of the tap's
        self._timing_id = dbc.frame_id("EcuTiming")
        self._timing_prev_s: float | None = None  # the ECU's previous EcuTiming: the start of its next window
        self._ws_slots: SensorSlots | None = None  # each sync frame's lateness against its period slot
        self._control_sock: socket.socket | None = None
        self._tap_fd: int | None = None
        self.plant_rt: dict = {}
        self._plant_at_s = -1e9  # rig time up to which the plant has reported its timing

    # ------------------------------------------------------------------ start
    @functools.cached_property
    def _wheel_id(self) -> int:
        """The sync frame's ID (read once the scenario is loaded: it names the rig's frames)."""
        return dbc.frame_id(self.sync_frame)

    @functools.cached_property
    def _brake_id(self) -> int:
        return dbc.frame_id(self.command_frame)

    def _ecu_rt_args(self) -> list[str]:
        return ["--rt", "--cpu-latency-us", "0"] if self.config.rt else []

    def _start_realtime_processes(self) -> None:
        """The tap, the stall probes and the plant start while the ECU (started before them) imports; the plant
        then waits for the rig's "go", sent once every one of them is ready (the tap reading: the plant's first
        frames are recorded and answered)."""
        cfg = self.config
        procs = self._processes()
        spec = self._host.spec
        r, w = os.pipe()
        self._tap_fd = r
        try:
            ecu = getattr(self, "ecu_child", None)
            tap = procs.start("tap", ["-m", "plant_hil.testing.rt_tap", "--bus", spec, "--fd", str(w)]
                              + (["--rt"] if cfg.rt else [])
                              + (["--watch-pid", str(ecu.proc.pid)] if ecu is not None else []),
                              ready_timeout_s=cfg.ready_timeout_s, defer_ready=True, pass_fds=(w,))
            self._start_plant(procs)
            if cfg.rt:
                self.probes.start(procs, w, cfg.ready_timeout_s)
            procs.wait_ready(tap)
        finally:
            os.close(w)
        threading.Thread(target=self._tap_reader, name="rig-tap-reader", daemon=True).start()
        self._ecu_ready()
        procs.wait_ready(self.plant_child)
        rt_link.send_msg(self._control_sock, op="go")
        threading.Thread(target=self._control_reader, name="rig-control-reader", daemon=True).start()
        with self._cv:
            end = time.monotonic() + cfg.ready_timeout_s
            while self._t0_wall is None and not self._ended:
                if time.monotonic() > end:
                    raise RigError(f"the {self._plant_name} process did not start its loop within "
                                   f"{cfg.ready_timeout_s} s")
                self._cv.wait(0.05)
                self._poll_ecu()

    def _start_plant(self, procs) -> None:
        """The vehicle (or stimulus node) process; it is ready when built, and starts its loop on the rig's "go"."""
        cfg = self.config
        scen = self.workdir / "scenario.toml"
        scen.write_text(dumps(self._scenario_data))
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._control_sock = ours
        argv = ["-m", "plant_hil.testing.rt_plant", "--scenario", str(scen), "--plant", cfg.plant, "--bus",
                self._host.spec, "--control-fd", str(theirs.fileno()), "--seed", str(cfg.seed), "--wait-for-go-s",
                str(cfg.ready_timeout_s)]
        if cfg.plant == "stimulus":
            argv += ["--stimulus", json.dumps(self._stimulus_values())]
        if cfg.link_faults:
            lf = self.workdir / "link_faults.toml"
            lf.write_text(dumps(dict(cfg.link_faults)))
            argv += ["--link-faults", str(lf)]
        if cfg.sensor_faults is not None:
            argv += ["--sensor-faults", str(Path(cfg.sensor_faults).resolve())]
        if cfg.rt:
            n_cpu = os.cpu_count() or 1
            argv += ["--rt", "--cpu", str((n_cpu - 2) % n_cpu)]  # the ECU has the last CPU (python -m ecu --rt)
        try:
            self.plant_child = procs.start("plant", argv, ready_timeout_s=cfg.ready_timeout_s, defer_ready=True,
                                           pass_fds=(theirs.fileno(),))
        finally:
            theirs.close()

    @property
    def _plant_name(self) -> str:
        return "vehicle" if self.config.plant == "vehicle" else "stimulus node"

    def _stimulus_values(self) -> dict:
        """{frame: {signal: value}} the stimulus node starts with (the E2E fields are its own)."""
        self._setup_stimulus()
        from ecu.comms import e2e

        return {n: {s: v for s, v in pf.values.items() if s not in (e2e.CRC_SIGNAL, e2e.COUNTER_SIGNAL)}
                for n, pf in self.il.frames.items()}

    def _refused_after(self, late_s: float) -> float:
        """How long after a vehicle period ``late_s`` late the ECU refuses its sensor frames: a period that skips
        n deadlines jumps the alive counter by n + 1 (it counts slots); beyond the frame's E2E max delta the
        receive check follows the new sequence only after ``resync_frames`` frames in it, and the cycle after
        the first accepted one is the first the frames release on their phase again.  0 for the stimulus node
        (its frames are the test's)."""
        if self.config.plant != "vehicle":
            return 0.0
        from ecu.comms import e2e

        skipped = int(late_s / self.period_s + 1e-6)
        cfg = e2e.config(self.sync_frame)
        if cfg is None or skipped + 1 <= cfg.max_delta_counter:
            return 0.0
        return (self.ecu_safety.resync_frames + 1) * self.period_s

    @property
    def _sensor_deadline_s(self) -> float:
        """A sensor frame later than this after its slot may miss the ECU cycle it should release (the ECU's
        receive deadline after the phase it expects the frame at, ecu.rt.sensor_sync.SyncConfig.deadline_periods):
        that cycle's timing is the rig's."""
        from ecu.rt.sensor_sync import SyncConfig

        return SyncConfig().deadline_periods * self.period_s

    @property
    def _sensor_slots(self) -> SensorSlots:
        if self._ws_slots is None:
            from ecu.rt.sensor_sync import SyncConfig

            self._ws_slots = SensorSlots(self.period_s, SyncConfig().gain)
        return self._ws_slots

    # ------------------------------------------------------------------ readers (threads: they only queue)
    def _tap_reader(self) -> None:
        size = rt_link.RECORD.size
        buf = b""
        fd = self._tap_fd
        while True:
            try:
                chunk = os.read(fd, 1 << 16)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            n = len(buf) // size * size
            recs = list(rt_link.RECORD.iter_unpack(buf[:n]))
            buf = buf[n:]
            with self._cv:
                t0 = self._t0_wall
                for rec in recs:
                    if rec[2] != rt_link.PROBE_ID:
                        self._rt_pending.append(rec)
                    elif t0 is not None:  # a probe's record says nothing of how far the tap has read
                        self.probes.record(rec[4], rec[0] - t0, rec[1] - t0, rec[5])
                self._cv.notify_all()

    def _control_reader(self) -> None:
        sock = self._control_sock
        while True:
            try:
                msg = rt_link.recv_msg(sock)
            except OSError:
                return
            if msg is None:
                return
            with self._cv:
                ev = msg.get("ev")
                if ev == "t0":
                    self._t0_wall = float(msg["wall"])
                elif ev == "ack":
                    self._acks[msg.get("id")] = msg
                elif ev == "at":
                    self._plant_at_s = float(msg["t_s"])
                elif ev == "late":
                    late_s = float(msg["late_s"])
                    self.timing.plant_late(self._plant_name, float(msg["t_s"]), late_s, self._refused_after(late_s))
                elif ev == "end" and not self._closing:
                    end_s = time.time() - (self._t0_wall or time.time())
                    self._rt_end_s = end_s
                    what = ("stopped" if msg.get("stopped") else msg.get("outcome", "ended"))
                    self._ended = self._ended or (f"the {self._plant_name} {what} at {float(msg.get('sim_s', 0)):.3f} "
                                                  f"s (simulated)")
                self._cv.notify_all()

    # ------------------------------------------------------------------ the record
    def _rt_consume(self, until_s: float, req=None) -> None:
        """Consume the record in order up to rig time ``until_s`` (under the lock); stops at a hit of ``req``."""
        t0 = self._t0_wall
        if t0 is None:
            return
        pending = self._rt_pending
        timing = self.timing
        while pending:
            stamp, read, fid, flags, dlc, data = pending[0]
            t = stamp - t0
            tr = read - t0
            if tr > self._rt_horizon:
                self._rt_horizon = tr
            if fid == rt_link.HEARTBEAT_ID:
                pending.popleft()
                continue
            if fid == rt_link.RUNQ_ID:
                pending.popleft()
                timing.host_wait("ECU", t, tr, int.from_bytes(data, "little") * 1e-9)
                continue
            if fid == rt_link.DROP_ID:
                pending.popleft()
                timing.tap_lost(t, tr, int.from_bytes(data, "little"))
                continue
            if t > until_s:
                break
            pending.popleft()
            timing.tap_record(t, tr)
            if stamp - read > self._clock_skew_s:
                self._clock_skew_s = stamp - read
            msg = can.Message(timestamp=t, arbitration_id=fid, is_extended_id=bool(flags & rt_link.FLAG_EXTENDED),
                              dlc=dlc, data=data[:dlc])
            monitor_t = None
            if fid == self._brake_id:
                self._last_cmd_s = t
                (vb, vs), (eb, es) = (signal_bit(self.command_frame, "SensorEchoValid"),
                                      signal_bit(self.command_frame, "SensorCounterEcho"))
                if dlc > max(vb, eb) and (data[vb] >> vs) & 1:  # it answers the sensor frame it echoes
                    echo = (data[eb] >> es) & 0x0F
                    monitor_t = self._sensor_slots.command_time(t, echo, self._sensor_deadline_s)
                    missed = self._sensor_slots.answer(echo)
                    if missed is not None and missed[1] <= self._sensor_deadline_s:  # (later ones are counted)
                        timing.sensor_late(self._plant_name, *missed)
            elif fid == self._timing_id and "EcuTiming" not in self.il.frames:  # the ECU's, not the test's
                self._ecu_window(t, msg)
            elif fid == self._wheel_id:
                # the sensor frame's lateness against its period slot (the plant's period k is due at k * period)
                cb, cs = signal_bit(self.sync_frame, "AliveCounter")
                if dlc > cb:
                    over = self._sensor_slots.frame(t, (data[cb] >> cs) & 0x0F)
                    # later than the ECU waits, or (the ECU's own record) after it ran that cycle without it
                    if over > self._sensor_deadline_s or self._sensor_slots.missed_by_newest() is not None:
                        timing.sensor_late(self._plant_name, t - over, over)
                if t >= 0:
                    if self._first_wheel_s is None:
                        self._first_wheel_s = t
                    self._watch_silence(t)
            self._observe_one(msg, t, monitor_t)
            if req is not None and req.hit is not None:
                return
        # the horizon also moves with records still queued beyond until_s
        if pending:
            tr = pending[-1][1] - t0
            if tr > self._rt_horizon:
                self._rt_horizon = tr

    def _ecu_window(self, t: float, msg: can.Message) -> None:
        """The ECU's EcuTiming report of the window since its previous one (see rt_timing.RigTiming.ecu_window)."""
        from ecu.rt.sensor_sync import SyncConfig

        if self._timing_prev_s is not None and t <= self._timing_prev_s:
            return  # taken in ahead of the cursor already (_await_ecu_timing)
        start, self._timing_prev_s = self._timing_prev_s, t
        if start is None:
            return
        try:
            v = dbc.message("EcuTiming").decode(bytes(msg.data), decode_choices=False)
        except Exception:  # noqa: BLE001 - a mangled frame reports nothing (cantools raises several types)
            return
        fit_s = (1.0 - SyncConfig().window_open_periods) * self.period_s
        self.timing.ecu_window(start, t, float(v["WakeLatenessMax_us"]) * 1e-6, float(v["ExecTimeMax_us"]) * 1e-6,
                               fit_s)

    def _watch_silence(self, t: float) -> None:
        """The ECU stopped answering: sensor frames for SILENT_S without a command (fatal)."""
        last = self._last_cmd_s
        since = last if last is not None and last >= self._first_wheel_s else self._first_wheel_s
        if t - since <= SILENT_S or self._fatal is not None or self._rt_end_s is not None:
            return
        if self.timing.beyond(since, t, SILENT_S / 2):
            return  # the rig stalled itself over that time: the checks over it are inconclusive
        self._poll_ecu()
        if self._fatal is not None:
            return
        self._ecu_lost = True
        pid = getattr(getattr(self, "ecu_child", None), "proc", None)
        cmd = self.command_frame
        seen = f"last {cmd} at {last:.3f} s" if last is not None else f"no {cmd} ever"
        self._fail("ECU", f"stopped answering (hung or silent): no {cmd} for {(t - since) * 1e3:.0f} ms up to "
                          f"{t:.3f} s while the {self._plant_name}'s {self.sync_frame} frames kept coming ({seen}; its "
                          f"process{f' (pid {pid.pid})' if pid else ''} still running)", t)

    def _advance_rt(self, req, inclusive: bool = True):
        """Consume the record over [req.start_s, req.end_s] (up to a hit); the cursor moves to the hit or the end."""
        end = req.end_s
        bound = time.monotonic() + (end - self._cursor) + self.config.answer_timeout_s + 10.0
        with self._cv:
            self._req = req
            try:
                while True:
                    self._rt_consume(end, req)
                    if req.hit is not None:
                        self._cursor = req.hit.time_s
                        break
                    if self._fatal is not None:
                        self._cursor = max(self._cursor, min(end, self._fatal.time_s))
                        break
                    complete = self._rt_horizon >= end + HORIZON_S
                    if complete and (not self._rt_pending or self._rt_pending[0][0] - self._t0_wall > end):
                        self._cursor = end
                        break
                    if self._rt_end_s is not None and self._rt_horizon >= self._rt_end_s + HORIZON_S:
                        if self._rt_end_s < end:
                            self._cursor = max(self._cursor, self._rt_end_s)
                            break
                    if time.monotonic() > bound:
                        self._poll_procs()
                        if self._fatal is not None:
                            continue
                        raise RigError(f"real time: the tap's record did not reach {end:.3f} s (it is at "
                                       f"{self._rt_horizon:.3f} s) within the wall time that allows")
                    self._cv.wait(0.01)
                    self._poll_procs()
            finally:
                req.done = True
                self._req = None
        return req

    def _settle_monitors_rt(self, end: float) -> None:
        """Before the monitors are judged up to ``end``: consume the record ``MONITOR_SETTLE_S`` beyond it, the
        monitors taking only frames they judge at or before ``end``. A command is judged at its stamp less its
        sensor frame's lateness, so the answer to the last sensor frame of the window can be stamped after ``end``;
        without this its interval would be judged open (a timeout) while the record beyond ``end`` also holds the
        stall that explains it."""
        self._monitor_until = end
        try:
            self._advance_rt(Request(end, end + MONITOR_SETTLE_S, 0, None, None))
        except RigError:
            pass  # the record ends earlier (the rig ended): the monitors judge what there is

    def _poll_procs(self) -> None:
        """The ECU's exit is fatal; so is the plant's or the tap's before the rig closes."""
        self._poll_ecu()
        if self._fatal is not None or self._closing:
            return
        for child in (self._procs.children if self._procs is not None else ()):
            probe = child.name.startswith("probe")
            if not (probe or child.name in ("plant", "tap")) or child.proc.poll() is None:
                continue
            if (child.name == "plant" and self._rt_end_s is not None or probe) and child.proc.returncode == 0:
                continue  # a probe without SCHED_FIFO ends at once and measures nothing (rt_probe)
            from plant_hil.runs.processes import tail

            who = (self._plant_name if child.name == "plant" else f"stall probe of CPU {child.name[5:]}" if probe
                   else "tap")
            err = tail(child.stderr_path, 400).replace("\n", " | ")
            self._fail(f"the {who}", f"process (pid {child.proc.pid}) exited with status {child.proc.returncode}"
                       + (f"; its stderr: {err}" if err else ""), self._cursor)

    # ------------------------------------------------------------------ control of the plant
    def _control(self, op: str, *, move_cursor: bool = True, **kw) -> dict:
        """A request to the plant at the cursor; waits for its ack (the rig time it took effect)."""
        if self._control_sock is None:
            raise RigError("the real-time rig has no plant to control (plant='none')")
        rid = next(self._ids)
        at_s = self._cursor
        try:
            rt_link.send_msg(self._control_sock, op=op, id=rid, at_s=at_s, **kw)
        except OSError as exc:
            raise RigError(f"the {self._plant_name} process cannot be reached ({exc})") from exc
        deadline = time.monotonic() + ACK_TIMEOUT_S
        with self._cv:
            while rid not in self._acks:
                self._poll_procs()
                if self._fatal is not None:
                    self.check_participants()
                if time.monotonic() > deadline:
                    raise RigError(f"the {self._plant_name} did not acknowledge {op} {kw} within {ACK_TIMEOUT_S} s")
                self._cv.wait(0.01)
            reply = self._acks.pop(rid)
        if reply.get("error"):
            raise RigError(f"the {self._plant_name} refused {op} {kw}: {reply['error']}")
        t = float(reply.get("t_s", at_s))
        if move_cursor and t > self._cursor:
            if t - at_s > LATE_STIMULUS_S:
                self.events.append(RigEvent(t, "rig", f"applied {op} {kw.get('frame', '')} "
                                                      f"{kw.get('call', '')} {(t - at_s) * 1e3:.1f} ms after the "
                                                      f"cursor at {at_s:.3f} s (the test process was late); the "
                                                      f"checks after it count from {t:.3f} s"))
            self._advance_rt(Request(self._cursor, t, 0, None, None))
        return reply

    def _rt_close(self) -> None:
        for closer in (self._control_sock,):
            if closer is not None:
                try:
                    closer.close()
                except OSError:
                    pass
        self._control_sock = None
        if self._tap_fd is not None:
            try:
                os.close(self._tap_fd)
            except OSError:
                pass
            self._tap_fd = None
