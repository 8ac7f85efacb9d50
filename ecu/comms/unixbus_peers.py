"""The participants a ``unixdgram`` sender (``ecu.comms.unixbus``) sends to: discovery by listing the bus
directory (on join, and again when its mtime changes), a connected socket per participant, and removal of those
that left or crashed (their backlog counted as dropped)."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

from can.exceptions import CanOperationError

from ecu.comms import unixbus_filters as filters_
from ecu.comms.unixbus_backlog import TxBacklog
from ecu.comms.unixbus_dir import SUFFIX
from ecu.comms.unixbus_filters import Peer, Route, Spec
from ecu.comms.unixbus_socket import connect_peer
from ecu.comms.unixbus_wire import HELLO

_RESCAN_S = 0.02  # how often a sender looks at the directory's mtime
_MTIME_SETTLE_NS = 50_000_000  # a directory mtime this recent may hide a second change in the same tick


class PeerSet:
    """Mixed into ``UnixDatagramBus``: who it sends to (see the module doc)."""

    directory: Path
    _name: str
    _sndbuf: int
    _peers: dict[str, Peer]
    _routes: dict[int, Route]
    _stalled: dict[str, Spec]
    _waiting: dict[str, Peer]
    _backlog: TxBacklog
    _dir_mtime: int
    _next_scan: float
    peers_removed: int
    tx_dropped: dict[str, int]

    def _control_send(self, kind: int, name: str) -> bool:
        """The bus's (greets a new participant)."""
        raise NotImplementedError

    def _connect(self, name: str) -> socket.socket | None:
        """A socket connected to participant ``name``; None (and a stale file removed) if nobody is bound."""
        sk, stale = connect_peer(str(self.directory / name), self._sndbuf)
        if stale:
            filters_.unpublish(self.directory, name)
            self.peers_removed += 1
        return sk

    def _set_peers(self, peers: dict[str, Peer]) -> None:
        for name, peer in list(self._waiting.items()):
            if peers.get(name) is not peer:  # it left, crashed or stalled: what waited for it is lost, counted
                self.tx_dropped[name] += self._backlog.discard(peer)
        self._peers = peers
        self._routes = {}

    def _scan(self, greet: bool = False) -> None:
        d = self.directory
        try:
            st_mtime = os.stat(d).st_mtime_ns
            names = os.listdir(d)
        except OSError as exc:
            raise CanOperationError(f"unixdgram: bus directory {d} is gone: {exc}") from exc
        self._dir_mtime = st_mtime if time.time_ns() - st_mtime > _MTIME_SETTLE_NS else -1
        old = self._peers
        fresh: dict[str, Peer] = {}
        new = []
        listed = set(names)
        for gone in [n for n in self._stalled if n not in listed]:
            del self._stalled[gone]
        for n in names:
            if n.endswith(SUFFIX) and n != self._name and n not in self._stalled:
                spec = filters_.read_published(d, n, listed)
                peer = old.get(n)
                if peer is None:
                    sk = self._connect(n)
                    if sk is None:
                        continue
                    peer = Peer(n, sk, spec)
                    new.append(n)
                peer.spec = spec
                fresh[n] = peer
        for n, peer in old.items():
            if n not in fresh:
                self.peers_removed += 1
                peer.sock.close()
        self._set_peers(fresh)
        if greet or new:
            for n in (list(fresh) if greet else new):
                self._control_send(HELLO, n)

    def _maybe_rescan(self, now: float) -> None:
        self._next_scan = now + _RESCAN_S
        try:
            m = os.stat(self.directory).st_mtime_ns
        except OSError:
            m = -2
        if m != self._dir_mtime:
            self._scan()

    def _remove_peer(self, name: str, unlink: bool) -> None:
        peers = dict(self._peers)
        peer = peers.pop(name, None)
        if peer is None:
            return
        peer.sock.close()
        self._set_peers(peers)
        self.peers_removed += 1
        if unlink:
            try:
                os.unlink(self.directory / name)  # nobody is bound to it: a crashed participant's socket file
            except OSError:
                pass
            filters_.unpublish(self.directory, name)


__all__ = ["PeerSet"]
