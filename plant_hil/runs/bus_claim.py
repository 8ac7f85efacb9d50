"""One run or test rig at a time on a shared CAN link: ``claim_bus(spec, what)``.

A SocketCAN interface (``vcan0``, ``can0``) is one bus for every process of its network namespace. Two runs or
test rigs on it at once see each other's frames: two vehicles answer one ECU's commands, two ECUs' BrakeCmd
frames reach one vehicle, and both results are wrong without any error. A run (``abs-hil run``) or a rig
(``plant_hil.testing``) therefore claims the link for its lifetime by binding an abstract Unix socket named after
it. The abstract namespace belongs to the network namespace, as the interface does, so two namespaces' vcan0s
are two links here too; and the kernel frees the name when its holder exits, however it exits (a SIGKILLed run
leaves nothing stale behind). A second claimant is refused with the holder's pid (``SO_PEERCRED``) and command
line. Listeners (``can.logger``, the dashboard, ``abs-hil diag``) do not claim: they only read, or talk to the
ECU the run already owns.

Buses a run has to itself (its own ``unixdgram`` channel, ``virtual``, a ``remote`` server it started) need no
claim; neither does a named ``unixdgram`` or ``remote`` bus, which a user shares on purpose (a recorder, a second
tester).
"""

from __future__ import annotations

import contextlib
import errno
import socket
import struct

from ecu.comms.bus import resolve_bus_spec
from ecu.errors import AbsHilError

#: prefix of the abstract socket names (a leading NUL: Linux's abstract namespace, no file)
NAME_PREFIX = b"\0abs-hil/bus/"
_PEERCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


class BusInUse(AbsHilError, RuntimeError):
    """The CAN link is claimed by another run or test rig; the message names its process."""


class BusClaim:
    """The claim on one link; ``release()`` (or leaving the ``with`` block, or exiting) frees it."""

    def __init__(self, link: str, sock: socket.socket):
        self.link = link
        self._sock: socket.socket | None = sock

    @property
    def held(self) -> bool:
        return self._sock is not None

    def release(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def __enter__(self) -> BusClaim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __repr__(self) -> str:
        return f"BusClaim({self.link}, {'held' if self.held else 'released'})"


def shared_link(spec: str | None) -> str | None:
    """The link a claim is needed for (``socketcan:vcan0``), or None where ``spec`` is a bus no other run shares
    by accident. None or empty: the bus every node would resolve (environment, then the machine's default). A
    spec the parser refuses raises its ValueError."""
    parsed = resolve_bus_spec(spec or None)
    if parsed.interface == "socketcan":
        return f"socketcan:{parsed.channel}"
    return None


def _holder(name: bytes) -> str:
    """Who holds ``name``: its pid and command line, as far as they can be read."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.5)
        probe.connect(name)
        pid, _, _ = _PEERCRED.unpack(probe.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size))
    except OSError:
        return "another process (it did not answer)"
    finally:
        probe.close()
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        cmd = ""
    return f"pid {pid}" + (f" ({cmd[:200]})" if cmd else "")


def claim_bus(spec: str | None, what: str = "run") -> BusClaim | None:
    """Claim ``spec``'s link for this process, or None where it needs no claim (see the module doc).

    ``BusInUse`` if another run or rig holds it. ``what`` says in the error which kind of claimant was refused.
    """
    link = shared_link(spec)
    if link is None:
        return None
    name = NAME_PREFIX + link.encode()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # not inherited by the run's child processes
    try:
        sock.bind(name)
        sock.listen(4)  # a refused claimant connects to learn the holder's pid; nobody accepts
    except OSError as exc:
        sock.close()
        if exc.errno != errno.EADDRINUSE:
            raise
        raise BusInUse(f"{link}: in use by another run or test rig, {_holder(name)}; two of them on one CAN link "
                       f"see each other's frames. Let that one finish, or give this {what} a link of its own "
                       f"(e.g. `ip link add dev vcan1 type vcan && ip link set vcan1 up`, then socketcan:vcan1)"
                       ) from None
    return BusClaim(link, sock)


__all__ = ["BusClaim", "BusInUse", "claim_bus", "shared_link"]
