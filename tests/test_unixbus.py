"""The unixdgram bus (ecu.comms.unixbus): python-can plugin, CAN semantics, drops, crashes, permissions, load."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from ecu.comms import codec, dbc
from ecu.comms.bus import open_bus, resolve_bus_spec
from ecu.comms.unixbus import UnixDatagramBus
from ecu.comms.unixbus_dir import max_dgram_qlen
from plant_hil import data

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def channel(tmp_path):
    return str(tmp_path / "bus")


def frames(bus, timeout=0.2):
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
    return out


def test_plugin_is_registered_with_python_can(channel):
    assert "unixdgram" in can.VALID_INTERFACES
    with can.Bus(interface="unixdgram", channel=channel) as a, can.Bus(interface="unixdgram", channel=channel) as b:
        assert isinstance(a, UnixDatagramBus)
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"))
        m = b.recv(2.0)
    assert (m.arbitration_id, bytes(m.data), m.is_rx, m.channel) == (0x123, b"\x01\x02", True, channel)


def test_every_other_participant_gets_every_frame_in_send_order(channel):
    with UnixDatagramBus(channel) as a, UnixDatagramBus(channel) as b, UnixDatagramBus(channel) as c:
        for i in range(8):  # the receive queue holds max_dgram_qlen (10 by default) datagrams
            a.send(can.Message(arbitration_id=0x100 + i, is_extended_id=i % 2 == 1, data=[i] * (i % 9)))
        for rx in (b, c):
            got = frames(rx)
            assert [m.arbitration_id for m in got] == [0x100 + i for i in range(8)]
            assert [m.is_extended_id for m in got] == [i % 2 == 1 for i in range(8)]
            assert [bytes(m.data) for m in got] == [bytes([i] * (i % 9)) for i in range(8)]
        assert frames(a, 0.05) == []  # no own frames unless asked for


def test_refresh_peers_lists_a_joiner_before_the_first_frame(channel):
    """A participant that joined after ``a`` opened is among a's peers after ``refresh_peers()``, before a sends
    anything (its first send would otherwise list the directory then), and gets a's first frame."""
    with UnixDatagramBus(channel) as a, UnixDatagramBus(channel) as b:
        assert b._name not in a._peers
        a.refresh_peers()
        assert b._name in a._peers
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
        assert [m.arbitration_id for m in frames(b)] == [0x123]


def test_receive_own_messages_filters_and_send_timestamps(channel):
    with UnixDatagramBus(channel, receive_own_messages=True) as rig, \
            UnixDatagramBus(channel, can_filters=dbc.can_filters("BrakeCmd")) as plant:
        t0 = time.time()
        rig.send(codec.encode_wheel_speed(1, 1, 0, True, 0))
        rig.send(codec.encode_brake_cmd(1, False, 0, 0))
        t1 = time.time()
        own = frames(rig, 0.05)
        got = frames(plant)
    assert [m.arbitration_id for m in own] == [dbc.frame_id("WheelSpeed"), dbc.frame_id("BrakeCmd")]
    assert all(not m.is_rx for m in own)
    assert [m.arbitration_id for m in got] == [dbc.frame_id("BrakeCmd")]  # the filter, at the receiver
    assert got[0].timestamp == own[1].timestamp  # stamped once, at send
    assert t0 <= got[0].timestamp <= t1


def read_late(tx, rx, rounds=200):
    """What rx receives when it reads at last, with tx flushing its backlog between its reads (tx.recv(0): the
    sender's next receive); bounded."""
    got = []
    for _ in range(rounds):
        batch = frames(rx, 0.02)
        got += batch
        tx.recv(0.0)
        if not batch and not tx.stats().get("tx_backlog_waiting"):
            break
    return got


@pytest.mark.parametrize("backlog", [0, 50])
def test_full_receive_queue_drops_are_counted_on_both_sides(channel, backlog):
    with UnixDatagramBus(channel, tx_backlog=backlog) as tx, UnixDatagramBus(channel) as rx:
        n = 500
        for i in range(n):  # rx does not read meanwhile: its kernel queue and then tx's backlog overflow
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=i.to_bytes(2, "little")))
        got = read_late(tx, rx)
        tx.send(can.Message(arbitration_id=0x11, is_extended_id=False, data=b""))  # once there is room again
        got += frames(rx, 0.1)
        st_tx, st_rx = tx.stats(), rx.stats()
    assert len(got) < n  # something was dropped ...
    assert st_tx["tx_dropped"] > 0 and len(got) + st_tx["tx_dropped"] == n + 1  # ... and counted, never silently
    assert st_tx["tx_dropped"] == n - max_dgram_qlen() - backlog  # what neither the queue nor the backlog held
    assert st_tx["tx_backlog_overflowed"] == (st_tx["tx_dropped"] if backlog else 0)
    assert st_rx["rx_dropped"] == st_tx["tx_dropped"]  # the receiver sees the same gaps in the sequence numbers
    seq = [int.from_bytes(m.data, "little") for m in got if m.arbitration_id == 0x10]
    assert seq == list(range(max_dgram_qlen() + backlog))  # the first ones, in order


def test_a_receiver_that_reads_late_gets_every_frame_in_order(channel):
    """A full receive queue is no loss: the frame waits in the sender's backlog, as in a CAN controller's TX
    queue, and goes out at the sender's next send or receive, behind those that waited before it."""
    with UnixDatagramBus(channel) as tx, UnixDatagramBus(channel) as rx:
        n = 300
        for i in range(n):  # rx does not read meanwhile
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=i.to_bytes(2, "little")))
        got = read_late(tx, rx)
        st_tx, st_rx = tx.stats(), rx.stats()
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(n))
    assert st_tx["tx_dropped"] == 0 and st_rx["rx_dropped"] == 0
    assert st_tx["tx_backlog_queued"] == n - max_dgram_qlen() and st_tx["tx_backlog_peak"] == n - max_dgram_qlen()
    assert st_tx["tx_backlog_waiting"] == 0


def test_frames_sent_while_others_wait_go_behind_them(channel):
    """A periodic sender (one frame a cycle) and a receiver that reads only every 25 cycles, 40 times: every frame
    arrives, in send order, no gap; the flush is the sender's own send (no receive in between)."""
    with UnixDatagramBus(channel) as tx, UnixDatagramBus(channel) as rx:
        got, k = [], 0
        for _ in range(40):
            for _ in range(25):
                tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=k.to_bytes(2, "little")))
                k += 1
            while (m := rx.recv(0.0)) is not None:
                got.append(int.from_bytes(m.data, "little"))
        got += [int.from_bytes(m.data, "little") for m in read_late(tx, rx)]
        st_tx, st_rx = tx.stats(), rx.stats()
    assert got == list(range(k))
    assert st_tx["tx_dropped"] == 0 and st_rx["rx_dropped"] == 0 and st_tx["tx_backlog_queued"] > 0


def test_what_waits_for_a_receiver_that_leaves_is_counted(channel):
    with UnixDatagramBus(channel) as tx:
        rx = UnixDatagramBus(channel)
        for _ in range(30):
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"x"))
        assert tx.stats()["tx_backlog_waiting"] == 30 - max_dgram_qlen()
        rx.shutdown()  # leaves without reading
        deadline = time.monotonic() + 5
        while tx.peers() and time.monotonic() < deadline:  # tx notices at its next rescan
            time.sleep(0.03)
            tx.recv(0.0)
            tx.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""))
        st = tx.stats()
    assert not tx.peers()
    assert st["tx_backlog_waiting"] == 0 and st["tx_dropped"] == 30 - max_dgram_qlen()


def test_leaving_sender_closes_the_drop_count(channel):
    rx = UnixDatagramBus(channel)
    try:
        tx = UnixDatagramBus(channel, tx_backlog=0)
        for _i in range(100):
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"x"))
        dropped = tx.stats()["tx_dropped"]
        got = len(frames(rx, 0.05))  # reading makes room for the BYE
        tx.shutdown()
        frames(rx, 0.1)  # the BYE carries the last sequence number: trailing drops are counted too
        assert got + rx.stats()["rx_dropped"] == 100 and rx.stats()["rx_dropped"] == dropped
    finally:
        rx.shutdown()


_JOINER = """
import sys, time
from ecu.comms.unixbus import UnixDatagramBus
from ecu.comms.unixbus_dir import max_dgram_qlen
bus = UnixDatagramBus(sys.argv[1])
print("READY", flush=True)
time.sleep(60)
"""


def test_crashed_participant_is_cleaned_up_and_the_rest_go_on(channel):
    with UnixDatagramBus(channel) as a, UnixDatagramBus(channel) as b:
        p = subprocess.Popen([sys.executable, "-c", _JOINER, channel], stdout=subprocess.PIPE, text=True,
                             cwd=REPO)
        try:
            assert p.stdout.readline().strip() == "READY"
            a.send(can.Message(arbitration_id=1, is_extended_id=False, data=b"1"))
            assert len(a.peers()) == 2
            os.kill(p.pid, signal.SIGKILL)
            p.wait(10)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(10)
        stale = [n for n in os.listdir(channel) if n.startswith(f"{p.pid}-")]
        assert len(stale) == 1  # kill -9 left its socket file behind
        for i in range(3):
            a.send(can.Message(arbitration_id=2, is_extended_id=False, data=[i]))
        assert a.peers() == (os.path.basename(b.path),)
        assert not any(n.startswith(f"{p.pid}-") for n in os.listdir(channel))  # removed by the sender
        assert [bytes(m.data) for m in frames(b)] == [b"1", b"\x00", b"\x01", b"\x02"]


def test_a_joiner_removes_stale_sockets_it_finds(channel):
    with UnixDatagramBus(channel) as a:
        p = subprocess.Popen([sys.executable, "-c", _JOINER, channel], stdout=subprocess.PIPE, text=True, cwd=REPO)
        try:
            assert p.stdout.readline().strip() == "READY"
        finally:
            p.kill()
            p.wait(10)
        with UnixDatagramBus(channel) as b:  # greets everyone in the directory: the dead one refuses
            assert a.path.rsplit("/", 1)[1] in b.peers() and len(b.peers()) == 1
        assert not any(n.startswith(f"{p.pid}-") for n in os.listdir(channel))


def test_only_the_same_user_can_join(tmp_path):
    """Directory 0700 owned by the user; a bus refuses a directory others could enter or that is not ours."""
    d = tmp_path / "bus"
    with UnixDatagramBus(str(d)) as bus:
        assert (os.stat(d).st_mode & 0o777) == 0o700
        assert (os.stat(bus.path).st_mode & 0o777) == 0o600
    d.mkdir(exist_ok=True)
    os.chmod(d, 0o755)
    with pytest.raises(can.CanInitializationError, match="must be private"):
        UnixDatagramBus(str(d))
    os.chmod(d, 0o700)
    if os.getuid() != 0:
        return  # the cross-user cases need root to create a second user's process / directory
    os.chown(d, 65534, 65534)
    with pytest.raises(can.CanInitializationError, match="belongs to uid 65534"):
        UnixDatagramBus(str(d))
    os.chown(d, 0, 0)
    # Another (unprivileged) user's process can neither bind in the directory nor send to a socket in it.
    with UnixDatagramBus(str(d)) as bus:
        os.chmod(tmp_path, 0o755)
        probe = f"""
import os, socket, sys
os.setgroups([]); os.setgid(65534); os.setuid(65534)
s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
try:
    s.sendto(b"x" * 32, {bus.path!r}); print("SENT")
except PermissionError:
    print("DENIED-SEND")
try:
    s.bind({str(d / "intruder.sock")!r}); print("BOUND")
except PermissionError:
    print("DENIED-BIND")
"""
        out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=30)
        assert out.stdout.split() == ["DENIED-SEND", "DENIED-BIND"], out.stderr
        assert bus.recv(0.05) is None


def test_python_can_logger_works_on_it(channel):
    """`python -m can.logger -i unixdgram -c CHANNEL` from outside the project, unchanged."""
    log = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "unixdgram", "-c", channel],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd="/")
    try:
        with UnixDatagramBus(channel) as bus:
            deadline = time.monotonic() + 30
            while not bus.peers() and time.monotonic() < deadline:  # the logger has joined
                time.sleep(0.05)
                bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""))
            assert bus.peers(), "can.logger did not join the bus"
            time.sleep(0.2)
            bus.send(codec.encode_wheel_speed(110.0, 38.0, 1500.0, True, 3))
            time.sleep(0.5)
    finally:
        log.send_signal(signal.SIGINT)
        out, err = log.communicate(timeout=20)
    data = codec.encode_wheel_speed(110.0, 38.0, 1500.0, True, 3).data.hex(" ")
    line = [ln for ln in out.splitlines() if data in ln.lower()]
    assert line and " 0c0 " in line[0].lower(), (out, err)


def test_open_bus_default_and_generic_interfaces(tmp_path, monkeypatch):
    assert resolve_bus_spec(None, env={}, sys_class_net=tmp_path).interface == "unixdgram"
    ch = str(tmp_path / "b")
    monkeypatch.setenv("CAN_INTERFACE", "unixdgram")
    monkeypatch.setenv("CAN_CHANNEL", ch)
    monkeypatch.setenv("CAN_BITRATE", "500000")  # python-can's variable: passed through, ignored by unixdgram
    with open_bus() as a, open_bus(f"unixdgram:{ch}", bitrate=250000) as b:
        assert isinstance(a, UnixDatagramBus) and a.directory == Path(ch)
        a.send(codec.encode_brake_cmd(10.0, True, codec.EcuMode.ACTIVE, 1))
        assert codec.decode_brake_cmd(b.recv(2.0)).brake_torque_cmd_nm == 10.0


def test_python_can_config_file_names_the_bus(tmp_path):
    cfg = tmp_path / "can.conf"
    cfg.write_text(f"[default]\ninterface = unixdgram\nchannel = {tmp_path / 'cfgbus'}\nbitrate = 500000\n")
    spec = resolve_bus_spec(None, env={}, sys_class_net=tmp_path, config_file=str(cfg))
    assert (spec.interface, spec.channel) == ("unixdgram", str(tmp_path / "cfgbus"))
    assert "config file" in spec.source


@pytest.mark.parametrize("rx_queue", [0, 200])
def test_four_participants_under_load_account_for_every_frame(rx_queue):
    sys.path.insert(0, str(REPO / "bench"))
    try:
        import bus_load
    finally:
        sys.path.pop(0)
    res = bus_load.run(participants=4, rate=4000, seconds=1.5, drain_s=1.0, rx_queue=rx_queue)
    assert res["survivors"] == [0, 1, 2, 3]
    assert res["pairs"] == 12 and res["sent"] >= 12 * 1000
    assert res["problems"] == [], res["problems"]  # sent = received + counted drops for every pair
    assert res["sent"] == res["received"] + res["tx_dropped"] + res["rx_queue_dropped"]
    assert res["stderr_lines"] == {0: 0, 1: 0, 2: 0, 3: 0}


def test_a_full_user_space_queue_drops_are_counted_per_sender(channel):
    """rx_queue_size=N: the reader thread empties the kernel queue; frames beyond N waiting are dropped, counted
    for the sender they came from, so sent = received + sender-counted + receiver-counted drops."""
    with UnixDatagramBus(channel, rx_queue_size=5) as rx, UnixDatagramBus(channel, tx_block_s=1.0) as tx:
        n = 200
        for i in range(n):  # tx waits for room in rx's kernel queue: no EAGAIN drop; rx's own queue overflows
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=i.to_bytes(2, "little")))
        deadline = time.monotonic() + 10
        while rx.stats()["rx_frames"] < n and time.monotonic() < deadline:  # the reader thread has seen all
            time.sleep(0.01)
        got = frames(rx, 0.05)
        st_tx, st_rx = tx.stats(), rx.stats()
    assert st_tx["tx_dropped"] == 0 and len(got) == 5
    assert st_rx["rx_queue_dropped"] == n - 5 and st_rx["rx_dropped"] == n - 5 and st_rx["rx_gaps"] == 0
    assert st_rx["rx_queue_dropped_by_sender"] == {st_tx["id"]: n - 5}
    assert [int.from_bytes(m.data, "little") for m in got] == [0, 1, 2, 3, 4]  # the first ones, in order


def test_kill_9_of_a_participant_mid_run_leaves_the_others_running():
    sys.path.insert(0, str(REPO / "bench"))
    try:
        import bus_load
    finally:
        sys.path.pop(0)
    res = bus_load.run(participants=4, rate=2000, seconds=2.0, kill_one_at=0.8, drain_s=1.0)
    assert res["killed"] == 3 and res["survivors"] == [0, 1, 2]
    for r in res["reports"].values():
        assert r["sent"] >= 900  # kept sending at its rate (500/s for 2 s) after the kill
        assert r["peers_at_end"] == 2 and r["stats"]["peers_removed"] >= 1
    assert res["problems"] == [], res["problems"]  # incl. the killed one's socket file removed
    assert res["stderr_lines"] == {0: 0, 1: 0, 2: 0, 3: 0}  # the fan-out to the dead peer went on quietly
    for got in res["from_killed"].values():  # its frames until the kill: received or counted, none missing
        assert got["received"] > 0
        assert got["received"] + got["gaps"] + got["rx_queue_dropped"] == got["last_counter"] + 1
    json.dumps(res)  # the report is plain data


def test_lockstep_on_the_default_bus_equals_offline(repo, tmp_path, paper_scenario):
    """Two processes (plus the recorder) on a private unixdgram bus: bit-identical to the offline DbcLink run."""
    from plant_hil.runs.dbc_link import DbcLink
    from plant_hil.runs.offline import simulate
    from plant_hil.runs.runner import RunOptions, run

    off = simulate(paper_scenario, "acm", link=DbcLink()).summary
    s = run(RunOptions(scenario_path=data.folder("scenario") / "paper.toml", out=tmp_path / "run", mode="lockstep",
                       figures=False, progress=False))
    assert s["bus"] == "unixdgram"
    for key in ("iae", "stop_distance_m", "stop_time_s"):
        assert abs(s[key] - off[key]) <= 1e-9 * max(1.0, abs(off[key])), key
    assert [j for _, j in s["switches"]] == [j for _, j in off["switches"]]
    assert s["fallback_periods"] == 0
    # the recorder (a third participant, reader thread + large queue) logged every control frame
    counts: dict = {}
    for msg in can.LogReader(str(tmp_path / "run" / "bus.log")):
        res = codec.decode(msg)
        assert not isinstance(res, codec.RejectReason), (msg, res)
        counts[type(res).__name__] = counts.get(type(res).__name__, 0) + 1
    assert counts["WheelSpeed"] == counts["BrakeCmd"] == s["steps"]
    assert "0 dropped" in (tmp_path / "run" / "recorder.stderr.log").read_text()


def test_tx_block_s_waits_for_room_instead_of_dropping(channel):
    """Lockstep runs open the bus with ?tx_block_s=S: a full receive queue makes the sender wait, bounded."""
    import threading

    with UnixDatagramBus(channel + "?tx_block_s=2") as tx, UnixDatagramBus(channel) as rx:
        got = []

        def slow_reader():
            deadline = time.monotonic() + 20
            while len(got) < 200 and time.monotonic() < deadline:
                m = rx.recv(0.5)
                if m is not None:
                    got.append(int.from_bytes(m.data, "little"))
                    time.sleep(0.0005)

        th = threading.Thread(target=slow_reader)
        th.start()
        for i in range(200):
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=i.to_bytes(2, "little")))
        th.join(30)
        st = tx.stats()
    assert got == list(range(200))
    assert st["tx_dropped"] == 0 and st["tx_waited"] > 0
    with pytest.raises(ValueError, match="unknown channel option"):
        UnixDatagramBus(channel + "?bogus=1")


def test_python_can_player_works_on_it(channel, tmp_path):
    """`python -m can.player -i unixdgram -c CHANNEL log` replays into the bus, unchanged."""
    log = tmp_path / "in.log"
    sent = [codec.encode_wheel_speed(50.0 + i, 20.0, 800.0, True, i) for i in range(5)]
    w = can.CanutilsLogWriter(log, channel="can0")
    for i, m in enumerate(sent):
        m.timestamp = 1000.0 + 0.001 * i
        w.on_message_received(m)
    w.stop()
    with UnixDatagramBus(channel) as rx:
        out = subprocess.run([sys.executable, "-m", "can.player", "-i", "unixdgram", "-c", channel, str(log)],
                             capture_output=True, text=True, timeout=60, cwd="/")
        assert out.returncode == 0, out.stderr
        got = frames(rx, 0.5)
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]


def test_generic_python_can_path_opens_interfaces_by_name(tmp_path, monkeypatch):
    """Interfaces without a special case here go through can.Bus and python-can's configuration."""
    import uuid

    from ecu.comms import bus as busmod

    ch = str(tmp_path / "g")
    monkeypatch.setenv("CAN_BITRATE", "250000")
    a = busmod._open_generic(busmod.BusSpec("unixdgram", ch), False, None, {})  # the plugin, by its name
    b = busmod._open_generic(busmod.BusSpec("unixdgram", ch), False, dbc.can_filters("BrakeCmd"), {})
    name = f"g-{uuid.uuid4().hex[:8]}"
    v1 = busmod._open_generic(busmod.BusSpec("virtual", name), False, None, {"bitrate": 500000})
    v2 = busmod._open_generic(busmod.BusSpec("virtual", name), False, None, {})
    try:
        a.send(codec.encode_brake_cmd(5.0, True, codec.EcuMode.ACTIVE, 2))
        assert codec.decode_brake_cmd(b.recv(2.0)).brake_torque_cmd_nm == 5.0
        v1.send(codec.encode_wheel_speed(1, 1, 0, True, 0))
        assert v2.recv(2.0).arbitration_id == dbc.frame_id("WheelSpeed")
    finally:
        for x in (a, b, v1, v2):
            x.shutdown()
    # an adapter whose driver is not installed here: a clear error naming the bus, whatever the driver raised
    for spec in ("pcan:PCAN_USBBUS1", "kvaser:0"):
        with pytest.raises(can.CanInitializationError, match=spec.split(":")[0]):
            open_bus(spec)


def test_a_polling_reader_gets_every_frame_in_order(channel):
    """rx_poll_s: the reader thread empties its socket every poll instead of waiting on it; a burst longer than
    the socket queue between two polls waits in the sender's backlog, and every frame arrives, in order."""
    with UnixDatagramBus(channel, rx_queue_size=1000, rx_poll_s=0.01) as rx, UnixDatagramBus(channel) as tx:
        n, got = 200, []
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=i.to_bytes(2, "little")))
            if i % 50 == 49:
                time.sleep(0.03)  # a few polls: the reader takes what the queue holds, tx's next send the rest
        deadline = time.monotonic() + 10
        while len(got) < n and time.monotonic() < deadline:
            tx.recv(0.0)  # the sender's receive flushes its backlog as the reader makes room
            got += [int.from_bytes(m.data, "little") for m in frames(rx, 0.02)]
        st_tx, st_rx = tx.stats(), rx.stats()
    assert got == list(range(n))
    assert st_tx["tx_backlog_queued"] > 0 and st_tx["tx_dropped"] == 0 and st_rx["rx_dropped"] == 0
    assert rx.rx_poll_s == 0.01


def test_channel_options_name_the_backlog_and_the_poll(channel):
    with UnixDatagramBus(channel + "?tx_backlog=7&rx_queue_size=10&rx_poll_s=0.002") as bus:
        st = bus.stats()
        assert st["tx_backlog_frames"] == 7 and bus.rx_poll_s == 0.002
    with pytest.raises(ValueError, match="tx_backlog"):
        UnixDatagramBus(channel, tx_backlog=-1)


def test_backlog_flushed_by_a_receiving_thread_keeps_order(channel):
    """A master sends from one thread and receives in another (pyxcp): both flush the backlog; under one lock,
    so that no frame is sent twice, skipped or reordered."""
    import threading

    with UnixDatagramBus(channel) as tx, UnixDatagramBus(channel) as rx:
        done = threading.Event()

        def receiving() -> None:
            for _ in range(20_000):  # bounded: the sender is done long before
                if done.is_set():
                    return
                tx.recv(0.0005)

        t = threading.Thread(target=receiving)
        t.start()
        n, got = 600, []
        try:
            for i in range(n):
                tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=i.to_bytes(2, "little")))
                if i % 20 == 0:  # rx reads now and then: the queue fills and empties
                    got += [int.from_bytes(m.data, "little") for m in frames(rx, 0.0)]
        finally:
            done.set()
            t.join(10)
        got += [int.from_bytes(m.data, "little") for m in read_late(tx, rx)]
        st_tx, st_rx = tx.stats(), rx.stats()
    assert got == list(range(n))
    assert st_tx["tx_dropped"] == 0 and st_rx["rx_dropped"] == 0 and st_tx["tx_backlog_queued"] > 0
