"""Log replay as stimulus: the WheelSpeed stream of a recorded log into the ECU, its answers against the log's.

``read_log(path)`` reads any log python-can reads (``can.LogReader``: candump ``.log`` as ``abs-hil run``
writes, Vector ``.asc``, ``.blf``, ASAM MDF4 ``.mf4``, ``.csv``, ``.trc``, ...) and keeps, in log order, the WheelSpeed frames and
the BrakeCmd frames, identified by the DBC.  ``replay(log, ...)`` starts a bus and an ECU (the rig of
:mod:`plant_hil.testing.rig`, no vehicle), sends the recorded WheelSpeed frames -- byte for byte as recorded --
and records the ECU's BrakeCmd answers:

* lockstep: frame by frame; after each WheelSpeed frame it sends a ``LockstepTick`` and waits for the ECU's
  answer (the ECU cycles once per tick), so the answers pair with the recorded ones by position;
* real time: at the log's own timing (relative timestamps, absolute deadlines on the wall clock); an answer is
  the first BrakeCmd that echoes the frame's alive counter (``SensorCounterEcho``), recorded and replayed alike.

``compare`` pairs recorded and replayed answers per WheelSpeed frame and reports every frame whose signals
differ by more than the tolerances (default: exact for everything but ``BrakeTorqueCmd_Nm``, 0 N m, i.e. bit
for bit; the CRC follows from the rest and is not compared as a signal), plus whether the two BrakeCmd
streams are identical byte for byte.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from ecu.comms import codec, dbc
from ecu.errors import AbsHilError
from plant_hil.can_logs import log_reader

#: Signals never compared: the CRC is a function of the others (and the counter, in real time, of the run).
IGNORED = {"CRC"}


class ReplayError(AbsHilError, ValueError):
    """The log cannot be replayed (unreadable, no WheelSpeed frames); the message says which file and why."""


@dataclass
class RecordedLog:
    path: Path
    wheel: list[can.Message]
    brake: list[can.Message]
    #: index into ``brake`` of the answer to each WheelSpeed frame (None: unanswered in the log)
    answers: list[int | None]
    frames: int

    @property
    def duration_s(self) -> float:
        return self.wheel[-1].timestamp - self.wheel[0].timestamp if len(self.wheel) > 1 else 0.0


def _pair(stream: list[tuple[str, can.Message]], by_echo: bool) -> tuple[list[can.Message], list[can.Message],
                                                                           list[int | None]]:
    """(WheelSpeed frames, BrakeCmd frames, answer index per WheelSpeed) from a stream of (kind, frame)."""
    brake_msg = dbc.message("BrakeCmd")
    wheel, brake, answers = [], [], []
    open_by_counter: dict[int, int] = {}
    for kind, msg in stream:
        if kind == "W":
            wheel.append(msg)
            answers.append(None)
            open_by_counter[msg.data[1] & 0x0F] = len(wheel) - 1
            continue
        brake.append(msg)
        if not by_echo:
            # Lockstep: the ECU answers every LockstepTick exactly once, in period order, and every sender's
            # frames keep their order on the bus; but a recorder hears two senders, so WheelSpeed k+1 (sent once
            # the vehicle has its answer) may be logged before the answer to k. So the n-th command answers the
            # n-th sensor frame, whatever the interleaving.
            continue
        try:
            d = brake_msg.decode(bytes(msg.data), decode_choices=False)
        except Exception:  # noqa: BLE001 - a mangled command answers nothing
            continue
        if not d.get("SensorEchoValid"):
            continue
        i = open_by_counter.pop(int(d["SensorCounterEcho"]), None)
        if i is not None and answers[i] is None:
            answers[i] = len(brake) - 1
    if not by_echo:
        answers = [i if i < len(brake) else None for i in range(len(wheel))]
    return wheel, brake, answers


def read_log(path: str | Path, *, by_echo: bool = False) -> RecordedLog:
    """The WheelSpeed and BrakeCmd frames of a log, and which command answered which sensor frame.

    ``by_echo=False`` (lockstep logs): the n-th BrakeCmd answers the n-th WheelSpeed frame (one answer per period);
    ``by_echo=True`` (real-time logs): the first BrakeCmd echoing its alive counter does.
    """
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such log file")
    wid, bid = dbc.frame_id("WheelSpeed"), dbc.frame_id("BrakeCmd")
    stream = []
    n = 0
    try:
        with log_reader(path) as reader:
            for msg in reader:
                n += 1
                if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                    continue
                if msg.arbitration_id == wid:
                    stream.append(("W", msg))
                elif msg.arbitration_id == bid:
                    stream.append(("B", msg))
    except Exception as exc:  # noqa: BLE001 - python-can raises many kinds for a bad file
        raise ReplayError(f"{path}: python-can cannot read it as a CAN log ({type(exc).__name__}: {exc}); "
                          f"expected candump .log, .asc, .blf, .mf4, .csv or .trc") from exc
    wheel, brake, answers = _pair(stream, by_echo)
    if not wheel:
        raise ReplayError(f"{path}: {n} frames, none with the WheelSpeed ID 0x{wid:03X} of {dbc.dbc_path()}")
    return RecordedLog(path, wheel, brake, answers, n)


@dataclass
class Tolerances:
    """Allowed |recorded - replayed| per BrakeCmd signal (physical units); signals not named must be equal."""

    per_signal: dict[str, float] = field(default_factory=lambda: {"BrakeTorqueCmd_Nm": 0.0})
    ignore: frozenset[str] = frozenset(IGNORED)

    def allowed(self, signal: str) -> float:
        return self.per_signal.get(signal, 0.0)


@dataclass
class Difference:
    index: int  # WheelSpeed frame index in the log
    time_s: float  # lockstep: simulated time of that frame (index * period); real time: log time since the first
    signal: str
    recorded: float | None
    replayed: float | None

    def __str__(self) -> str:
        f = lambda v: "missing" if v is None else f"{v:g}"  # noqa: E731
        return f"frame {self.index} at {self.time_s:.3f} s: {self.signal} recorded {f(self.recorded)}, " \
               f"replayed {f(self.replayed)}"


@dataclass
class ReplayResult:
    log: Path
    mode: str
    wheel_frames: int
    recorded_answers: int
    replayed_answers: int
    bit_identical: bool
    differences: list[Difference]
    frames_differing: int
    tolerances: Tolerances
    wall_s: float
    replayed: list[can.Message | None] = field(repr=False, default_factory=list)
    #: real time: why the differences cannot be blamed on the ECU ('' if they can): the replayer itself sent a
    #: frame at or before the first difference later than the ECU waits for it (see _replay_verdict)
    inconclusive: str = ""

    @property
    def ok(self) -> bool:
        return not self.differences

    def summary(self, limit: int = 20) -> str:
        head = (f"replay of {self.log} ({self.mode}): {self.wheel_frames} WheelSpeed frames, "
                f"{self.recorded_answers} recorded / {self.replayed_answers} replayed BrakeCmd answers; "
                f"BrakeCmd stream {'bit-identical' if self.bit_identical else 'differs'}; "
                f"{self.frames_differing} frame(s) outside tolerance "
                f"({', '.join(f'{k} {v:g}' for k, v in self.tolerances.per_signal.items()) or 'exact'})")
        lines = [head] + [f"  {d}" for d in self.differences[:limit]]
        if len(self.differences) > limit:
            lines.append(f"  ... {len(self.differences) - limit} more differences")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"log": str(self.log), "mode": self.mode, "wheel_frames": self.wheel_frames,
                "recorded_answers": self.recorded_answers, "replayed_answers": self.replayed_answers,
                "bit_identical": self.bit_identical, "frames_differing": self.frames_differing,
                "tolerances": self.tolerances.per_signal, "wall_s": self.wall_s,
                "differences": [d.__dict__ for d in self.differences]}

    def assert_ok(self) -> None:
        if not self.ok and self.inconclusive:
            from plant_hil.testing.rt_timing import Inconclusive

            raise Inconclusive(f"{self.inconclusive}:\n{self.summary(5)}")
        if not self.ok:
            raise AssertionError(self.summary())


def compare(log: RecordedLog, replayed: list[can.Message | None], tol: Tolerances, *, mode: str,
            wall_s: float = 0.0, compare_counter: bool = True, period_s: float | None = None) -> ReplayResult:
    """Recorded answer vs replayed answer per WheelSpeed frame (see the module docstring)."""
    m = dbc.message("BrakeCmd")
    t0 = log.wheel[0].timestamp
    diffs: list[Difference] = []
    frames_bad = 0
    identical = True
    ignore = set(tol.ignore) | (set() if compare_counter else {"AliveCounter"})

    def dec(msg):
        if msg is None:
            return None
        try:
            return m.decode(bytes(msg.data), decode_choices=False)
        except Exception:  # noqa: BLE001 - cantools raises several types for a mangled frame: it explains nothing
            return {}
    for i, w in enumerate(log.wheel):
        ai = log.answers[i]
        rec = log.brake[ai] if ai is not None else None
        rep = replayed[i] if i < len(replayed) else None
        if (rec is None) != (rep is None) or (rec is not None and bytes(rec.data) != bytes(rep.data)):
            identical = False
        if rec is None and rep is None:
            continue
        t = i * period_s if period_s is not None else w.timestamp - t0
        if rec is None or rep is None:
            diffs.append(Difference(i, t, "BrakeCmd", None if rec is None else 1.0, None if rep is None else 1.0))
            frames_bad += 1
            continue
        a, b = dec(rec), dec(rep)
        bad = False
        for s in m.signals:
            if s.name in ignore:
                continue
            va, vb = a.get(s.name), b.get(s.name)
            if va is None or vb is None or abs(float(va) - float(vb)) > tol.allowed(s.name) + 1e-9:
                diffs.append(Difference(i, t, s.name, None if va is None else float(va),
                                        None if vb is None else float(vb)))
                bad = True
        frames_bad += bad
    rec_n = sum(a is not None for a in log.answers)
    rep_n = sum(r is not None for r in replayed)
    return ReplayResult(log.path, mode, len(log.wheel), rec_n, rep_n, identical, diffs, frames_bad, tol, wall_s,
                        list(replayed))


def _replay_lockstep(rig, log: RecordedLog, answer_timeout_s: float) -> list[can.Message | None]:
    bus = rig.open_bus(can_filters=dbc.can_filters("BrakeCmd"))
    tick = codec.frame_codec("LockstepTick").encode
    out: list[can.Message | None] = []
    for k, w in enumerate(log.wheel):
        bus.send(can.Message(arbitration_id=w.arbitration_id, is_extended_id=False, dlc=w.dlc, data=bytes(w.data)))
        bus.send(tick((k,)))  # the ECU runs one cycle per tick (ecu.runtime.run_lockstep)
        got = bus.recv(answer_timeout_s)
        if got is None:  # the ECU exited, hung or fell silent: the replay fails naming it, without waiting on
            rig._k, rig._ticks = k, k + 1
            rig._no_answer(answer_timeout_s)
            rig.check_participants()
        rig.store.update(got, k * rig.period_s)  # the newest answer, for what the rig reports
        out.append(got)
    return out


def _replay_verdict(result: ReplayResult, log: RecordedLog, late_s: list[float], period_s: float) -> str:
    """'' if the replay's differences are the ECU's, else the inconclusive reason.  In real time an ECU cycle
    answers the newest of the frames it found, so the answers compare only as long as each run, the recorded and
    the replayed, answered every frame: from a frame one of them left unanswered while it went on answering later
    (two frames in one cycle: the host's timing), the controller has integrated another input sequence, and so
    from a frame that the replayer (a thread of the test process) sent later than its usual phase by more than
    the ECU's receive deadline (ecu.rt.sensor_sync; rt_timing.SensorSlots tracks the phase).  An ECU that stops
    answering answers nothing later: that is a failure."""
    from ecu.rt.sensor_sync import SyncConfig
    from plant_hil.testing.rt_timing import SensorSlots

    first = min((d.index for d in result.differences), default=None)
    if first is None:
        return ""
    for name, answered in (("recorded", [a is not None for a in log.answers]),
                           ("replayed", [r is not None for r in result.replayed])):
        for j in range(min(first + 1, len(answered))):
            if not answered[j] and any(answered[j + 1:]):
                return (f"inconclusive: the {name} run left frame {j} unanswered and answered later frames (one ECU "
                        f"cycle found two frames: the host's timing), at or before the first difference (frame "
                        f"{first}); the answers from there follow another input sequence (wall time, real time)")
    sync = SyncConfig()
    limit_s = sync.deadline_periods * period_s
    phase = SensorSlots(period_s, sync.gain)
    for j, late in enumerate(late_s[:first + 2]):
        over = phase.excess(late)
        phase.phase_s = late if phase.phase_s is None else phase.phase_s + sync.gain * (late - phase.phase_s)
        if over > limit_s:
            return (f"inconclusive: the replayer sent frame {j} {over * 1e3:.2f} ms later than its usual phase, "
                    f"beyond the {limit_s * 1e3:g} ms the ECU waits for a frame, at or before the first difference "
                    f"(frame {first}) (wall time, real time)")
    return ""


def _replay_realtime(rig, log: RecordedLog, settle_s: float = 0.2) -> tuple[list[can.Message | None], list[float]]:
    import threading

    send_bus = rig.open_bus()
    rx_bus = rig.open_bus(can_filters=dbc.can_filters("BrakeCmd"))
    sent_at: list[float] = []
    late_s: list[float] = []  # each frame's send time after its due time (the replayer's own lateness)
    rx: list[can.Message] = []
    stop = threading.Event()

    def listen():
        while not stop.is_set():
            msg = rx_bus.recv(0.05)
            if msg is not None:
                rx.append(msg)
    th = threading.Thread(target=listen, name="replay-rx", daemon=True)
    th.start()
    t_log0 = log.wheel[0].timestamp
    t0 = time.monotonic() + 0.05
    try:
        for w in log.wheel:
            due = t0 + (w.timestamp - t_log0)
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            # the time before the send: no answer can be stamped before it (taken after the send, a descheduled
            # replayer would put the answer before its frame and pair it with the frame 16 counters earlier)
            sent_at.append(time.monotonic())
            late_s.append(sent_at[-1] - due)
            send_bus.send(can.Message(arbitration_id=w.arbitration_id, is_extended_id=False, dlc=w.dlc,
                                      data=bytes(w.data)))
        time.sleep(settle_s)
    finally:
        stop.set()
        th.join(2.0)
    # The first command echoing a frame's counter answers it (same rule as for the recorded log). Commands are
    # merged into the send sequence by time: each after the last frame sent before it was received (python-can
    # timestamps are wall clock; converted to monotonic).
    wall_off = time.time() - time.monotonic()
    stream = [("W", w) for w in log.wheel]
    merged, j = [], 0
    for msg in rx:
        t = (msg.timestamp - wall_off) if msg.timestamp else 0.0
        while j < len(stream) and sent_at[j] <= t:
            merged.append(stream[j])
            j += 1
        merged.append(("B", msg))
    merged += stream[j:]
    _, brake, answers = _pair(merged, by_echo=True)
    return [brake[a] if a is not None else None for a in answers], late_s


def replay(log: str | Path | RecordedLog, *, config: str | Path = "paper", mode: str = "lockstep",
           bus: str | None = None, controller: str = "acm", ecu_overrides: Mapping[str, Any] | None = None,
           tolerances: Tolerances | None = None, workdir: Path | None = None, bus_host=None,
           answer_timeout_s: float = 0.8, ecu_build: str | None = None) -> ReplayResult:
    """Feed the log's WheelSpeed stream into an ECU calibrated by ``config`` (+ ``ecu_overrides``) and compare."""
    from plant_hil.testing.rig import Rig, RigConfig

    if mode not in ("lockstep", "realtime"):
        raise ReplayError(f"mode: 'lockstep' or 'realtime', got {mode!r}")
    rec = log if isinstance(log, RecordedLog) else read_log(log, by_echo=(mode == "realtime"))
    tol = tolerances or Tolerances()
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="abs-replay-")
        workdir = Path(tmp.name)
    cfg = RigConfig(config, mode=mode, bus=bus, controller=controller, plant="none",
                    ecu_overrides=dict(ecu_overrides or {}), answer_timeout_s=answer_timeout_s,
                    ecu_build=ecu_build)
    t0 = time.monotonic()
    try:
        with Rig(cfg, workdir=workdir, bus_host=bus_host) as rig:
            late_s: list[float] = []
            if mode == "lockstep":
                replayed = _replay_lockstep(rig, rec, answer_timeout_s)
            else:
                replayed, late_s = _replay_realtime(rig, rec)
                rig.check_participants()  # an ECU that exited meanwhile fails the replay as itself
            rig_period_s = rig.period_s
    finally:
        if tmp is not None:
            tmp.cleanup()
    result = compare(rec, replayed, tol, mode=mode, wall_s=time.monotonic() - t0,
                     compare_counter=(mode == "lockstep"), period_s=rig_period_s if mode == "lockstep" else None)
    if mode == "realtime":
        result.inconclusive = _replay_verdict(result, rec, late_s, rig_period_s)
    return result


def write_report(result: ReplayResult, path: Path) -> None:
    path.write_text(json.dumps(result.to_dict(), indent=2) + "\n")
