"""The real-time rig's verdicts (a base of :class:`plant_hil.testing.rt_rig.RealTimeSide`): a check is judged once
every measurement of the rig's own timing up to the end of its window is in (the CPUs' stall probes, the plant's
late periods, the ECU's EcuTiming reports), and is inconclusive where that timing cannot support it
(``plant_hil.testing.rt_timing``: the rule)."""

from __future__ import annotations

import time

import can

from plant_hil.testing import rt_link
from plant_hil.testing.rt_timing import Inconclusive
from plant_hil.testing.watch import GAP_CYCLES, cyclic_period_s

#: the record is complete up to t once the tap has read past t + this (frames from several senders interleave)
HORIZON_S = 0.002
#: wall time the plant has to acknowledge a request (it applies it within one period)
ACK_TIMEOUT_S = 2.0


class RealTimeVerdicts:
    """Verdicts on the real-time record (see the module docstring); the state is the real-time rig's."""

    def _window_tolerance_s(self, cond) -> float:
        cycles = [p for f in (cond.frames if cond is not None else ()) if (p := cyclic_period_s(f)) is not None]
        return (GAP_CYCLES - 1.0) * (min(cycles) if cycles else self.period_s)

    def _judge_rt(self, req, what: str) -> None:
        """Inconclusive if the rig stalled beyond the check's tolerance in the part of the window it judged."""
        if self.mode != "realtime" or self._fatal is not None:
            return
        end = req.hit.time_s if req.hit is not None else min(req.end_s, self._cursor)
        tol = self._window_tolerance_s(req.cond)
        self._await_plant_timing(end, tol)
        why = self.timing.verdict(req.start_s, end, tol, what)
        if why:
            raise Inconclusive(why)

    def _await_plant_timing(self, end_s: float, tolerance_s: float) -> None:
        """Wait until the plant has reported its timing up to ``end_s``: a plant that is stalled right now can
        only report its stall once it runs again, and a verdict given before would blame the ECU for it.  A plant
        that stays silent is measured here as a stall of its own (up to the wall time waited)."""
        self._await_probes(end_s)
        if self._control_sock is None:
            return
        margin_s = rt_link.PROGRESS_PERIODS * self.period_s + tolerance_s
        deadline = time.monotonic() + ACK_TIMEOUT_S
        with self._cv:
            while self._plant_at_s < end_s and self._rt_end_s is None and not self._closing:
                self._poll_procs()
                if self._fatal is not None:
                    return
                if time.monotonic() > deadline:
                    self.timing.plant_late(self._plant_name, self._plant_at_s + margin_s,
                                           ACK_TIMEOUT_S + max(0.0, end_s - self._plant_at_s))
                    return
                self._cv.wait(0.005)
        self._await_ecu_timing(end_s)

    def _await_probes(self, end_s: float) -> None:
        """Wait until every CPU's stall probe has measured up to ``end_s`` (a CPU gone right now is reported when
        it comes back); a probe still behind after ACK_TIMEOUT_S counts as its CPU gone up to now."""
        deadline = time.monotonic() + ACK_TIMEOUT_S
        with self._cv:
            while (behind := self.probes.behind(end_s)) and self._t0_wall is not None:
                if time.monotonic() > deadline:
                    for cpu in behind:
                        self.probes.gone(cpu, time.time() - self._t0_wall)
                    return
                self._cv.wait(0.005)

    def _await_ecu_timing(self, end_s: float) -> None:
        """Take in the ECU's EcuTiming reports up to its first one at or after ``end_s`` (ahead of the cursor: the
        ECU reports a window when it ends, so its stalls inside a check's window come after it), waiting at most
        two of its cycles of rig time for it; an ECU that sends none has no report to wait for."""
        cycle_s = cyclic_period_s("EcuTiming") or 0.01
        if "EcuTiming" in self.il.frames or self._timing_prev_s is None:
            return  # the test sends that frame (its frames cannot be told from the ECU's), or the ECU sends none
        deadline = time.monotonic() + 2 * cycle_s + HORIZON_S + ACK_TIMEOUT_S / 10
        t0 = self._t0_wall
        with self._cv:
            while self._timing_prev_s < end_s:
                for stamp, _read, fid, _flags, dlc, data in list(self._rt_pending):
                    t = stamp - t0
                    if fid == self._timing_id and t > self._timing_prev_s:
                        self._ecu_window(t, can.Message(arbitration_id=fid, dlc=dlc, data=data[:dlc]))
                        if t >= end_s:
                            return
                if time.monotonic() > deadline or self._fatal is not None:
                    return
                self._cv.wait(0.005)
                self._poll_procs()

    def _judge_monitors_rt(self, failing: list) -> str:
        """The inconclusive reason if every violation of every failing monitor follows a stall of the rig."""
        if self.mode != "realtime" or not failing or self._fatal is not None:
            return ""
        self._await_plant_timing(self._cursor, 0.0)
        reasons = []
        for m in failing:
            cycle = getattr(m, "period_s", None) or cyclic_period_s(m.frame) or self.period_s
            tol = (m.max_s - m.period_s) if hasattr(m, "max_s") else (GAP_CYCLES - 1.0) * cycle
            for v in m.violations:
                if "no frame seen" in v.what or (hasattr(m, "by_reason") and not v.what.startswith("NO_DATA")):
                    return ""
                stall = self.timing.explains(v.time_s, cycle, tol)
                if stall is None:
                    return ""
                reasons.append((m, v, stall, tol))
        m, v, stall, tol = reasons[0]
        return (f"inconclusive: {stall}, beyond the {tol * 1e3:g} ms the {m.frame} monitor tolerates; all "
                f"{len(reasons)} violation(s) follow stalls of the rig (first at {v.time_s:.3f} s: {v.what}) "
                f"(wall time, real time)")

    def clock_check(self) -> str:
        """'' if the clocks agree: no frame stamped ahead of the tap's reading of it (a sender's clock ahead of
        the rig's) and the plant's rig time 0 on the same clock as the frames."""
        if self.mode != "realtime":
            return ""
        if self._clock_skew_s > 0.001:
            return (f"clocks disagree: a frame was stamped {self._clock_skew_s * 1e3:.1f} ms after the tap read it "
                    f"(its sender's clock is ahead of the rig's)")
        if self._t0_wall is not None and abs(self._t0_wall - time.time()) > 3600:
            return "clocks disagree: the plant's rig time 0 is more than an hour from the rig's clock"
        return ""
