"""`python -m plant_hil.nodes.bus_recorder`: records every frame on the bus with python-can's own writers.

Writes the run's bus log in each format of --formats at once (default Vector ASC ``bus.asc`` and candump
``bus.log``; also ``bus.blf`` and ASAM MDF4 ``bus.mf4``, ``plant_hil.nodes.mf4_bus_log``). The text logs are
line-based, so a log cut short by a crash is readable up to its last line; BLF and MF4 are complete once the
recorder has stopped normally (SIGKILL leaves an unreadable or empty file). Stops on SIGTERM/SIGINT or
--duration-s, and then keeps reading until the bus has been quiet for --quiet-s (at most --drain-max-s): frames
still on their way (in the bus server's queue for this client, in a socket, in the unixdgram reader's queue)
when the stop came were sent before it and belong in the log. The runner stops the recorder after the vehicle
and the ECU, so the bus goes quiet at once; a node that keeps sending ends the drain at --drain-max-s, with a
warning.

How it reads a unixdgram bus: where senders drop frames for a full receive queue (a real-time run), a reader
thread empties the bus's small kernel queue (``/proc/sys/net/unix/max_dgram_qlen``, 10 here) into a large one,
so that the writers (~5 us a frame) may fall behind for a while without a loss. Where senders wait for room
(``tx_block_s``, a lockstep run's bus) nothing can be lost, and the recorder reads the socket itself: the
thread's hand-off cost ~20 us a frame, more than the writers, and made the recorder the lockstep run's slowest
participant (the pair waited for it). A datagram is in the receiver's queue when its send returns, so the drain
after the stop needs a short quiet window there (--quiet-s defaults to 0.05 s; 0.5 s elsewhere).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path

# isort: off
from ecu import lean_can  # noqa: F401 - first: python-can without asammdf unless bus.mf4 is written (its doc)
# isort: on
import can

from ecu.comms.bus import listener_spec, open_bus, resolve_bus_spec, senders_wait, shutdown_quietly
from ecu.comms.can_fd import listener_open_kwargs
from ecu.comms.socket_buffer import enlarge_receive_buffer
from ecu.errors import AbsHilError
from ecu.log import configure_cli_logging
from ecu.process_guard import StopFlag, die_with_parent
from plant_hil.runs.options import BUS_LOG_FORMATS, DEFAULT_BUS_LOG_FORMATS, parse_formats

logger = logging.getLogger(__name__)

#: Exit code when the log cannot be written (full disk, folder removed): apart from 3, the bus lost.
EXIT_WRITE_FAILED = 4


class LogWriteFailed(AbsHilError, RuntimeError):
    """A write to the bus log failed (``args[0]``: the OSError); internal to this module's loop."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="abs-bus-recorder")
    p.add_argument("--bus", default=None)
    p.add_argument("--out", type=Path, required=True, help="folder for the bus log (bus.asc, bus.log, ...)")
    p.add_argument("--formats", default=",".join(DEFAULT_BUS_LOG_FORMATS),
                   help=f"comma-separated, of {', '.join(BUS_LOG_FORMATS)} (default "
                        f"{','.join(DEFAULT_BUS_LOG_FORMATS)}): bus.<format> each")
    p.add_argument("--duration-s", type=float, default=600.0)
    p.add_argument("--ready-file", type=Path, default=None)
    p.add_argument("--quiet-s", type=float, default=None,
                   help="after a stop: the drain ends once no frame came for this long (default 0.5 s; 0.05 s on "
                        "a unixdgram bus whose senders wait for room)")
    p.add_argument("--drain-max-s", type=float, default=10.0,
                   help="after a stop: the drain ends after this long whatever comes (default 10 s)")
    args = p.parse_args(argv)
    try:
        formats = parse_formats(args.formats, BUS_LOG_FORMATS, "--formats")
    except ValueError as exc:
        p.error(str(exc))
    configure_cli_logging()
    die_with_parent()
    stop = StopFlag()
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        spec = resolve_bus_spec(args.bus)
        direct = senders_wait(spec)  # see the module doc: a reader thread only where senders drop
        queued = spec.interface == "unixdgram" and not direct
        bus = open_bus(listener_spec(f"{spec.interface}:{spec.channel}") if queued else args.bus,
                       **listener_open_kwargs(spec.interface))  # SocketCAN: FD frames recorded too
        quiet_s = args.quiet_s if args.quiet_s is not None else (0.05 if direct else 0.5)
        # SocketCAN: no back-pressure, so a recorder that falls behind (the lockstep pair gets the CPU first)
        # needs a socket buffer that holds the backlog until it catches up, or the drain after the stop.
        enlarge_receive_buffer(bus)
    except Exception as exc:  # noqa: BLE001 - process boundary: any driver error opening the bus is exit 3 with its message
        logger.error(f"abs-bus-recorder: error: cannot open bus: {exc}")
        return 3
    writers = [open_writer(args.out / f"bus.{fmt}", fmt) for fmt in formats]
    log_names = f"{args.out}/" + ", ".join(f"bus.{fmt}" for fmt in formats)
    if args.ready_file:
        args.ready_file.write_text(str(time.time()))
    end = time.monotonic() + args.duration_s
    cpu0_s = time.process_time()  # the recording's CPU time (its writers' cost), start-up excluded
    n = 0
    drained = 0
    code = 0

    def write(msg: can.Message) -> None:
        try:
            for w in writers:
                w.on_message_received(msg)
        except OSError as exc:  # a full disk or a vanished folder: not a bus loss
            raise LogWriteFailed(exc) from exc

    try:
        while not stop() and time.monotonic() < end:
            msg = bus.recv(0.02)  # a stop (SIGTERM) is seen within 20 ms: the recv resumes after the signal
            if msg is None:
                continue
            write(msg)
            n += 1
            if n % 1000 == 0:
                try:
                    for w in writers:
                        w.file.flush()
                except OSError as exc:
                    raise LogWriteFailed(exc) from exc
        drained, quiet = drain(bus, write, quiet_s, args.drain_max_s)
        n += drained
        if not quiet:
            logger.warning(f"abs-bus-recorder: the bus was not quiet {args.drain_max_s:g} s after the stop; "
                           f"{drained} frames written after it, later ones are not in the log")
    except LogWriteFailed as exc:
        err = exc.args[0]
        logger.error(f"abs-bus-recorder: error: cannot write the bus log {err.filename or log_names}: "
                     f"{err.strerror or err} (after {n} frames)")
        code = EXIT_WRITE_FAILED
    except (can.CanError, OSError, ConnectionError) as exc:
        logger.error(f"abs-bus-recorder: error: bus lost after {n} frames: {exc}")
        code = 3
    finally:
        for w in writers:
            try:
                w.stop()
            except OSError as exc:  # the last buffered lines did not fit: the log ends at its last whole line
                if code == 0:
                    logger.error(f"abs-bus-recorder: error: cannot write the bus log {exc.filename or log_names}: "
                                 f"{exc.strerror or exc} (at the end, after {n} frames)")
                    code = EXIT_WRITE_FAILED
        stats = bus.stats() if hasattr(bus, "stats") else None
        shutdown_quietly(bus)
    dropped = f", {stats['rx_dropped']} dropped by the bus (receive queue full)" if stats else ""
    reading = " (read directly: senders wait for room)" if direct else (" (through a reader thread)" if queued else "")
    cpu_us = (time.process_time() - cpu0_s) * 1e6 / n if n else 0.0
    logger.info(f"abs-bus-recorder: {n} frames -> {log_names} ({drained} of them after the stop)"
                f"{dropped}{reading}; {cpu_us:.1f} us CPU a frame")
    return code


def open_writer(path: Path, fmt: str) -> can.io.generic.MessageWriter:
    """python-can's writer for one of ``BUS_LOG_FORMATS`` (MF4: in blocks, ``plant_hil.nodes.mf4_bus_log``)."""
    if fmt == "mf4":
        from plant_hil.nodes.mf4_bus_log import BlockMF4Writer

        return BlockMF4Writer(path)
    if fmt == "log":
        return can.CanutilsLogWriter(path, channel="can0")
    return {"asc": can.ASCWriter, "blf": can.BLFWriter}[fmt](path)


def drain(bus: can.BusABC, write: Callable[[can.Message], None], quiet_s: float,
          max_s: float) -> tuple[int, bool]:
    """Write what is still arriving until no frame came for ``quiet_s``, for at most ``max_s``.

    Returns (frames written, whether the bus went quiet within ``max_s``)."""
    n = 0
    give_up = time.monotonic() + max_s
    while (left := give_up - time.monotonic()) > 0:
        msg = bus.recv(min(quiet_s, left))
        if msg is None:
            return n, True
        write(msg)
        n += 1
    return n, False


if __name__ == "__main__":
    sys.exit(main())
