"""Acceptance filtering at the sender of the unixdgram bus (ecu.comms.unixbus_filters): a participant's python-can
filters keep what they reject out of its socket queue, as SocketCAN's kernel filters do; python-can's semantics;
changes at run time; the counters; the filter files' life."""

from __future__ import annotations

import os
import random
import socket
import time
import types
from pathlib import Path

import can
import pytest

from ecu.comms import unixbus
from ecu.comms.unixbus import UnixDatagramBus
from ecu.comms.unixbus_dir import remove_channel
from ecu.comms.unixbus_filters import matches, normalize, publish
from ecu.comms.unixbus_wire import FRAME, HEADER

STD = [{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}]
MIXED = STD + [{"can_id": 0x1ABCDE00, "can_mask": 0x1FFFFF00, "extended": True}]
IDS = [(0x100, False), (0x10F, False), (0x110, False), (0x2F1, False), (0x1ABCDE42, True), (0x1ABCDF00, True),
       (0x105, True)]


@pytest.fixture
def channel(tmp_path):
    return str(tmp_path / "bus")


def python_can_accepts(filters, arb: int, ext: bool) -> bool:
    """python-can's own check (BusABC._matches_filters, which set_filters feeds with ``filters or None``)."""
    fake = types.SimpleNamespace(_filters=filters or None)
    return can.BusABC._matches_filters(fake, can.Message(arbitration_id=arb, is_extended_id=ext))


def drain(bus, timeout=0.1):
    out = []
    for _ in range(10_000):
        m = bus.recv(timeout)
        if m is None:
            break
        out.append(m)
    return out


def send_all(tx, rxs, ids, rounds):
    """``rounds`` times every identifier of ``ids``, the receivers drained after each round (their socket queue
    holds 10 datagrams); what each receiver got."""
    got = {id(rx): [] for rx in rxs}
    for r in range(rounds):
        for arb, ext in ids:
            tx.send(can.Message(arbitration_id=arb, is_extended_id=ext, data=[r & 0xFF]))
        for rx in rxs:
            got[id(rx)] += drain(rx, 0.05)
    return [got[id(rx)] for rx in rxs]


def test_a_filtered_peer_never_receives_what_its_filters_reject_unfiltered_peers_get_everything(channel):
    with UnixDatagramBus(channel, can_filters=MIXED) as filtered, UnixDatagramBus(channel) as everything, \
            UnixDatagramBus(channel) as tx:
        rounds = 30
        got_f, got_all = send_all(tx, [filtered, everything], IDS, rounds)
        st_tx, st_f, st_all = tx.stats(), filtered.stats(), everything.stats()
    accepted = [(a, e) for a, e in IDS if python_can_accepts(MIXED, a, e)]
    assert 0 < len(accepted) < len(IDS)
    assert [(m.arbitration_id, m.is_extended_id) for m in got_f] == accepted * rounds
    assert [(m.arbitration_id, m.is_extended_id) for m in got_all] == IDS * rounds
    # the rejected frames never reached the filtered socket: it counted only what it got, and no gaps
    assert st_f["rx_frames"] == len(accepted) * rounds and st_f["rx_filtered"] == 0 and st_f["rx_dropped"] == 0
    assert st_all["rx_frames"] == len(IDS) * rounds and st_all["rx_dropped"] == 0
    assert st_tx["tx_frames"] == len(IDS) * rounds and st_tx["tx_dropped"] == 0
    assert st_tx["tx_filtered"] == (len(IDS) - len(accepted)) * rounds and st_tx["peers_filtering"] == 1


def test_the_senders_match_is_python_cans(channel):
    rng = random.Random(26)
    for _ in range(400):
        filters = []
        for _ in range(rng.randrange(0, 4)):
            f = {"can_id": rng.randrange(1 << 29), "can_mask": rng.choice((0, 0x7FF, 0x1FFFFFFF, 0x700,
                                                                           rng.randrange(1 << 29)))}
            kind = rng.randrange(4)
            if kind < 3:
                f["extended"] = (False, True, None)[kind]  # None: python-can's != never lets it match
            filters.append(f)
        spec = normalize(filters)
        for _ in range(40):
            ext = rng.random() < 0.5
            arb = rng.randrange(1 << 29 if ext else 1 << 11)
            if filters and rng.random() < 0.3:
                arb = filters[0]["can_id"] & ((1 << 29) - 1 if ext else 0x7FF)
            assert matches(spec, arb, ext) == python_can_accepts(filters, arb, ext), (filters, arb, ext)
    # and end to end, through a bus's published file and the sender's routes
    with UnixDatagramBus(channel, can_filters=MIXED) as rx, UnixDatagramBus(channel) as tx:
        got, = send_all(tx, [rx], IDS, 3)
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [
        (a, e) for a, e in IDS if python_can_accepts(MIXED, a, e)] * 3


def test_filters_changed_at_run_time_are_honoured_from_one_rescan_interval_on(channel):
    with UnixDatagramBus(channel) as tx, UnixDatagramBus(channel) as rx:  # rx joins after tx: tx learns of it
        for filters in (STD, MIXED, None, [{"can_id": 0x2F1, "can_mask": 0x7FF}]):
            rx.set_filters(filters)
            before = rx.stats()["rx_frames"]
            time.sleep(2 * unixbus._RESCAN_S)  # the sender's next send looks at the directory again
            got, = send_all(tx, [rx], IDS, 4)
            accepted = [(a, e) for a, e in IDS if python_can_accepts(filters, a, e)]
            assert [(m.arbitration_id, m.is_extended_id) for m in got] == accepted * 4, filters
            st = rx.stats()
            assert st["rx_frames"] - before == len(accepted) * 4 and st["rx_filtered"] == 0, (filters, st)
        assert rx.stats()["rx_dropped"] == 0  # the frames a sender did not send are no gaps


def test_own_messages_pass_the_owns_filters_as_in_python_can(channel):
    with UnixDatagramBus(channel, receive_own_messages=True, can_filters=STD) as bus:
        for arb, ext in IDS:
            bus.send(can.Message(arbitration_id=arb, is_extended_id=ext))
        got = drain(bus, 0.05)
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(a, e) for a, e in IDS
                                                                   if python_can_accepts(STD, a, e)]


def test_a_stalled_filtered_peer_counts_only_what_its_filters_accept(channel):
    os.makedirs(channel, mode=0o700)
    hung = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # joins, publishes its filters, never reads
    hung.bind(os.path.join(channel, "1-0000beef.sock"))
    publish(Path(channel), "1-0000beef.sock", normalize(STD))
    try:
        with UnixDatagramBus(channel + "?tx_block_s=0.2") as tx:
            rounds = 20
            for r in range(rounds):
                for arb, ext in IDS:
                    tx.send(can.Message(arbitration_id=arb, is_extended_id=ext, data=[r]))
            st = tx.stats()
        hung.setblocking(False)
        queued = 0
        for _ in range(1000):
            try:
                dg = hung.recv(HEADER.size + 64)
            except BlockingIOError:
                break
            queued += HEADER.unpack_from(dg)[0] == FRAME
    finally:
        hung.close()
    accepted = sum(python_can_accepts(STD, a, e) for a, e in IDS) * rounds
    assert st["peers_stalled"] == ["1-0000beef.sock"]
    assert 0 < queued < accepted and st["tx_dropped_by_peer"] == {"1-0000beef.sock": accepted - queued}


def test_filter_files_leave_with_their_participant_and_with_a_crashed_ones_socket(channel):
    with UnixDatagramBus(channel, can_filters=STD) as a:
        flt = a.path[:-len(".sock")] + ".flt"
        assert os.path.exists(flt)
        a.set_filters(None)  # no filters: no file (every frame)
        assert not os.path.exists(flt)
        a.set_filters(STD)
        assert os.path.exists(flt)
    assert not os.path.exists(flt) and not os.path.exists(channel)  # the last one out removed the directory
    os.makedirs(channel, mode=0o700)
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # a crashed participant: socket file, nobody bound
    dead.bind(os.path.join(channel, "1-0000dead.sock"))
    dead.close()
    publish(Path(channel), "1-0000dead.sock", normalize(STD))
    with UnixDatagramBus(channel):
        assert [n for n in os.listdir(channel) if "dead" in n] == []  # its socket and its filters removed
    os.makedirs(channel, mode=0o700, exist_ok=True)
    publish(Path(channel), "1-0000f00d.sock", normalize(STD))  # a filter file left behind
    remove_channel(channel)
    assert not os.path.exists(channel)
