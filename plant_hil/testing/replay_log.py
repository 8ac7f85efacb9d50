"""A recorded log as replay input: its sensor frames per period and the ECU's recorded answers, for either rig.

``read_log(path)`` reads any log python-can reads (``can.LogReader``: candump ``.log`` as ``abs-hil run``
writes, Vector ``.asc``, ``.blf``, ASAM MDF4 ``.mf4``, ``.csv``, ``.trc``, ...) and tells the rig from the frames it holds (DBC
``RigVehicle``): the quarter car's log has WheelSpeed frames answered by BrakeCmd, the four-wheel vehicle's
WheelSpeedFront / WheelSpeedRear / Inertial frames answered by BrakePressureCmd.  A period's sensor frames start
with its key frame (WheelSpeed, WheelSpeedFront: the period's first frame, whose alive counter the command echoes;
the four-wheel ECU echoes the period's WheelSpeedRear, which carries the same counter) and hold what
the vehicle sent after it up to the next one; only the vehicle sends them, so their order in the log is its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can

from ecu.comms import dbc
from ecu.errors import AbsHilError
from plant_hil.can_logs import log_reader


class ReplayError(AbsHilError, ValueError):
    """The log cannot be replayed (unreadable, no sensor frames); the message says which file and why."""


@dataclass(frozen=True)
class LogKind:
    """What a rig's log holds: the vehicle kind, its sensor frames (key frame first), the ECU's command."""

    vehicle: str
    sensors: tuple[str, ...]
    command: str
    default_config: str  # the packaged scenario that calibrates the ECU when the log's folder names none
    #: the command's signals a replay compares with a tolerance by default (0: exact, named in the report)
    tolerance_signals: tuple[str, ...]

    @property
    def key(self) -> str:
        return self.sensors[0]


QUARTER_CAR = LogKind("quarter_car", ("WheelSpeed",), "BrakeCmd", "paper", ("BrakeTorqueCmd_Nm",))
FOUR_WHEEL = LogKind("four_wheel", ("WheelSpeedFront", "WheelSpeedRear", "Inertial"), "BrakePressureCmd",
                     "paper_4w", tuple(f"PressureCmd{w}_bar" for w in ("FL", "FR", "RL", "RR")))
KINDS = (QUARTER_CAR, FOUR_WHEEL)


@dataclass
class RecordedLog:
    path: Path
    #: each period's key sensor frame (WheelSpeed / WheelSpeedFront), in log order
    wheel: list[can.Message]
    brake: list[can.Message]
    #: index into ``brake`` of the answer to each period (None: unanswered in the log)
    answers: list[int | None]
    frames: int
    kind: LogKind = QUARTER_CAR
    #: each period's sensor frames as recorded, key frame first (the quarter car: the key frame alone)
    periods: list[list[can.Message]] | None = None

    def __post_init__(self) -> None:
        if self.periods is None:
            self.periods = [[w] for w in self.wheel]

    @property
    def duration_s(self) -> float:
        return self.wheel[-1].timestamp - self.wheel[0].timestamp if len(self.wheel) > 1 else 0.0


def pair(stream: list[tuple[str, can.Message]], by_echo: bool, command: str = "BrakeCmd") -> tuple[
        list[can.Message], list[can.Message], list[int | None]]:
    """(key sensor frames, command frames, answer index per key frame) from a stream of (kind, frame), kind "W"
    (a key frame) or "B" (a command)."""
    brake_msg = dbc.message(command)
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
            # frames keep their order on the bus; but a recorder hears two senders, so the sensor frame of k+1
            # (sent once the vehicle has its answer) may be logged before the answer to k. So the n-th command
            # answers the n-th period, whatever the interleaving.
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
    """The sensor frames per period and the command frames of a log, and which command answered which period.

    ``by_echo=False`` (lockstep logs): the n-th command answers the n-th period (one answer per period);
    ``by_echo=True`` (real-time logs): the first command echoing the key frame's alive counter does.
    """
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such log file")
    ids = {dbc.frame_id(name): (kind, name) for kind in KINDS for name in (*kind.sensors, kind.command)}
    frames: list[tuple[LogKind, str, can.Message]] = []
    n = 0
    try:
        with log_reader(path) as reader:
            for msg in reader:
                n += 1
                if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                    continue
                hit = ids.get(msg.arbitration_id)
                if hit is not None:
                    frames.append((hit[0], hit[1], msg))
    except Exception as exc:  # noqa: BLE001 - python-can raises many kinds for a bad file
        raise ReplayError(f"{path}: python-can cannot read it as a CAN log ({type(exc).__name__}: {exc}); "
                          f"expected candump .log, .asc, .blf, .mf4, .csv or .trc") from exc
    keyed = [k for k in KINDS if any(kind is k and name == k.key for kind, name, _ in frames)]
    if not keyed:
        keys = ", ".join(f"{k.key} 0x{dbc.frame_id(k.key):03X}" for k in KINDS)
        raise ReplayError(f"{path}: {n} frames, none with a sensor frame's ID of {dbc.dbc_path()} ({keys})")
    if len(keyed) > 1:
        raise ReplayError(f"{path}: holds both rigs' sensor frames ({', '.join(k.key for k in keyed)}): one rig's "
                          "log at a time")
    kind = keyed[0]
    stream: list[tuple[str, can.Message]] = []
    periods: list[list[can.Message]] = []
    for k, name, msg in frames:
        if k is not kind:
            continue
        if name == kind.command:
            stream.append(("B", msg))
        elif name == kind.key:
            stream.append(("W", msg))
            periods.append([msg])
        elif periods:  # a sensor frame before the first key frame belongs to no whole period
            periods[-1].append(msg)
    wheel, brake, answers = pair(stream, by_echo, kind.command)
    return RecordedLog(path, wheel, brake, answers, n, kind, periods)
