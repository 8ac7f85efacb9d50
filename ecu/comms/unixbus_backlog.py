"""The transmit backlog of a ``unixdgram`` participant (``ecu.comms.unixbus``): what a CAN controller's TX queue
is on a real bus. A frame a receiver's full socket queue refuses (EAGAIN) waits here, per receiver, in send order,
and goes out at the sender's next send or receive once that receiver has read (never a wait: one non-blocking
send per waiting frame until the queue refuses again). While frames wait for a receiver, every later frame for it
queues behind them, so a receiver that reads late still gets every frame, in order, with no gap. Only a frame
that finds the backlog full is dropped, and counted as every drop (``tx_dropped`` for that receiver; its sequence
number is then a gap the receiver counts).

The datagram's timestamp stays the one of its send: the frame's place in the sender's sequence, not the moment
the receiver's queue had room. A frame is copied only when it has to wait (a full receiver), never on the path
of a frame that goes out at once.
"""

from __future__ import annotations

import threading

from ecu.comms.unixbus_filters import Peer
from ecu.typed_config import ConfigError

#: Frames that may wait per receiver before a new one is dropped. Source: the transmit queue length
#: (``txqueuelen``) of 1000 frames that SocketCAN set-ups give a CAN interface for bursty senders (the kernel's
#: default of 10 is the size of the Unix socket queue this backlog extends, i.e. no backlog at all); at the
#: four-wheel rig's 4 000 frames/s that is 250 ms of a receiver that does not read.
TX_BACKLOG_FRAMES = 1000


class TxBacklog:
    """Per-receiver queues of the frames its full socket queue refused (see the module doc).

    ``push`` and ``flush`` are safe against each other from two threads (a master that receives in a thread of
    its own while it sends from another): both hold one lock, taken only while frames wait.
    """

    __slots__ = ("limit", "waiting", "_lock", "queued", "overflowed", "peak")

    def __init__(self, limit: int = TX_BACKLOG_FRAMES) -> None:
        if limit < 0:
            raise ConfigError("unixdgram", "tx_backlog", "0 (no backlog) or a number of frames per receiver", limit)
        self.limit = int(limit)
        #: the receivers that have frames waiting (by file name); empty on the path where nothing waits
        self.waiting: dict[str, Peer] = {}
        self._lock = threading.Lock()
        self.queued = 0  # frames that had to wait (then went out, unless their receiver left)
        self.overflowed = 0  # frames dropped because the receiver's backlog was full
        self.peak = 0  # the most frames that ever waited for one receiver

    def push(self, peer: Peer, datagram: bytes | bytearray) -> bool:
        """Queue ``datagram`` for ``peer`` behind what waits for it; False if the backlog is full (the caller
        counts the drop)."""
        with self._lock:
            q = peer.backlog
            if len(q) >= self.limit:
                self.overflowed += 1 if self.limit else 0
                return False
            q.append(bytes(datagram))
            self.queued += 1
            if len(q) > self.peak:
                self.peak = len(q)
            self.waiting[peer.name] = peer
            return True

    def flush(self) -> list[tuple[Peer, OSError]]:
        """Send what waits, per receiver in order, until its queue refuses again. Returns the receivers whose
        send failed otherwise (gone: the caller removes them, ``discard``) with the error."""
        failed: list[tuple[Peer, OSError]] = []
        with self._lock:
            for name, peer in list(self.waiting.items()):
                q, send = peer.backlog, peer.send
                while q:
                    try:
                        send(q[0])
                    except BlockingIOError:
                        break
                    except OSError as exc:
                        failed.append((peer, exc))
                        break
                    q.popleft()
                if not q:
                    del self.waiting[name]
        return failed

    def discard(self, peer: Peer) -> int:
        """Forget what waits for ``peer`` (it left or is unreachable); returns how many frames that was."""
        with self._lock:
            n = len(peer.backlog)
            peer.backlog.clear()
            if self.waiting.get(peer.name) is peer:
                del self.waiting[peer.name]
            return n

    def waiting_frames(self) -> int:
        """Frames waiting now, all receivers together."""
        with self._lock:
            return sum(len(p.backlog) for p in self.waiting.values())

    def report(self) -> dict[str, int]:
        """The backlog's counters for ``stats()``."""
        return {"tx_backlog_frames": self.limit, "tx_backlog_queued": self.queued,
                "tx_backlog_overflowed": self.overflowed, "tx_backlog_peak": self.peak,
                "tx_backlog_waiting": self.waiting_frames()}


__all__ = ["TX_BACKLOG_FRAMES", "TxBacklog"]
