"""A larger kernel receive buffer for a listener's socket (the recorder, the dashboard), as ``candump -r`` sets.

SocketCAN has no back-pressure: a reader that falls behind loses what its socket buffer cannot hold, and python-can
does not count those drops. A listener that may fall behind for a while (writing logs, drawing) asks for a buffer
that holds seconds of the bus: ``SO_RCVBUFFORCE`` where the process may (root, CAP_NET_ADMIN), else
``SO_RCVBUF``, which the kernel caps at ``net.core.rmem_max``. Buses without a kernel socket (the unixdgram bus
has its reader thread and queue, remote and virtual their own queues) are left alone.
"""

from __future__ import annotations

import logging
import socket
from typing import Any

logger = logging.getLogger(__name__)

#: 32 MiB: at ~1 KiB of kernel memory per CAN frame, ~30 000 frames (a lockstep paper run's whole traffic).
LISTENER_RCVBUF_BYTES = 32 << 20
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def enlarge_receive_buffer(bus: Any, size_bytes: int = LISTENER_RCVBUF_BYTES) -> int | None:
    """Ask for ``size_bytes`` of receive buffer on ``bus``'s kernel socket (python-can's ``SocketcanBus.socket``);
    returns the size the kernel reports afterwards (it doubles what it grants, for its bookkeeping), or None where
    the bus has no such socket. Never raises: a refusal is logged and the default buffer stays."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    try:
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, size_bytes)
        except PermissionError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size_bytes)
        granted: int = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    except OSError as exc:
        logger.warning(f"receive buffer of {size_bytes} bytes refused ({exc}); a slow listener may lose frames")
        return None
    if granted < size_bytes:
        logger.info(f"receive buffer {granted} bytes (asked {size_bytes}; net.core.rmem_max caps it without "
                    f"CAP_NET_ADMIN)")
    return granted
