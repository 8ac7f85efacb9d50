"""The ECU cycle sends its brake command before it does its bookkeeping (trace, status frames, diagnostics).

``run_cycle(send)`` is what the runtimes call: the command must reach ``send`` while the cycle's trace row, its
status frames and its diagnostics are still to come, and ``cycle()`` (the same cycle, collected) must return
the same frames in the same order.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ecu import runtime
from ecu.app import EcuApplication, overrides_cycle_only
from ecu.app4w import FourWheelEcuApplication
from ecu.comms import codec, dbc
from ecu.config import ControllerConfig
from ecu.config4w import FourChannelConfig
from plant_hil.faults import mutate
from plant_hil.runs.inprocess import LockstepBus

_CYCLES = 40  # > the 10 ms status cycle and the 10 ms four-wheel broadcasts


class _Spy:
    """A ``send`` that notes, for each frame, its ID and the application's bookkeeping state at that moment."""

    def __init__(self, app) -> None:
        self.app = app
        self.seen: list[tuple[int, int, int]] = []  # (frame id, cycles counted, trace rows)

    def __call__(self, msg) -> None:
        self.seen.append((msg.arbitration_id, self.app.cycle_count, self.app.trace.n))


def _wheel_frame(counter: int, wheel_radps: float) -> object:
    return codec.encode_wheel_speed(wheel_radps, 20.0, 400.0, True, counter)


def _quarter_car(tmp_path: Path) -> EcuApplication:
    return EcuApplication(ControllerConfig(), "acm", trace_capacity=_CYCLES + 4,
                          trace_stream=tmp_path / "trace.bin")


def test_single_wheel_command_before_bookkeeping(tmp_path):
    app = _quarter_car(tmp_path)
    cmd_id = dbc.frame_id("BrakeCmd")
    spy = _Spy(app)
    status_seen = 0
    for k in range(_CYCLES):
        app.on_frame(_wheel_frame(k % 16, 20.0 / 0.3 * 0.97))
        spy.seen.clear()
        rows = app.trace.n
        app.run_cycle(spy)
        first_id, cycles_at_cmd, rows_at_cmd = spy.seen[0]
        assert first_id == cmd_id
        # the command left before the cycle was recorded or counted
        assert (cycles_at_cmd, rows_at_cmd) == (k, rows)
        assert (app.cycle_count, app.trace.n) == (k + 1, rows + 1)
        assert all(fid != cmd_id for fid, _, _ in spy.seen[1:])
        status_seen += sum(fid == dbc.frame_id("EcuStatus") for fid, _, _ in spy.seen[1:])
    assert status_seen >= _CYCLES // 10  # the status frames were sent, after their command
    app.trace.close()


def test_single_wheel_two_samples_in_one_cycle_trace_both(tmp_path):
    """A cycle with two samples (a stall queued them) records a row for each, the newest after the send."""
    app = _quarter_car(tmp_path)
    for k in range(3):
        app.on_frame(_wheel_frame(k, 65.0))
        app.cycle()
    app.on_frame(_wheel_frame(3, 64.9))
    app.on_frame(_wheel_frame(4, 64.8))
    spy = _Spy(app)
    app.run_cycle(spy)
    assert spy.seen[0][2] == 4  # the older sample's row was in before the command
    assert app.trace.n == 5
    app.trace.close()


def test_cycle_and_run_cycle_send_the_same_frames(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, b = _quarter_car(tmp_path / "a"), _quarter_car(tmp_path / "b")
    for k in range(_CYCLES):
        for app in (a, b):
            app.on_frame(_wheel_frame(k % 16, 66.0 - 0.2 * k))
        sent: list = []
        b.run_cycle(sent.append)
        assert [(m.arbitration_id, bytes(m.data)) for m in a.cycle()] == [
            (m.arbitration_id, bytes(m.data)) for m in sent]


@pytest.fixture
def four_wheel():
    cfg = ControllerConfig()
    return FourWheelEcuApplication(cfg, "acm", four=FourChannelConfig(period_s=cfg.period_s),
                                   trace_capacity=_CYCLES + 4)


def test_four_wheel_command_before_bookkeeping(four_wheel):
    app = four_wheel
    cmd_id = dbc.frame_id("BrakePressureCmd")
    front, rear = codec.frame_codec("WheelSpeedFront"), codec.frame_codec("WheelSpeedRear")
    spy = _Spy(app)
    broadcasts = 0
    for k in range(_CYCLES):
        app.on_frame(front.encode((60.0, 60.0, 10.0, True, True, True, k % 16)))
        app.on_frame(rear.encode((60.0, 60.0, True, True, k, k % 16)))
        spy.seen.clear()
        app.run_cycle(spy)
        assert spy.seen[0] == (cmd_id, k, k)  # sent before the trace row and the count
        assert (app.cycle_count, app.trace.n) == (k + 1, k + 1)
        broadcasts += len(spy.seen) - 1
        assert all(fid != cmd_id for fid, _, _ in spy.seen[1:])
    assert broadcasts >= 3 * _CYCLES // 10  # AbsVehicleState, AbsWheelSpeeds, AbsWheelStatus each 10 ms


class _ListApiBuild(EcuApplication):
    """A build written against the list API: overrides cycle() alone (its command's alive counter frozen at 0)."""

    def cycle(self, *a, **kw):
        out = super().cycle(*a, **kw)
        out[0] = mutate.counter_set("BrakeCmd", out[0], 0)
        return out


class _ListApiBuild4W(FourWheelEcuApplication):
    def cycle(self, *a, **kw):
        return []


def test_which_builds_keep_the_list_api():
    assert not overrides_cycle_only(EcuApplication) and not overrides_cycle_only(FourWheelEcuApplication)
    assert overrides_cycle_only(_ListApiBuild) and overrides_cycle_only(_ListApiBuild4W)

    class CommandBuild(EcuApplication):
        def command(self):
            return super().command()

    class SendBuild(_ListApiBuild):  # run_cycle overridden below the cycle() override: its run_cycle is called
        def run_cycle(self, send, *a, **kw):
            super().run_cycle(send, *a, **kw)

    assert not overrides_cycle_only(CommandBuild) and not overrides_cycle_only(SendBuild)


def test_a_cycle_override_still_takes_effect_in_the_loops_and_on_the_link():
    """The runtime's loops and the in-process link send what such a build's cycle() returns."""
    app = _ListApiBuild(ControllerConfig(), "acm")
    sent: list = []
    run = runtime._run_cycle(app)
    for k in range(1, 6):
        app.on_frame(_wheel_frame(k, 65.0))
        run(sent.append, 0, 0, 0)
    cmds = [codec.decode_brake_cmd(m) for m in sent if m.arbitration_id == dbc.frame_id("BrakeCmd")]
    assert len(cmds) == 5 and {c.alive_counter for c in cmds} == {0}
    app = _ListApiBuild(ControllerConfig(), "acm")
    bus = LockstepBus(app, dbc.can_filters("WheelSpeed", "LockstepTick"), dbc.can_filters("BrakeCmd"))
    try:
        got = []
        for k in range(1, 6):
            bus.send(_wheel_frame(k, 65.0))
            bus.send(codec.encode_lockstep_tick(k))
            got.append(bus.recv(0.0))
    finally:
        bus.shutdown()
    assert all(m is not None and codec.decode_brake_cmd(m).alive_counter == 0 for m in got)


def test_each_status_frame_is_sent_in_exactly_its_scheduled_cycles():
    """The cycle calls the status-frame builder only in cycles with a frame due (it keeps the next such cycle):
    each periodic frame still goes out in exactly the cycles k with k % every == offset, none elsewhere, also
    after the status frames were off for a while."""
    from ecu.app import periodic_schedule

    app = EcuApplication(ControllerConfig(), "acm", trace_capacity=0)
    sched = periodic_schedule(app.config.period_s)
    ids = {dbc.frame_id(name): name for name in sched}
    sent: dict[str, list[int]] = {name: [] for name in sched}
    cycles = 450
    for k in range(cycles):
        app.status_frames = not 120 <= k < 163  # off for a stretch that ends between two due cycles
        app.on_frame(_wheel_frame(k & 0x0F, 60.0))
        for msg in app.cycle():
            if msg.arbitration_id in ids:
                sent[ids[msg.arbitration_id]].append(k)
    for name, (every, at) in sched.items():
        want = [k for k in range(at, cycles, every) if not 120 <= k < 163]
        assert sent[name] == want, name
    assert len(sent["EcuRxDiag"]) >= 4
