"""The ECU cycle split at its command, shared by both applications (``ecu.app``, ``ecu.app4w``).

``run_cycle(send)`` sends the command as soon as it is computed (``command``), then does the cycle's bookkeeping
(``after_command``: trace, timing window, status frames, diagnostics) and sends its frames: the command so leaves
at a fixed point of the cycle, its offset from the cycle's release the controller's time alone. ``cycle()``
collects the same frames in a list, command first.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import can


def cycles_to_next_due(schedule: tuple[tuple[int, int], ...]) -> tuple[int, ...] | None:
    """For each k mod the schedule's common period: cycles after k until the next cycle with a frame due (0: the
    next cycle), ``min((at - k - 1) % every)`` over the ``(every, offset)`` pairs, which depends on k only through
    k mod every; None if the common period is too long to tabulate."""
    span = math.lcm(*(every for every, _ in schedule))
    if span > 100_000:
        return None
    return tuple(min((at - k - 1) % every for every, at in schedule) for k in range(span))


class CommandFirstCycle:
    """Base of an ECU application: ``cycle`` / ``run_cycle`` over its ``command`` and ``after_command``."""

    _rest: list[can.Message]  # run_cycle's frames after the command (preallocated by the application, reused)

    def command(self) -> can.Message:
        raise NotImplementedError

    def after_command(self, out: list[can.Message], lateness_ns: int = 0, exec_ns: int = 0,
                      period_ns: int = 0) -> None:
        raise NotImplementedError

    def cycle(self, lateness_ns: int = 0, exec_ns: int = 0, period_ns: int = 0) -> list[can.Message]:
        """One ECU cycle: the frames to send, the command first (``run_cycle`` collecting what it sends)."""
        out: list[can.Message] = []
        self.run_cycle(out.append, lateness_ns, exec_ns, period_ns)
        return out

    def run_cycle(self, send: Callable[[can.Message], object], lateness_ns: int = 0, exec_ns: int = 0,
                  period_ns: int = 0) -> None:
        """One ECU cycle on a bus: ``send`` the command, then the cycle's other frames (module docstring).
        Timing figures are the previous cycle's (the runtime knows them after the fact)."""
        send(self.command())
        rest = self._rest
        rest.clear()
        self.after_command(rest, lateness_ns, exec_ns, period_ns)
        for msg in rest:
            send(msg)
