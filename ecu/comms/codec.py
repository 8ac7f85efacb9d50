"""The only place frames are built and parsed.

Encoders take plain floats/ints (SI units, names as in the DBC) and return a ``can.Message``. They run on
functions compiled at load time from the cantools Database (``ecu.comms.compiled``: layout, scaling, ranges,
choices and E2E data IDs all read from the DBC), with a table-driven CRC-8/H2F for E2E profile 2; the hot path
calls no cantools. ``ecu.comms.reference_codec`` is the same codec through cantools (slow path, and the oracle of
tests/test_codec_compiled.py). Policy on values:

* non-finite (NaN, inf) anything: ``ValueError`` naming the frame and signal;
* physical (scaled) values: saturated to the DBC ``[min, max]`` (what a COM layer does with a range);
* enumerations (``EcuMode``, ``ActiveModel``, ``ModelIndex``): must be in range, else ``ValueError``;
* rolling counts and alive counters: any non-negative int, reduced modulo ``2**length`` of the signal.

Decoders never raise: they return the decoded values (a NamedTuple named like the frame) or a ``RejectReason``.
Checks, in AUTOSAR order: ID, frame type, DLC, CRC, alive counter (only with a ``CounterTracker``), cantools
decode, finiteness, DBC range. A ``CounterTracker`` follows every CRC-valid frame.

All tables are built on first use from the DBC in use (``dbc.dbc_path()``); ``reset_cache()`` rebuilds them.
Measured encode + decode cost: see ``bench/bus_latency.py``.
"""

from __future__ import annotations

import os
import typing
from collections.abc import Callable, Iterable, Sequence
from typing import Annotated, Any, NamedTuple

import can

from . import compiled, dbc, e2e
from .enums import DegradedMode as DegradedMode  # the DBC's value tables: part of this module's public API
from .enums import EcuMode as EcuMode
from .enums import FaultFlag as FaultFlag
from .enums import WheelFlag as WheelFlag
from .field_layout import DbcSignal as DbcSignal  # part of this module's public API
from .field_layout import derive_layout
from .frames4w import AbsVehicleState as AbsVehicleState  # the four-wheel rig's value tuples: public API too
from .frames4w import AbsWheelSpeeds as AbsWheelSpeeds
from .frames4w import AbsWheelStatus as AbsWheelStatus
from .frames4w import AbsWheelStatusFd as AbsWheelStatusFd
from .frames4w import BrakePressureCmd as BrakePressureCmd
from .frames4w import Inertial as Inertial
from .frames4w import VehicleTruth4W as VehicleTruth4W
from .frames4w import WheelSpeedFront as WheelSpeedFront
from .frames4w import WheelSpeedRear as WheelSpeedRear
from .reject import CounterTracker as CounterTracker  # part of this module's public API
from .reject import RejectReason as RejectReason

try:  # the C codec (setup.py builds it where a C compiler is found; frame_kernel.c)
    from ._native import frame_kernel as _frame_kernel
except ImportError:  # pragma: no cover - depends on the install
    _frame_kernel = None  # type: ignore[assignment]
if os.environ.get("ABS_HIL_KERNELS") == "python":  # the generated Python functions only (A/B runs)
    _frame_kernel = None  # type: ignore[assignment]

#: Whether frames the C codec takes are encoded and decoded by it: "compiled" (frame_kernel.c) or "python".
KERNEL = "compiled" if _frame_kernel is not None else "python"


#: ``ActiveModel`` / ``ModelIndex`` value meaning "adaptive estimate" (1..4 are the fixed models of the bank).
ADAPTIVE_MODEL = 0


# ---------------------------------------------------------------------------------------------------- values
class WheelSpeed(NamedTuple):
    wheel_speed_radps: float
    vehicle_speed_mps: float
    brake_demand_nm: float
    sensor_valid: Annotated[bool, DbcSignal("SensorStatus")]
    alive_counter: int


class BrakeCmd(NamedTuple):
    brake_torque_cmd_nm: float
    abs_active: bool
    ecu_mode: EcuMode
    alive_counter: int
    #: AliveCounter of the WheelSpeed frame the command was computed from (end-to-end latency measurement)
    sensor_counter_echo: int = 0
    #: False until the ECU has used a valid WheelSpeed frame (the echo then names nothing)
    sensor_echo_valid: bool = False


class EcuStatus(NamedTuple):
    slip: float
    slip_target: float
    mu_hat: float
    active_model: int
    ecu_mode: EcuMode
    fault_flags: FaultFlag
    loop_overruns: int
    rejected_frames: int


class EcuModelDebug(NamedTuple):
    model_index: int
    v_est: float
    theta_err_est: float


class EcuTiming(NamedTuple):
    wake_lateness_max_us: int
    exec_time_max_us: int
    period_max_us: int
    cycle_count: int


class VehicleTruth(NamedTuple):
    sim_time_s: float
    stop_distance_m: float
    mu_true: float
    slip_true: float
    torque_applied_nm: float
    fallback_active: bool


class EcuSwitchEvent(NamedTuple):
    cycle_count: int
    from_model: int
    to_model: int
    switch_count: int
    delta_v: float


class EcuRxDiag(NamedTuple):
    """Rejected frames by cause (rolling counts mod 256), in RejectReason order."""

    unknown_id: int
    bad_dlc: int
    bad_crc: int
    counter_repeated: int
    counter_skipped: int
    out_of_range: int
    non_finite: int
    decode_error: int


class LockstepTick(NamedTuple):
    """Rig-only end-of-period marker of lockstep runs (see its DBC comment)."""

    period: int


Decoded = (WheelSpeed | BrakeCmd | EcuStatus | EcuModelDebug | EcuTiming | VehicleTruth | EcuSwitchEvent | EcuRxDiag
           | LockstepTick | WheelSpeedFront | WheelSpeedRear | BrakePressureCmd | Inertial | AbsWheelSpeeds
           | AbsVehicleState | AbsWheelStatus | AbsWheelStatusFd | VehicleTruth4W)

#: Encoding policy per signal (see the module docstring; ``ecu.comms.compiled`` implements them).
PHYS, BOOL, ENUM, ROLL = compiled.PHYS, compiled.BOOL, compiled.ENUM, compiled.ROLL

#: The value tuple of each frame, by frame name (from ``Decoded``: the one list of codec frames besides the DBC).
_TUPLES: dict[str, Any] = {t.__name__: t for t in typing.get_args(Decoded)}  # NamedTuple classes


def layouts() -> dict[str, tuple[Any, tuple[compiled.FieldSpec, ...]]]:
    """Frame name -> (value tuple class, its fields as ``FieldSpec(field, signal, kind, conv)``), in DBC order."""
    return {n: (c.tuple_cls, c.layout) for n, c in _codecs().items()}


_REASONS = {r.name: r for r in RejectReason}


def _new_message(arbitration_id: int, is_extended_id: bool, is_rx: bool, dlc: int, data: bytearray) -> can.Message:
    """A ``can.Message`` with the codec's fields set (what ``can.Message(...)`` does, minus its argument checks)."""
    m = _message_new(_Message)
    m.timestamp = 0.0
    m.arbitration_id = arbitration_id
    m.is_extended_id = is_extended_id
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = None
    m.is_fd = False
    m.is_rx = is_rx
    m.bitrate_switch = False
    m.error_state_indicator = False
    m.data = data
    m.dlc = dlc
    return m


_Message = can.Message
_message_new = can.Message.__new__


def _fd_message_factory(bitrate_switch: bool) -> Callable[[int, bool, bool, int, bytearray], can.Message]:
    """``_new_message`` for a CAN FD frame of the DBC: ``is_fd`` set, ``bitrate_switch`` as its ``CANFD_BRS``
    (python-can's ``dlc`` of an FD frame is its length in bytes, 12..64, as for a Classical one)."""

    def new_fd_message(arbitration_id: int, is_extended_id: bool, is_rx: bool, dlc: int,
                       data: bytearray) -> can.Message:
        m = _new_message(arbitration_id, is_extended_id, is_rx, dlc, data)
        m.is_fd = True
        m.bitrate_switch = bitrate_switch
        return m

    return new_fd_message


class FrameCodec:
    """Encoder/decoder of one DBC frame; built from the DBC by ``frame_codec(name)``.

    ``encode``/``decode`` are functions generated from the DBC (``ecu.comms.compiled``); ``source`` is their
    Python source. ``ecu.comms.reference_codec`` is the same codec through cantools (the slow path).
    """

    __slots__ = ("name", "message", "frame_id", "length", "e2e", "fields", "layout", "tuple_cls", "encode",
                 "decode", "source", "py_encode", "py_decode", "native")

    def __init__(self, name: str) -> None:
        tuple_cls, layout = derive_layout(name, _TUPLES[name])
        msg = dbc.message(name)
        signals = {s.name: s for s in msg.signals}
        self.name = name
        self.layout = layout
        self.message = msg
        self.frame_id = msg.frame_id
        self.length = msg.length
        self.e2e = e2e.config(name)
        self.tuple_cls = tuple_cls
        self.fields = tuple(f.field for f in layout)
        if e2e.CRC_SIGNAL in signals and self.e2e is None:
            raise dbc.DbcError(f"frame {name} in {dbc.dbc_path()}: signal {e2e.CRC_SIGNAL} without E2EProfile")
        fields = layout
        e2e_spec = compiled.E2ESpec(self.e2e.data_ids, 1) if self.e2e is not None else None
        try:
            factory = _fd_message_factory(dbc.bitrate_switch(name)) if msg.is_fd else _new_message
            c = compiled.compile_frame(msg, fields, tuple_cls, e2e_spec, _REASONS, factory,
                                       crc_signal=e2e.CRC_SIGNAL)
        except ValueError as exc:
            raise dbc.DbcError(f"frame {name} in {dbc.dbc_path()}: {exc}") from exc
        #: ``encode(values)``: field values (in ``fields`` order) -> a ready-to-send ``can.Message``
        self.encode: Callable[[Sequence[Any]], can.Message] = c.encode
        #: ``decode(msg, tracker=None)``: the decoded values, or why the frame is rejected. Never raises.
        self.decode: Callable[..., Any] = c.decode
        self.source = c.source
        #: the generated Python functions (the reference; what runs where the C codec does not)
        self.py_encode, self.py_decode = c.encode, c.decode
        #: "" where the C codec encodes and decodes this frame, else why not
        self.native = "not built" if _frame_kernel is None else ""
        if _frame_kernel is not None:
            tables, why = compiled.native_tables(msg, fields, e2e_spec, crc_signal=e2e.CRC_SIGNAL)
            if tables is None:
                self.native = why
            else:
                frame = _frame_kernel.Frame(
                    msg.frame_id, bool(msg.is_extended_frame), msg.length, tables,
                    tuple(e2e_spec.data_ids) if e2e_spec is not None else None, c.encode, c.decode, can.Message,
                    tuple_cls, tuple(_REASONS[r] for r in ("UNKNOWN_ID", "DECODE_ERROR", "BAD_DLC", "BAD_CRC",
                                                          "OUT_OF_RANGE")),
                    bool(msg.is_fd), dbc.bitrate_switch(name))
                self.encode, self.decode = frame.encode, frame.decode


_CODECS: dict[str, FrameCodec] | None = None
_BY_ID: dict[int, FrameCodec] = {}


def _codecs() -> dict[str, FrameCodec]:
    global _CODECS, _BY_ID
    if _CODECS is None:
        # The frames: those of the DBC with a value tuple here (``Decoded``), in DBC order. Frames of the DBC
        # without one decode as UNKNOWN_ID (tests/test_dbc_contract.py: only the ISO-TP ones); a value tuple
        # whose frame is missing from the DBC is an error.
        in_dbc = dbc.messages()
        missing = sorted(set(_TUPLES) - set(in_dbc))
        if missing:
            raise dbc.DbcError(f"{dbc.dbc_path()}: no frame {missing} (the codec has a value tuple for each)")
        codecs = {n: FrameCodec(n) for n in in_dbc if n in _TUPLES}
        _BY_ID = {c.frame_id: c for c in codecs.values()}
        _CODECS = codecs
    return _CODECS


def reset_cache() -> None:
    """Forget the loaded DBC and codec tables (after changing ``$ABS_DBC``)."""
    global _CODECS, _BY_ID
    _CODECS, _BY_ID = None, {}
    dbc.clear_cache()
    e2e.clear_cache()


def frame_codec(name: str) -> FrameCodec:
    """The codec of frame ``name``."""
    try:
        return _codecs()[name]
    except KeyError:
        raise ValueError(f"unknown frame {name!r}; frames: {', '.join(_codecs())}") from None


def frame_names() -> tuple[str, ...]:
    return tuple(_codecs())


def check_contract() -> None:
    """Raise ``DbcError`` (naming the file, the frame and what is wrong) unless the DBC in use parses, has a
    frame for every value tuple whose signals match it, and gives every frame a cycle time: what a bus node needs,
    checked before a run starts its processes."""
    _codecs()
    dbc.cycle_times_s()


# ---------------------------------------------------------------------------------------------- encoders
def encode_wheel_speed(wheel_speed_radps: float, vehicle_speed_mps: float, brake_demand_nm: float,
                       sensor_valid: bool, alive_counter: int) -> can.Message:
    """WheelSpeed frame (VEHICLE -> ECU, 1 ms). Speeds in rad/s and m/s, demand in N m."""
    c = _CODECS["WheelSpeed"] if _CODECS is not None else frame_codec("WheelSpeed")
    return c.encode((wheel_speed_radps, vehicle_speed_mps, brake_demand_nm, sensor_valid, alive_counter))


def encode_brake_cmd(brake_torque_cmd_nm: float, abs_active: bool, ecu_mode: int,
                     alive_counter: int, sensor_counter_echo: int = 0,
                     sensor_echo_valid: bool = False) -> can.Message:
    """BrakeCmd frame (ECU -> VEHICLE, 1 ms). Torque in N m; ``ecu_mode`` an ``EcuMode``.

    ``sensor_counter_echo``: AliveCounter of the WheelSpeed frame the command answers (taken modulo 16), with
    ``sensor_echo_valid`` True once there is one; the vehicle matches it to its send time (end-to-end latency).
    """
    c = _CODECS["BrakeCmd"] if _CODECS is not None else frame_codec("BrakeCmd")
    return c.encode((brake_torque_cmd_nm, abs_active, ecu_mode, alive_counter, sensor_counter_echo,
                     sensor_echo_valid))


def encode_ecu_status(slip: float, slip_target: float, mu_hat: float, active_model: int, ecu_mode: int,
                      fault_flags: int, loop_overruns: int, rejected_frames: int) -> can.Message:
    """EcuStatus frame (10 ms). Counts are rolling (taken modulo 256)."""
    c = _CODECS["EcuStatus"] if _CODECS is not None else frame_codec("EcuStatus")
    return c.encode((slip, slip_target, mu_hat, active_model, ecu_mode, fault_flags, loop_overruns,
                     rejected_frames))


def encode_ecu_model_debug(model_index: int, v_est: float, theta_err_est: float) -> can.Message:
    """EcuModelDebug frame (10 ms, one ModelIndex 0..4 per frame, rotating)."""
    c = _CODECS["EcuModelDebug"] if _CODECS is not None else frame_codec("EcuModelDebug")
    return c.encode((model_index, v_est, theta_err_est))


def encode_ecu_timing(wake_lateness_max_us: float, exec_time_max_us: float, period_max_us: float,
                      cycle_count: int) -> can.Message:
    """EcuTiming frame (10 ms). Times in us (saturate at the DBC max), cycle count rolling."""
    c = _CODECS["EcuTiming"] if _CODECS is not None else frame_codec("EcuTiming")
    return c.encode((wake_lateness_max_us, exec_time_max_us, period_max_us, cycle_count))


def encode_ecu_switch_event(cycle_count: int, from_model: int, to_model: int, switch_count: int,
                            delta_v: float) -> can.Message:
    """EcuSwitchEvent frame (on event, at most every 10 ms): the switch of ECU cycle ``cycle_count`` from model
    ``from_model`` to ``to_model`` with ``delta_v`` = V_2j - V_20. Cycle and switch counts are rolling."""
    c = _CODECS["EcuSwitchEvent"] if _CODECS is not None else frame_codec("EcuSwitchEvent")
    return c.encode((cycle_count, from_model, to_model, switch_count, delta_v))


def encode_ecu_rx_diag(*counts: int) -> can.Message:
    """EcuRxDiag frame (100 ms): rejected frames per RejectReason, in enum order (8 counts, rolling mod 256)."""
    c = _CODECS["EcuRxDiag"] if _CODECS is not None else frame_codec("EcuRxDiag")
    return c.encode(counts)


def encode_plant_truth(sim_time_s: float, stop_distance_m: float, mu_true: float, slip_true: float,
                       torque_applied_nm: float, fallback_active: bool) -> can.Message:
    """VehicleTruth frame (VEHICLE -> all, 10 ms, display grade)."""
    c = _CODECS["VehicleTruth"] if _CODECS is not None else frame_codec("VehicleTruth")
    return c.encode((sim_time_s, stop_distance_m, mu_true, slip_true, torque_applied_nm, fallback_active))


# ---------------------------------------------------------------------------------------------- decoders
def decode_wheel_speed(msg: can.Message, tracker: CounterTracker | None = None) -> WheelSpeed | RejectReason:
    c = _CODECS["WheelSpeed"] if _CODECS is not None else frame_codec("WheelSpeed")
    out: WheelSpeed | RejectReason = c.decode(msg, tracker)
    return out


def decode_brake_cmd(msg: can.Message, tracker: CounterTracker | None = None) -> BrakeCmd | RejectReason:
    c = _CODECS["BrakeCmd"] if _CODECS is not None else frame_codec("BrakeCmd")
    out: BrakeCmd | RejectReason = c.decode(msg, tracker)
    return out


def decode_ecu_status(msg: can.Message) -> EcuStatus | RejectReason:
    c = _CODECS["EcuStatus"] if _CODECS is not None else frame_codec("EcuStatus")
    out: EcuStatus | RejectReason = c.decode(msg)
    return out


def decode_ecu_model_debug(msg: can.Message) -> EcuModelDebug | RejectReason:
    c = _CODECS["EcuModelDebug"] if _CODECS is not None else frame_codec("EcuModelDebug")
    out: EcuModelDebug | RejectReason = c.decode(msg)
    return out


def decode_ecu_timing(msg: can.Message) -> EcuTiming | RejectReason:
    c = _CODECS["EcuTiming"] if _CODECS is not None else frame_codec("EcuTiming")
    out: EcuTiming | RejectReason = c.decode(msg)
    return out


def decode_ecu_switch_event(msg: can.Message) -> EcuSwitchEvent | RejectReason:
    c = _CODECS["EcuSwitchEvent"] if _CODECS is not None else frame_codec("EcuSwitchEvent")
    out: EcuSwitchEvent | RejectReason = c.decode(msg)
    return out


def decode_ecu_rx_diag(msg: can.Message) -> EcuRxDiag | RejectReason:
    c = _CODECS["EcuRxDiag"] if _CODECS is not None else frame_codec("EcuRxDiag")
    out: EcuRxDiag | RejectReason = c.decode(msg)
    return out


def encode_lockstep_tick(period: int) -> can.Message:
    """LockstepTick frame (VEHICLE -> ECU, lockstep runs only): the end of vehicle period ``period``."""
    c = _CODECS["LockstepTick"] if _CODECS is not None else frame_codec("LockstepTick")
    return c.encode((period,))


def decode_plant_truth(msg: can.Message) -> VehicleTruth | RejectReason:
    c = _CODECS["VehicleTruth"] if _CODECS is not None else frame_codec("VehicleTruth")
    out: VehicleTruth | RejectReason = c.decode(msg)
    return out


def decode_lockstep_tick(msg: can.Message) -> LockstepTick | RejectReason:
    c = _CODECS["LockstepTick"] if _CODECS is not None else frame_codec("LockstepTick")
    out: LockstepTick | RejectReason = c.decode(msg)
    return out


def decode(msg: can.Message, trackers: dict[str, CounterTracker] | None = None) -> Decoded | RejectReason:
    """Decode any contract frame, dispatching on its ID. ``trackers``: frame name -> CounterTracker."""
    if _CODECS is None:
        _codecs()
    try:
        c = _BY_ID.get(msg.arbitration_id)
    except (AttributeError, TypeError):  # not a can.Message (no arbitration_id) or an unhashable id: malformed
        return RejectReason.DECODE_ERROR
    if c is None:
        return RejectReason.UNKNOWN_ID
    out: Decoded | RejectReason = c.decode(msg, trackers.get(c.name) if trackers else None)
    return out


class Receiver:
    """Decode state of one receiving process: a CounterTracker per E2E frame and reject statistics.

    ``frames`` limits what is accepted (others -> UNKNOWN_ID), e.g. ``Receiver(["WheelSpeed"])`` in the ECU.
    """

    def __init__(self, frames: Iterable[str] | None = None, max_delta: int | None = None) -> None:
        codecs = _codecs()
        names = tuple(frames) if frames is not None else tuple(codecs)
        for n in names:
            frame_codec(n)
        self._by_id = {codecs[n].frame_id: codecs[n] for n in names}
        self.trackers: dict[str, CounterTracker] = {
            n: CounterTracker.for_frame(n, max_delta) for n in names if codecs[n].e2e is not None
        }
        # keyed by int | None: decode() looks up a frame whose ID it could read (None only with no codec)
        self._tracker_by_id: dict[int | None, CounterTracker | None] = {
            codecs[n].frame_id: self.trackers.get(n) for n in names}
        self.accepted = 0
        self.rejected = 0
        #: reject count per reason, indexed by ``RejectReason`` value (index 0 unused)
        self.reject_counts = [0] * (max(RejectReason) + 1)

    def decode(self, msg: can.Message) -> Decoded | RejectReason:
        try:
            fid = msg.arbitration_id
            c = self._by_id.get(fid)
        except (AttributeError, TypeError):  # not a can.Message (no arbitration_id) or an unhashable id: malformed
            c, fid = None, None
        result = c.decode(msg, self._tracker_by_id[fid]) if c is not None else (
            RejectReason.UNKNOWN_ID if fid is not None else RejectReason.DECODE_ERROR)
        if type(result) is RejectReason:
            self.rejected += 1
            self.reject_counts[result] += 1
        else:
            self.accepted += 1
        return result

    def reset_counters(self) -> None:
        """Resynchronise every alive-counter check (e.g. after a reception timeout)."""
        for t in self.trackers.values():
            t.reset()


def main(argv: list[str] | None = None) -> int:
    """``python -m ecu.comms.codec [FRAME ...]``: the generated encode/decode source of each frame (default all)."""
    import sys

    names = (argv if argv is not None else sys.argv[1:]) or list(frame_names())
    for n in names:
        print(f"# ---- {n}")
        print(frame_codec(n).source)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
