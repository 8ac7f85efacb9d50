"""A ``unixdgram`` participant's socket: bound private in its bus directory; one connected to a peer; its receive
timeout (one system call per frame on long waits, the high-resolution poll on short ones)."""

from __future__ import annotations

import contextlib
import os
import socket
import struct
from collections.abc import Callable

from can.exceptions import CanInitializationError

_TIMEVAL = struct.Struct("@ll")
#: waits at least this long block in the kernel's recv (SO_RCVTIMEO rounds to scheduler ticks below it) [s]
KERNEL_TIMEOUT_MIN_S = 0.02


def bind_socket(path: str, make_dir: Callable[[], None]) -> socket.socket:
    """A datagram socket bound at ``path`` (socket file 0600); ``make_dir`` recreates the bus directory when the
    last participant removed it (empty) between our look and our bind."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    for attempt in range(3):
        try:
            old = os.umask(0o177)
            try:
                sock.bind(path)
            finally:
                os.umask(old)
            return sock
        except FileNotFoundError:
            if attempt < 2:
                make_dir()
                continue
            sock.close()
            raise CanInitializationError(f"unixdgram: cannot bind {path}: directory vanished") from None
        except OSError as exc:
            sock.close()
            raise CanInitializationError(f"unixdgram: cannot bind {path}: {exc}") from exc
    raise AssertionError("unreachable: the last attempt returns or raises")


def connect_peer(path: str, sndbuf: int) -> tuple[socket.socket | None, bool]:
    """A non-blocking socket connected to the participant bound at ``path`` (send buffer ``sndbuf`` bytes), or
    None; True if ``path`` was a crashed participant's socket file (nobody bound: the file is removed)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    with contextlib.suppress(OSError):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
    try:
        s.connect(path)
    except ConnectionRefusedError:
        s.close()
        with contextlib.suppress(OSError):
            os.unlink(path)
        return None, True
    except OSError:
        s.close()
        return None, False
    s.setblocking(False)
    return s, False


def set_recv_timeout(sock: socket.socket, timeout: float | None, blocking_fd: bool) -> bool:
    """Long waits (>= ``KERNEL_TIMEOUT_MIN_S``, or forever) block in the kernel's recv with SO_RCVTIMEO: one
    system call per frame. Short ones use CPython's poll-then-recv (the poll has the high-resolution timer that a
    1 kHz loop needs). 0 is a non-blocking recv. Returns whether the fd is now blocking (the caller keeps it)."""
    if timeout is None or timeout >= KERNEL_TIMEOUT_MIN_S:
        t = 0.0 if timeout is None else timeout
        sec = int(t)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _TIMEVAL.pack(sec, int((t - sec) * 1e6)))
        if not blocking_fd:
            sock.settimeout(None)  # a blocking fd: the kernel waits, SO_RCVTIMEO bounds it
        return True
    sock.settimeout(timeout)
    return False


__all__ = ["KERNEL_TIMEOUT_MIN_S", "bind_socket", "connect_peer", "set_recv_timeout"]
