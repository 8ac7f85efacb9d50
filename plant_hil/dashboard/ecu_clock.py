"""The dashboard's ECU time of every frame, from BrakeCmd alive counters and EcuTiming cycle counts.

How frames are placed on the ECU's cycles: see ``plant_hil.dashboard.bus_listener``'s docstring.
"""

from __future__ import annotations

import math


def _unwrap(delta_mod: int, modulus: int, expected: float) -> int:
    """Steps between two counter readings: ``delta_mod`` (counter difference modulo ``modulus``) plus the whole
    wraps that ``expected`` (steps estimated from receive time) says were missed."""
    return delta_mod + modulus * max(0, round((expected - delta_mod) / modulus))


class EcuClock:
    """ECU time of every frame, from BrakeCmd alive counters and EcuTiming cycle counts (module docstring).

    Lockstep runs (EcuTiming.PeriodMax_us = 0: the ECU has no wall clock) use the cycle count as is. In real-time
    runs the ECU skips deadlines after an overrun, and its cycle count (executed cycles) falls behind its clock;
    the skipped cycles are found from the frames' timestamps (sent time on the remote bus): the offset
    ``timestamp - cycle x period`` grows by a period per skipped cycle, while latency spikes raise it only for a
    moment. So the ECU time is ``(cycle + skipped) x period`` with ``skipped`` the rise of the smallest offset
    over the last ``SKIP_WINDOW`` EcuTiming frames above the smallest offset ever seen (never decreasing).
    """

    #: EcuTiming frames (10 ms each) over which the smallest timestamp offset is taken (real time).
    SKIP_WINDOW = 5

    def __init__(self, period_s: float, cycle_modulus: int, counter_modulus: int = 16) -> None:
        self.period_s = period_s
        self.cycle_modulus = cycle_modulus
        self.counter_modulus = counter_modulus
        self.cycle: int | None = None  # unwrapped ECU cycle of the latest BrakeCmd / EcuTiming
        self.skipped = 0  # real time: deadlines the ECU skipped so far (estimated)
        self.realtime: bool | None = None  # from EcuTiming.PeriodMax_us (0 in lockstep)
        self._counter: int | None = None  # alive counter of the latest BrakeCmd
        self._rx: float = 0.0  # receive time of the latest ECU cycle's first frame
        self._timing_cc: int | None = None  # last EcuTiming cycle count (13 bits) and its unwrapped cycle
        self._timing_cycle = 0
        self._timing_rx = 0.0
        self._offsets: list[float] = []  # real time: timestamp - cycle x period of the last EcuTiming frames
        self._offset_min = math.inf
        self.fallback = False  # receive time since the first frame (no EcuTiming seen)
        self.reanchored = 0  # EcuTiming disagreed with the BrakeCmd counters (lost frames)

    @property
    def synced(self) -> bool:
        return self.cycle is not None

    def t(self, rx_s: float) -> float:
        """ECU time [s] of an ECU frame received at ``rx_s``: its cycle's (receive time in fallback)."""
        if self.fallback:
            return self.at(rx_s)
        return (self.cycle + self.skipped) * self.period_s  # type: ignore[operator]

    def t_of_cycle_count(self, cycle_count: int, rx_s: float) -> float:
        """ECU time [s] of the recent cycle (at or before the current one) whose 13-bit count is ``cycle_count``
        (EcuSwitchEvent dates its switch so)."""
        if self.fallback:
            return self.at(rx_s)
        cycle = self.cycle - (self.cycle - int(cycle_count)) % self.cycle_modulus  # type: ignore[operator]
        return (cycle + self.skipped) * self.period_s

    def preset(self, cycle: int, counter: int | None, rx_s: float) -> None:
        """Start at ``cycle`` (replaying frames received before the first EcuTiming)."""
        self.cycle, self._counter, self._rx, self.fallback = cycle, counter, rx_s, False

    def on_brake_cmd(self, counter: int, rx_s: float) -> float:
        """ECU time [s] of a BrakeCmd (the first frame of each ECU cycle); requires ``synced``."""
        if self.fallback:
            return self.at(rx_s)
        if self._counter is None:
            step = 1
        else:
            # No receive-time wrap guess here: the counter counts executed cycles, and neither a lockstep ECU
            # (wall time unrelated) nor a real-time one (stalls skip deadlines, not counts) keeps them in step
            # with the clock. 16 lost commands in a row would misplace at most the 10 cycles to the next
            # EcuTiming, which re-anchors.
            step = (counter - self._counter) % self.counter_modulus or self.counter_modulus
        self.cycle += step  # type: ignore[operator]
        self._counter, self._rx = counter, rx_s
        return self.t(rx_s)

    def on_timing(self, cycle_count: int, period_max_us: float, rx_s: float) -> float:
        """ECU time [s] of an EcuTiming frame; it anchors the current cycle (same cycle as the BrakeCmd before)."""
        cc = int(cycle_count)
        if self._timing_cc is None or self.fallback:
            # The first count is taken as is: a listener started after the first wrap (8.192 s) sees the ECU's
            # cycle modulo 8192; the braking-start origin (VehicleTruth) makes the axis right anyway.
            cycle = cc
        else:
            expected = (rx_s - self._timing_rx) / self.period_s
            cycle = self._timing_cycle + _unwrap((cc - self._timing_cc) % self.cycle_modulus, self.cycle_modulus,
                                                 expected)
        self._timing_cc, self._timing_cycle, self._timing_rx = cc, cycle, rx_s
        if self.fallback or self.cycle is None:
            self._counter = None  # no BrakeCmd counter to step from yet
            self._rx = rx_s
        elif self.cycle != cycle:
            self.reanchored += 1
            self._rx = rx_s
        # else: same cycle as the BrakeCmd before it; its receive time stays the cycle's reference (the first
        # frame of the cycle, so plant frames are placed from the cycle's start).
        self.cycle, self.fallback = cycle, False
        if period_max_us > 0:
            self.realtime = True
            off = self._rx - cycle * self.period_s
            self._offset_min = min(self._offset_min, off)
            self._offsets.append(off)
            del self._offsets[:-self.SKIP_WINDOW]
            if len(self._offsets) == self.SKIP_WINDOW:
                rise = round((min(self._offsets) - self._offset_min) / self.period_s)
                self.skipped = max(self.skipped, rise)
        elif self.realtime is None:
            self.realtime = False
        return self.t(rx_s)

    def at(self, rx_s: float) -> float:
        """ECU time [s] of a plant frame received at ``rx_s``: after the latest ECU cycle, by receive time.

        In lockstep the wall clock says nothing about ECU time, so the offset is capped below one period: a
        plant frame lies between the ECU cycle before it and the next.
        """
        if self.fallback:
            return round(self._fb_t0 + (rx_s - self._fb_rx0), 6)
        dt = rx_s - self._rx
        if not self.realtime:
            dt = min(max(dt, -0.999 * self.period_s), 0.999 * self.period_s)
        # Rounded to 1 us: epoch-based float timestamps resolve ~0.24 us, receive jitter is far larger anyway.
        return round((self.cycle + self.skipped) * self.period_s + dt, 6)  # type: ignore[operator]

    def fall_back(self, first_rx_s: float) -> None:
        """No EcuTiming: use receive time since the first frame (replaced as soon as EcuTiming shows up)."""
        self.fallback = True
        self._fb_t0, self._fb_rx0 = 0.0, first_rx_s
        if self.cycle is None:
            self.cycle = 0
