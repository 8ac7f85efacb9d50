"""The real-time rig judges its monitors on a complete record: a BrakeCmd is judged at its stamp less the lateness
of the sensor frame it answers, so the answer to the window's last sensor frame can be stamped after the window's
end. The record is read that far before the monitors are judged (frames judged after the end left out); else the
last interval would be judged open, a timeout the ECU did not cause. A synthetic tap record, no processes."""

from __future__ import annotations

import copy

from ecu.comms import codec
from plant_hil.testing.rig import Rig, RigConfig

PERIOD_S = 0.001


def _record(late_last_s: float, n: int = 520) -> list[tuple]:
    """(stamp, read, id, flags, dlc, data) as the tap delivers them: WheelSpeed k at k ms (the one of period 499
    ``late_last_s`` late), each answered 0.2 ms later by a BrakeCmd echoing its counter."""
    out = []
    for k in range(n):
        ws = codec.encode_wheel_speed(80.0, 25.0, 1000.0, True, k & 0x0F)
        t = k * PERIOD_S + (late_last_s if k == 499 else 0.0)
        cmd = codec.encode_brake_cmd(500.0, True, codec.EcuMode.ACTIVE, k & 0x0F, k & 0x0F, True)
        out.append((t, t + 5e-5, ws.arbitration_id, 0, ws.dlc, bytes(ws.data)))
        out.append((t + 2e-4, t + 2.5e-4, cmd.arbitration_id, 0, cmd.dlc, bytes(cmd.data)))
    return sorted(out)


def _rig(tmp_path) -> Rig:
    rig = Rig(RigConfig("paper", mode="realtime"), workdir=tmp_path)
    rig._load()  # the scenario and its period, no process started
    assert rig.period_s == PERIOD_S
    rig._t0_wall = 0.0
    rig._rt_pending.extend(_record(late_last_s=0.0009))
    return rig


def test_the_last_answer_of_the_window_stamped_after_its_end_is_judged_in_it(tmp_path):
    rig = _rig(tmp_path)
    m = rig.monitor_cycle_time("BrakeCmd", tolerance=0.1)
    with rig._cv:
        rig._rt_consume(0.5)  # the record up to the window's end by stamp, as the cursor reads it
    rig._cursor = 0.5
    by_stamp = copy.deepcopy(m)
    by_stamp.finish(0.5)
    # judged on the stamps alone, the answer to period 499 (stamped 0.5001 s) is missing: a timeout at the end
    assert [v.what.split(":")[0] for v in by_stamp.violations] == ["timeout"]
    rig._settle_monitors_rt(0.5)
    rig._monitor_until = float("inf")
    m.finish(0.5)
    assert m.violations == [] and m.frames_seen == 500  # periods 0..499 answered, none judged after the end
