"""``unixdgram``: a broker-less cross-process CAN bus on Unix datagram sockets, as a python-can interface plugin.

    can.Bus(interface="unixdgram", channel="abs")          # any process of the same user, same machine
    python -m can.logger -i unixdgram -c abs               # python-can's own tools work unchanged

Design. A bus (channel) is a directory; every participant binds one ``SOCK_DGRAM`` socket in it and sends each
frame to every other participant's socket (the sender fans out over one connected socket per peer; there is no
server to crash or to hop through). CAN semantics:

* every frame reaches every other participant whose ``can_filters`` accept it, in send order per sender (a Unix
  datagram socket keeps the order of one sender): the sender applies the filters, as SocketCAN's kernel does
  before a socket's queue (``ecu.comms.unixbus_filters``; a change is honoured within one rescan interval), the
  receiver again; ``receive_own_messages=True`` adds the sender's own frames to its receive queue;
* ``timestamp`` is the sender's ``time.time()`` at send, carried in the datagram;
* the receive queue is the socket's kernel queue, bounded by ``/proc/sys/net/unix/max_dgram_qlen`` datagrams
  (10 by default); a sender never blocks on a slow receiver: a frame a full queue cannot take waits in the
  sender's transmit backlog for that receiver, as in a CAN controller's TX queue, and goes out, in order, at the
  sender's next send or receive (``ecu.comms.unixbus_backlog``; ``tx_backlog=N`` frames per receiver, 0: none).
  A frame that finds the backlog full is dropped. Drops are never silent: the sender counts them per peer
  (``stats()["tx_dropped"]``), and every datagram carries the sender's sequence number for that receiver, so
  the receiver counts the gaps (``stats()["rx_dropped"]``, per sender in ``rx_dropped_by_sender``; a leaving
  sender's last sequence number closes the count). Optionally
  ``rx_queue_size=N`` adds a reader thread and a user-space queue of N frames (for loggers that may stall; a
  frame a full queue cannot take is dropped and counted: ``rx_queue_dropped``, per sender in
  ``rx_queue_dropped_by_sender``; it costs a thread hand-off per frame, so the real-time nodes do not use it;
  it lowers the process's ``sys.setswitchinterval`` to 0.2 ms so that the thread gets the GIL in time).
  ``rx_poll_s=S`` with it: the thread empties the socket every S seconds instead of waiting on it, as a USB CAN
  adapter hands over its frames once per poll, so that a sender's frame wakes no one (its send is cheaper).
  ``tx_block_s=S`` instead makes a sender wait up to S seconds for room (poll on the connected socket) before
  it drops: lossless, for lockstep runs, where the run may go at the pace of its slowest participant. A peer
  that takes nothing for a whole wait has stopped reading (a hung logger): the sender drops it for good (it is
  in ``stats()["peers_stalled"]``) and counts every frame it sends from then on as dropped for it, so the rest
  of the bus goes on at its own pace;
* a participant that leaves says so (``BYE``); one that crashes leaves a socket file nobody has bound: the next
  send to it fails with ``ECONNREFUSED``, and the file is removed; a joining participant removes such files too.
  The rest go on;
* discovery: a joining participant binds first, then lists the directory and greets everyone it finds
  (``HELLO``); whoever was there before has bound before that listing, so every pair learns of each other either
  way. Senders also re-list the directory when its mtime changes.

Access (same user only) and channel directories: ``ecu.comms.unixbus_dir``.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import os
import secrets
import sys
import threading
import time
from typing import Any

import can
import can.typechecking
from can.exceptions import CanInitializationError, CanOperationError
from can.typechecking import CanFilters

from ecu.comms import unixbus_filters as filters_
from ecu.comms.unixbus_backlog import TX_BACKLOG_FRAMES, TxBacklog
from ecu.comms.unixbus_dir import SUFFIX, channel_dir, channel_names, max_dgram_qlen, private_dir, split_channel
from ecu.comms.unixbus_filters import Peer, Route, Spec
from ecu.comms.unixbus_peers import _RESCAN_S, PeerSet  # noqa: F401 - _RESCAN_S: also this module's
from ecu.comms.unixbus_socket import bind_socket, set_recv_timeout
from ecu.comms.unixbus_stats import BusCounters
from ecu.comms.unixbus_timed import TimedTx, channel_options
from ecu.comms.unixbus_wire import (
    BYE,
    F_EXT,
    FRAME,
    HEADER,
    HELLO,
    SEQ_MOD,
    frame_datagram,
    own_copy,
    to_message,
)

INTERFACE_NAME = "unixdgram"
_HDR_SIZE = HEADER.size

_READER_SWITCH_INTERVAL_S = 0.0002


class UnixDatagramBus(PeerSet, BusCounters, can.BusABC):
    """python-can bus ``unixdgram`` (see module doc). Extra arguments: ``rx_queue_size`` (0: none),
    ``tx_block_s``, ``tx_backlog`` (frames per receiver; also as channel options ``?name=value``)."""

    _flt: Spec = None

    def __init__(self, channel: str = "abs", can_filters: CanFilters | None = None,
                 receive_own_messages: bool = False, rx_queue_size: int = 0, tx_block_s: float = 0.0,
                 sndbuf_bytes: int = 4 << 20, tx_backlog: int = TX_BACKLOG_FRAMES, rx_poll_s: float = 0.0,
                 **kwargs: Any) -> None:
        del kwargs  # bitrate, fd, ...: accepted and ignored (no physical layer)
        self.channel = str(channel)
        name, opts = split_channel(self.channel)
        timed = channel_options(self.channel, opts)  # ValueError for what it cannot take; None: an untimed bus
        tx_block_s = float(opts.get("tx_block_s", tx_block_s))
        rx_queue_size = int(opts.get("rx_queue_size", rx_queue_size))
        self.rx_poll_s = float(opts.get("rx_poll_s", rx_poll_s))  # > 0: the reader thread polls (rx_queue_size)
        self._backlog = TxBacklog(int(opts.get("tx_backlog", tx_backlog)))
        self._waiting = self._backlog.waiting  # non-empty: frames wait for a full receiver (flushed at send/recv)
        #: > 0: a full receive queue makes send wait up to this long for room (lossless, for lockstep runs);
        #: 0 (default): the frame waits in the transmit backlog (a sender never waits)
        self.tx_block_s = tx_block_s
        self._sndbuf = int(sndbuf_bytes)
        self.directory = channel_dir(name)
        self._chan_name = name  # what received frames carry as their channel (without options)
        private_dir(self.directory, named="/" not in name)
        self.receive_own_messages = bool(receive_own_messages)
        self._id = secrets.randbits(32)
        self._name = f"{os.getpid()}-{self._id:08x}{SUFFIX}"
        self.path = str(self.directory / self._name)
        if len(os.fsencode(self.path)) > 107:
            raise CanInitializationError(f"unixdgram: socket path {self.path} is longer than the 107 bytes a Unix "
                                         f"socket address holds; use a shorter channel directory")
        self._published: Spec = None
        self._published_once = False
        self._publish(filters_.normalize(can_filters))  # before the bind: a sender that sees us sees our filters
        sock = bind_socket(self.path, lambda: private_dir(self.directory, named="/" not in name))
        self._sock = sock  # receives; blocking with a per-call timeout (poll + recv inside CPython)
        self._fd = sock.fileno()
        self._timeout: float | None = -1.0  # nothing set yet
        self._blocking_fd = False
        sock.settimeout(0.0)
        # file name -> the participant: its socket connected (non-blocking: a full queue is EAGAIN; connected, so
        # that a send does no path lookup and poll() can wait for room in that receiver's queue), its filters
        self._peers: dict[str, Peer] = {}
        self._routes: dict[int, Route] = {}  # identifier (| 1 << 31 if extended) -> where its frames go
        self._dir_mtime = -1
        self._next_scan = 0.0
        self._own: collections.deque[can.Message] = collections.deque()
        self._rx_seq: dict[int, int] = {}  # sender id -> next expected sequence number
        self._init_counters()
        #: peers that stayed full for a whole ``tx_block_s`` wait (stopped reading): file name -> their filters.
        #: They get nothing more, so that one hung reader does not hold up the bus; every frame sent since that
        #: their filters accept counts as dropped for them.
        self._stalled: dict[str, Spec] = {}
        self._rxq: collections.deque[can.Message] | None = None
        self._reader: threading.Thread | None = None
        self._last_sender = 0  # sender id of the frame _read_one returned last (the reader thread's drops)
        self.channel_info = f"unixdgram {self.directory} (receive queue {max_dgram_qlen()} datagrams)"
        #: ?bitrate=: the timed bus's transmitter (``ecu.comms.unixbus_timed``; fault injection there)
        self.timed = TimedTx(timed, self.directory) if timed is not None else None
        self.channel_info += self.timed.info() if self.timed is not None else ""
        super().__init__(channel=self.channel, can_filters=can_filters)
        self._scan(greet=True)
        if rx_queue_size:
            # The reader thread must get the GIL before 10 datagrams pile up (~0.25 ms at 40 000 frames/s); the
            # default switch interval is 5 ms. Only ever lowered, for this process.
            if sys.getswitchinterval() > _READER_SWITCH_INTERVAL_S:
                sys.setswitchinterval(_READER_SWITCH_INTERVAL_S)
            self._rxq = collections.deque()
            self._rxq_max = int(rx_queue_size)
            self._rx_cond = threading.Condition()
            self._reader = threading.Thread(target=self._reader_loop, name=f"unixdgram-rx-{self._id:08x}",
                                            daemon=True)
            self._reader.start()

    def _control_send(self, kind: int, name: str) -> bool:
        """Send a control datagram (HELLO) with the peer's next sequence number; a full queue loses it (counted
        apart from frames)."""
        peer = self._peers.get(name)
        if peer is None:
            return False
        datagram = HEADER.pack(kind, 0, 0, 0, 0, time.time(), self._id, peer.seq)
        try:
            peer.sock.send(datagram)
            return True
        except BlockingIOError:
            self.tx_control_dropped += 1
        except OSError as exc:
            self._send_error(name, exc, datagram)
        return False

    # ------------------------------------------------------------------------------------------ send
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise CanOperationError("unixdgram: bus is shut down")
        ts = time.time()
        # a timed bus returns at the end of the frame's EOF, and that instant is its timestamp (a controller's
        # RX / TX-confirmation timestamp), not the one when this process woke up after it
        if self.timed is not None and (deliver_ns := self.timed.transmit(msg, time.monotonic_ns())):
            ts = time.time() - (time.monotonic_ns() - deliver_ns) * 1e-9
        if ts >= self._next_scan:
            self._maybe_rescan(ts)
        if self._waiting:
            self._flush()
        arb, ext = msg.arbitration_id, msg.is_extended_id
        key = arb | 1 << 31 if ext else arb
        to, skipped, stalled = self._routes.get(key) or filters_.cache_route(
            self._routes, key, self._peers.values(), self._stalled, arb, bool(ext))
        if to:  # else no peer takes it: nothing to build
            sender = self._id
        for peer in to:
            seq = peer.seq
            peer.seq = (seq + 1) & 0xFFFFFFFF
            datagram = frame_datagram(msg, ts, sender, seq)  # one build per receiver (its sequence number)
            if peer.backlog:  # frames wait for this receiver: this one goes behind them (send order)
                if not self._backlog.push(peer, datagram):
                    self.tx_dropped[peer.name] += 1
                continue
            try:
                peer.send(datagram)
            except OSError as exc:
                self._send_error(peer.name, exc, datagram)
        for name in stalled:
            self.tx_dropped[name] += 1
        self.tx_filtered += skipped
        self.tx_frames += 1
        if self.receive_own_messages:
            own = own_copy(msg, ts, self._chan_name)
            if self._rxq is not None:
                with self._rx_cond:
                    self._rxq.append(own)
                    self._rx_cond.notify()
            else:
                self._own.append(own)

    def _send_error(self, name: str, exc: OSError, datagram: bytes | bytearray) -> None:
        """A fan-out send failed: a full queue puts the frame in that receiver's backlog (dropped and counted if
        the backlog is full), or with ``tx_block_s`` makes it wait for room; a dead or gone peer is removed."""
        if isinstance(exc, BlockingIOError) or exc.errno == errno.EAGAIN:
            if self.tx_block_s > 0:
                if not self._send_waiting(name, datagram):
                    self.tx_dropped[name] += 1
                return
            peer = self._peers.get(name)
            if peer is None or not self._backlog.push(peer, datagram):
                self.tx_dropped[name] += 1
        elif exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET, errno.ENOTCONN, errno.EPIPE):
            self._remove_peer(name, unlink=True)  # the participant is gone (crashed: its file is stale)
        elif exc.errno in (errno.ENOENT, errno.ENOTDIR):
            self._remove_peer(name, unlink=False)
        else:
            raise CanOperationError(f"unixdgram: send to {self.directory / name} failed: {exc}") from exc

    def _flush(self) -> None:
        """Send what waits in the backlog (no wait); a receiver that turned out to be gone is removed."""
        for peer, exc in self._backlog.flush():
            self._send_error(peer.name, exc, b"")  # not EAGAIN: removes the peer (its backlog counted) or raises

    def _send_waiting(self, name: str, datagram: bytes | bytearray) -> bool:
        """Wait for room (poll on the connected socket: the kernel wakes it when that receiver's queue has room).
        True if the frame went out or the peer turned out to be gone (not a drop)."""
        peer = self._peers.get(name)
        if peer is None:
            return False
        sk = peer.sock
        sk.settimeout(self.tx_block_s)
        try:
            sk.send(datagram)
            self.tx_waited += 1
            return True
        except (TimeoutError, BlockingIOError):
            self._stall_peer(name)
            return False
        except OSError as exc:
            sk.setblocking(False)
            self._send_error(name, exc, datagram)  # not EAGAIN here: removes the peer or raises
            return True
        finally:
            if sk.fileno() >= 0:
                sk.setblocking(False)

    def _stall_peer(self, name: str) -> None:
        """``name`` did not take a frame within ``tx_block_s``: it gets no more frames (this one included, which
        the caller counts), and every later frame counts as dropped for it."""
        peer = self._peers.get(name)
        if peer is None:
            return
        peers = dict(self._peers)
        del peers[name]
        self._stalled[name] = peer.spec  # the frame being sent is counted by the caller
        self._set_peers(peers)
        with contextlib.suppress(OSError):
            peer.sock.close()

    # ------------------------------------------------------------------------------------------ receive
    def _read_one(self, timeout: float | None, flt: Spec = None) -> can.Message | None:
        """One frame from the socket that passes ``flt`` (control datagrams handled here, frames that do not pass
        counted and skipped before a Message is built), or None when ``timeout`` expires."""
        sock = self._sock
        deadline = None
        while True:
            if timeout != self._timeout:
                self._set_timeout(timeout)
            try:
                dg = sock.recv(_HDR_SIZE + 64)
            except (TimeoutError, BlockingIOError):
                return None
            except OSError as exc:
                if self._is_shutdown:
                    return None
                raise CanOperationError(f"unixdgram: receive failed: {exc}") from exc
            if len(dg) >= _HDR_SIZE:
                kind, flags, dlc, n, arb, ts, sender, seq = HEADER.unpack_from(dg)
                if kind == FRAME:
                    expect = self._rx_seq.get(sender)
                    if seq != expect:
                        self._gap(sender, seq, expect)
                    else:
                        self._rx_seq[sender] = (seq + 1) & 0xFFFFFFFF
                    self.rx_frames += 1
                    if flt is not None:
                        ext = flags & F_EXT == F_EXT
                        for can_id, mask, f_ext in flt:
                            if (f_ext is None or f_ext == ext) and (can_id ^ arb) & mask == 0:
                                break
                        else:
                            kind = 0  # filtered out: read on
                            self.rx_filtered += 1
                    if kind == FRAME:
                        self._last_sender = sender
                        return to_message(dg, flags, dlc, n, arb, ts, self._chan_name)
                else:
                    self._control(kind, sender, seq)
            # a control datagram, a filtered-out frame or junk: keep reading, within the caller's timeout
            if timeout is not None and timeout > 0:
                now = time.monotonic()
                if deadline is None:
                    deadline = now + timeout
                timeout = deadline - now
                if timeout <= 0:
                    return None

    def _set_timeout(self, timeout: float | None) -> None:
        self._blocking_fd = set_recv_timeout(self._sock, timeout, self._blocking_fd)
        self._timeout = timeout

    def _gap(self, sender: int, seq: int, expect: int | None) -> None:
        if expect is not None:
            gap = (seq - expect) % SEQ_MOD
            self.rx_dropped += gap
            self.rx_dropped_by_sender[sender] += gap
        self._rx_seq[sender] = (seq + 1) % SEQ_MOD

    def _control(self, kind: int, sender: int, seq: int) -> None:
        if kind == HELLO:
            self._rx_seq[sender] = seq
            self._next_scan = 0.0  # a new peer: list the directory at the next send
            self._dir_mtime = -1
        elif kind == BYE:
            expect = self._rx_seq.pop(sender, None)
            if expect is not None and seq != expect:
                gap = (seq - expect) % SEQ_MOD
                self.rx_dropped += gap
                self.rx_dropped_by_sender[sender] += gap
            self._next_scan = 0.0
            self._dir_mtime = -1

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can ``recv`` (same contract); without a local queue (no reader thread, no own frames waiting)
        it reads the socket directly and applies the filters here."""
        if self._waiting:
            self._flush()
        if self._rxq is not None or self._own:
            return super().recv(timeout)
        return self._read_one(timeout, self._flt)

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """python-can hook: filters as tuples for the fast path (python-can's own matching semantics), published
        for the senders (``ecu.comms.unixbus_filters``)."""
        self._flt = filters_.normalize(filters)
        self._publish(self._flt)

    def _publish(self, spec: Spec) -> None:
        if spec == self._published and self._published_once:
            return
        try:
            filters_.publish(self.directory, self._name, spec)
        except OSError as exc:
            raise CanOperationError(f"unixdgram: cannot publish the filters of {self.path} in {self.directory}: "
                                    f"{exc}; expected a writable bus directory") from exc
        self._published, self._published_once = spec, True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rxq is not None:
            with self._rx_cond:
                if not self._rxq and timeout != 0:
                    self._rx_cond.wait_for(lambda: self._rxq or self._is_shutdown, timeout)
                return (self._rxq.popleft() if self._rxq else None), False
        if self._own:
            return self._own.popleft(), False
        return self._read_one(timeout), False

    def _reader_loop(self) -> None:
        rxq = self._rxq  # the reader thread runs only with a receive queue (set once, before it starts)
        assert rxq is not None
        poll_s = self.rx_poll_s
        while not self._is_shutdown:
            try:
                m = self._read_one(0.0 if poll_s > 0 else 0.1, self._flt)  # python-can checks again: the same filters
            except CanOperationError:
                if self._is_shutdown:
                    return
                raise
            if m is None:
                if poll_s > 0:
                    time.sleep(poll_s)  # not waiting on the socket: no sender wakes this thread
                continue
            with self._rx_cond:
                if len(rxq) >= self._rxq_max:
                    self.rx_queue_dropped += 1
                    self.rx_queue_dropped_by_sender[self._last_sender] += 1
                else:
                    rxq.append(m)
                    self._rx_cond.notify()

    def refresh_peers(self) -> None:
        """List the bus directory now, as a send does when the directory changed: a participant whose loop is
        about to send its first frame calls it (once the directory has been still for a while), so that the
        frame does not pay for listing the peers that joined since the bus opened (~1 ms in a rig)."""
        self._next_scan = time.time() + _RESCAN_S
        self._scan()

    def fileno(self) -> int:
        if self._rxq is not None or self.receive_own_messages:
            raise NotImplementedError("unixdgram: no pollable fd with rx_queue_size or receive_own_messages")
        return self._fd

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        filters_.unpublish(self.directory, self._name)
        for peer in list(self._peers.values()):
            try:
                end = time.monotonic() + 0.2  # a full queue gets a moment to take what waits and the last word
                while peer.backlog:
                    peer.sock.settimeout(max(end - time.monotonic(), 1e-3))
                    peer.sock.send(peer.backlog[0])
                    peer.backlog.popleft()
                peer.sock.settimeout(max(end - time.monotonic(), 1e-3))
                peer.sock.send(HEADER.pack(BYE, 0, 0, 0, 0, time.time(), self._id, peer.seq))
            except OSError:
                pass
            peer.sock.close()
        self._set_peers({})  # what could not go out is counted
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        if self.timed is not None:
            self.timed.close(self.directory, SUFFIX)
        with contextlib.suppress(OSError):
            os.rmdir(self.directory)  # the last one out removes the (then empty) bus directory
        if self._reader is not None:
            with self._rx_cond:
                self._rx_cond.notify_all()
            self._reader.join(1.0)
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": INTERFACE_NAME, "channel": n} for n in channel_names()]
