"""The counters of a ``unixdgram`` participant (``ecu.comms.unixbus``) and its ``stats()`` report: frames sent and
received, every drop on either side (never silent), deliveries the peers' filters made unnecessary."""

from __future__ import annotations

import collections
from typing import Any

from ecu.comms.unixbus_backlog import TxBacklog
from ecu.comms.unixbus_dir import max_dgram_qlen
from ecu.comms.unixbus_filters import Peer, Spec
from ecu.comms.unixbus_timed import TimedTx


class BusCounters:
    """Mixed into ``UnixDatagramBus``: its counters (``_init_counters``) and the report of them."""

    _peers: dict[str, Peer]
    _stalled: dict[str, Spec]
    _id: int
    tx_block_s: float
    _backlog: TxBacklog
    timed: TimedTx | None

    def _init_counters(self) -> None:
        self.tx_frames = 0
        self.tx_dropped: dict[str, int] = collections.Counter()
        #: deliveries a peer's published filters made unnecessary (the frame went to the others)
        self.tx_filtered = 0
        self.rx_frames = 0
        self.rx_dropped = 0
        #: frames received that this participant's filters reject (a sender had not seen its filters yet)
        self.rx_filtered = 0
        self.rx_dropped_by_sender: dict[int, int] = collections.Counter()
        self.peers_removed = 0
        self.tx_control_dropped = 0
        self.tx_waited = 0
        self.rx_queue_dropped = 0
        self.rx_queue_dropped_by_sender: dict[int, int] = collections.Counter()

    def peers(self) -> tuple[str, ...]:
        """Socket files of the other participants this bus currently sends to."""
        return tuple(self._peers)

    def tx_dropped_by_peer(self) -> dict[str, int]:
        """Frames each peer's filters accept that it did not get (a full queue, or all since it stalled), by its
        socket file name."""
        return {n: c for n, c in self.tx_dropped.items() if c}

    def stats(self) -> dict[str, Any]:
        """Frame counts and drops, never silent (see ``ecu.comms.unixbus``)."""
        by_peer = self.tx_dropped_by_peer()
        return {"tx_frames": self.tx_frames, "tx_dropped": sum(by_peer.values()),
                "tx_dropped_by_peer": by_peer, "peers_stalled": sorted(self._stalled), "rx_frames": self.rx_frames,
                "rx_dropped": self.rx_dropped + self.rx_queue_dropped, "rx_filtered": self.rx_filtered, "rx_gaps": self.rx_dropped,
                "rx_queue_dropped": self.rx_queue_dropped,
                "rx_queue_dropped_by_sender": {f"{k:08x}": v for k, v in self.rx_queue_dropped_by_sender.items()},
                "rx_dropped_by_sender": {f"{k:08x}": v for k, v in self.rx_dropped_by_sender.items()},
                "peers": len(self._peers), "peers_removed": self.peers_removed, "tx_filtered": self.tx_filtered,
                "peers_filtering": sum(p.spec is not None for p in self._peers.values()),
                "tx_control_dropped": self.tx_control_dropped, "tx_waited": self.tx_waited,
                "tx_block_s": self.tx_block_s, **self._backlog.report(),
                "receive_queue_datagrams": max_dgram_qlen(), "id": f"{self._id:08x}",
                "wire": self.timed.report() if self.timed is not None else None}


__all__ = ["BusCounters"]
