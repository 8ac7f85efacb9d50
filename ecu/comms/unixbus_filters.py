"""Acceptance filtering at the sender of a ``unixdgram`` bus (``ecu.comms.unixbus``), as SocketCAN's kernel filters
drop a frame before it reaches a socket's queue.

A participant publishes its python-can filters in the bus directory: the file ``<pid>-<id>.flt`` beside its
socket ``<pid>-<id>.sock``, one JSON list of ``[can_id, can_mask, extended]`` (``extended`` null: either kind),
written to a temporary name and renamed into place (a reader sees the old list or the new one, never half of
one); no file: it takes every frame. Writing or removing it changes the directory's mtime, which every sender
already watches for joins and leaves (``_RESCAN_S``): a sender reads its peers' lists again on that change and
sends a peer only the frames its list accepts. A changed list is therefore honoured by every frame a sender sends
from one rescan interval after the change on; until then a sender may still send what the list now rejects
(the receiver's own check drops it) or not yet send what it newly accepts. A list the sender cannot read
(malformed, vanished mid-read) counts as "every frame": the receiver still checks what it gets.

``normalize`` turns python-can filters into the tuples both sides match with (python-can's semantics exactly:
``extended`` absent matches both kinds, a filter whose ``extended`` is neither True nor False matches nothing);
``routes`` gives, per (identifier, kind), the peers that get a frame, and is cached by the bus per identifier.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import socket
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from can.typechecking import CanFilters

#: one filter (can_id, can_mask, extended or None for both kinds); None: every frame; (): no frame
Spec = tuple[tuple[int, int, bool | None], ...] | None
FILTER_SUFFIX = ".flt"
_NEW_SUFFIX = ".flt-new"  # the file being written, before its rename
#: bound of a bus's route cache (identifiers seen); beyond it the cache starts again (extended IDs are many)
ROUTES_MAX = 4096
_MAX_FILE_BYTES = 1 << 20


def normalize(filters: CanFilters | None) -> Spec:
    """python-can ``can_filters`` as match tuples (see module doc); None for no filters (python-can: an empty
    list is no filters)."""
    if not filters:
        return None
    spec: list[tuple[int, int, bool | None]] = []
    for f in filters:
        if "extended" in f:
            ext = f.get("extended")
            if ext not in (True, False):  # python-can: ``ext != msg.is_extended_id`` always: never matches
                continue
            spec.append((int(f["can_id"]), int(f["can_mask"]), bool(ext)))
        else:
            spec.append((int(f["can_id"]), int(f["can_mask"]), None))
    return tuple(spec)


def matches(spec: Spec, arb: int, ext: bool) -> bool:
    """Whether a frame (identifier ``arb``, extended ``ext``) passes ``spec`` (python-can's ``_matches_filters``)."""
    if spec is None:
        return True
    for can_id, mask, f_ext in spec:
        if (f_ext is None or f_ext == ext) and (can_id ^ arb) & mask == 0:
            return True
    return False


def filter_name(sock_name: str) -> str:
    """The filter file of socket file ``sock_name`` (``<pid>-<id>.sock`` -> ``<pid>-<id>.flt``)."""
    return sock_name.rpartition(".")[0] + FILTER_SUFFIX


def is_filter_file(name: str) -> bool:
    """A file of this module (remove_channel may remove it with the sockets)."""
    return name.endswith((FILTER_SUFFIX, _NEW_SUFFIX))


def publish(directory: Path, sock_name: str, spec: Spec) -> None:
    """Publish ``spec`` as the filters of participant ``sock_name`` (None: remove the file, every frame)."""
    path = directory / filter_name(sock_name)
    if spec is None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        return
    tmp = path.with_name(path.name[:-len(FILTER_SUFFIX)] + _NEW_SUFFIX)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump([list(t) for t in spec], f)
    os.replace(tmp, path)


def unpublish(directory: Path, sock_name: str) -> None:
    """Remove a participant's filter file (it left, or its socket was found stale)."""
    for name in (filter_name(sock_name), filter_name(sock_name)[:-len(FILTER_SUFFIX)] + _NEW_SUFFIX):
        with contextlib.suppress(OSError):
            os.unlink(directory / name)


def read_published(directory: Path, sock_name: str, names: Iterable[str]) -> Spec:
    """The filters participant ``sock_name`` published (``names``: the directory listing); None (every frame) if
    it published none or its file cannot be read as a filter list."""
    fname = filter_name(sock_name)
    if fname not in names:
        return None
    try:
        with open(directory / fname, "rb") as f:
            raw = json.loads(f.read(_MAX_FILE_BYTES))
        return tuple((int(i), int(m), None if e is None else bool(e)) for i, m, e in raw)
    except (OSError, ValueError, TypeError):
        return None


class Peer:
    """A participant this bus sends to: its socket (connected), its published filters and the sequence number of
    the next frame sent to it (per peer: a frame its filters reject is no gap at the receiver), and the frames
    that wait for room in its queue (``ecu.comms.unixbus_backlog``)."""

    __slots__ = ("name", "sock", "send", "seq", "spec", "backlog")

    def __init__(self, name: str, sock: socket.socket, spec: Spec) -> None:
        self.name = name
        self.sock = sock
        self.send: Callable[[Any], int] = sock.send
        self.seq = 0
        self.spec = spec
        self.backlog: collections.deque[bytes] = collections.deque()


#: a route: the peers a frame goes to, how many peers' filters reject it, the stalled peers that would take it
Route = tuple[tuple[Peer, ...], int, tuple[str, ...]]


def route(peers: Iterable[Peer], stalled: dict[str, Spec], arb: int, ext: bool) -> Route:
    """Where a frame (``arb``, ``ext``) goes (see ``Route``)."""
    to, skipped = [], 0
    for p in peers:
        if matches(p.spec, arb, ext):
            to.append(p)
        else:
            skipped += 1
    return tuple(to), skipped, tuple(n for n, s in stalled.items() if matches(s, arb, ext))


def cache_route(routes: dict[int, Route], key: int, peers: Iterable[Peer], stalled: dict[str, Spec], arb: int,
                ext: bool) -> Route:
    """``route`` of a frame, stored in the bus's cache ``routes`` under ``key`` (at most ``ROUTES_MAX`` entries)."""
    if len(routes) >= ROUTES_MAX:
        routes.clear()
    r = routes[key] = route(peers, stalled, arb, ext)
    return r


__all__ = ["FILTER_SUFFIX", "ROUTES_MAX", "Peer", "Route", "Spec", "cache_route", "filter_name", "is_filter_file", "matches",
           "normalize", "publish", "read_published", "route", "unpublish"]
