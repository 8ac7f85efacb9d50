"""Load test of the unixdgram bus: N participants (processes) each sending at rate/N frames/s for S seconds,
every one receiving everything; optionally kill -9 one of them mid-run.

    .venv/bin/python bench/bus_load.py [--participants 4] [--rate 30000] [--seconds 10] [--kill-one-at 5]

Accounting per (sender, receiver) pair: sent = received + drops counted by the sender (full receive queue), and
the receiver's own gap count (sequence numbers) must not exceed it. Prints one line per participant and the
verdict; exit 1 if anything is unexplained. Bounded: every participant stops after seconds + drain; the parent
kills whatever is left after a deadline.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))


END_ID = 0x7FF  # a participant's "done sending" marker


def participant(channel: str, index: int, rate: float, seconds: float, drain_s: float, start_at: float) -> int:
    import can

    from ecu.comms.unixbus import UnixDatagramBus

    bus = UnixDatagramBus(channel=channel)
    print(json.dumps({"ready": index, "name": os.path.basename(bus.path), "id": bus.stats()["id"]}), flush=True)
    recv_from: dict[int, int] = {}
    # The start time comes on stdin once every participant is on the bus (a fixed start time would let the
    # first ones send while a slow starter has not joined yet: frames addressed to nobody, counted as sent).
    start_at = float(sys.stdin.readline())
    while time.time() < start_at:  # everyone joined: start together (a faster clock may start a little early)
        m = bus.recv(min(0.01, max(0.0, start_at - time.time())))
        if m is not None:
            recv_from[m.data[0]] = recv_from.get(m.data[0], 0) + 1
    period = 1.0 / rate
    ends: set[int] = set()  # who has finished sending
    msg = can.Message(arbitration_id=0x100 + index, is_extended_id=False, data=bytearray(8))
    mono = time.monotonic
    t0 = mono()
    end = t0 + seconds
    next_send = t0
    sent = 0
    while True:
        now = mono()
        if now >= end:
            break
        if now >= next_send:
            msg.data[0] = index
            msg.data[1:5] = sent.to_bytes(4, "little")
            bus.send(msg)
            sent += 1
            next_send += period
            if next_send < now - 0.05:  # more than 50 ms behind: do not burst to catch up
                next_send = now
            continue
        m = bus.recv(min(next_send - now, 0.005))
        if m is not None:
            if m.arbitration_id == END_ID:
                ends.add(m.data[0])
            else:
                recv_from[m.data[0]] = recv_from.get(m.data[0], 0) + 1
    # Done sending: say so (waiting for room, so that the marker is not dropped), then read on until every
    # live peer has said so too: no receiver leaves while others still send to it (their frames would be
    # neither received nor dropped, just addressed to nobody).
    frame_drops = dict(bus.stats()["tx_dropped_by_peer"])  # drops of data frames (the accounting)
    bus.tx_block_s = 0.5
    for _ in range(20):  # repeat until no peer's queue refused the marker (receivers keep a set)
        before = dict(bus.tx_dropped)
        bus.send(can.Message(arbitration_id=END_ID, is_extended_id=False, data=[index]))
        if dict(bus.tx_dropped) == before:
            break
    t_min = mono() + drain_s
    t_end = mono() + drain_s + 20.0
    while (now := mono()) < t_end and (now < t_min or len(ends) < len(bus.peers())):
        m = bus.recv(0.05)
        if m is None:
            continue
        if m.arbitration_id == END_ID:
            ends.add(m.data[0])
        else:
            recv_from[m.data[0]] = recv_from.get(m.data[0], 0) + 1
    st = bus.stats()
    end_drops = {k: v - frame_drops.get(k, 0) for k, v in st["tx_dropped_by_peer"].items()
                 if v != frame_drops.get(k, 0)}
    st["tx_dropped_by_peer"] = frame_drops
    print(json.dumps({"index": index, "sent": sent, "end_drops": end_drops, "recv_from": recv_from, "stats": st,
                      "peers_at_end": len(bus.peers()), "ends_seen": sorted(ends), "t_send_end": end,
                      "t_left": mono(), "peer_names": sorted(bus.peers())}), flush=True)
    bus.shutdown()
    return 0


def run(participants: int, rate: float, seconds: float, kill_one_at: float | None = None,
        drain_s: float = 1.5, channel_dir: Path | None = None) -> dict:
    """Run the load test; returns per participant reports and the accounting verdict."""
    own_tmp = None
    if channel_dir is None:
        own_tmp = tempfile.TemporaryDirectory()
        channel_dir = Path(own_tmp.name) / "bus"
    channel = str(channel_dir)
    procs = []
    try:
        for i in range(participants):
            procs.append(subprocess.Popen(
                [sys.executable, __file__, "--participant", channel, str(i), str(rate / participants),
                 str(seconds), str(drain_s), "0"],
                stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True))
        ready = {}
        for i, p in enumerate(procs):
            line = p.stdout.readline()
            ready[i] = json.loads(line)
        start_at = time.time() + 0.3  # everyone has joined: HELLOs are out
        for p in procs:
            p.stdin.write(f"{start_at}\n")
            p.stdin.flush()
        killed = None
        if kill_one_at is not None:
            time.sleep(max(0.0, start_at + kill_one_at - time.time()))
            killed = participants - 1
            os.kill(procs[killed].pid, signal.SIGKILL)
        deadline = time.monotonic() + seconds + drain_s + 50 + 0.3 * participants
        reports = {}
        for i, p in enumerate(procs):
            if i == killed:
                p.wait(10)
                continue
            line = ""
            while time.monotonic() < deadline:
                line = p.stdout.readline()
                if not line or line.startswith("{\"index\""):
                    break
            if line:
                reports[i] = json.loads(line)
            p.wait(max(1.0, deadline - time.monotonic()))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)
        if own_tmp is not None:
            own_tmp.cleanup()
    # accounting
    name_of = {i: r["name"] for i, r in ready.items()}
    id_of = {i: r["id"] for i, r in ready.items()}
    problems = []
    pairs = 0
    total_sent = total_recv = total_drop = 0
    for s, rs in reports.items():
        for r, rr in reports.items():
            if s == r:
                continue
            pairs += 1
            got = rr["recv_from"].get(str(s), 0)
            dropped = rs["stats"]["tx_dropped_by_peer"].get(name_of[r], 0)
            end_drops = rs.get("end_drops", {}).get(name_of[r], 0)  # repeated end markers: gaps, not frames
            gaps = rr["stats"]["rx_dropped_by_sender"].get(id_of[s], 0) - end_drops
            total_sent += rs["sent"]
            total_recv += got
            total_drop += dropped
            if rs["sent"] != got + dropped or gaps > dropped:
                problems.append(f"{s}->{r}: sent {rs['sent']} received {got} sender-counted drops {dropped} "
                                f"receiver-counted gaps {gaps}")
    return {"participants": participants, "rate_fps": rate, "seconds": seconds, "killed": killed,
            "reports": reports, "pairs": pairs, "sent": total_sent, "received": total_recv, "dropped": total_drop,
            "problems": problems, "survivors": sorted(reports)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--participants", type=int, default=4)
    p.add_argument("--rate", type=float, default=30000.0, help="frames/s summed over all senders")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--kill-one-at", type=float, default=None, help="SIGKILL the last participant after this many s")
    p.add_argument("--participant", nargs=6, help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.participant:
        ch, i, rate, sec, drain, start = ns.participant
        return participant(ch, int(i), float(rate), float(sec), float(drain), float(start))
    print(f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; {ns.participants} participants, "
          f"{ns.rate:g} frames/s in total for {ns.seconds:g} s" + (f", kill -9 one at {ns.kill_one_at} s"
                                                                   if ns.kill_one_at is not None else ""))
    res = run(ns.participants, ns.rate, ns.seconds, ns.kill_one_at)
    for i, r in sorted(res["reports"].items()):
        st = r["stats"]
        print(f"  participant {i}: sent {r['sent']} ({r['sent'] / ns.seconds:.0f}/s), received "
              f"{sum(r['recv_from'].values())}, tx drops {st['tx_dropped']}, rx gaps {st['rx_gaps']}, "
              f"peers at end {r['peers_at_end']}, peers removed {st['peers_removed']}")
    if res["killed"] is not None:
        print(f"  participant {res['killed']}: killed with SIGKILL; survivors {res['survivors']}")
    print(f"pairs {res['pairs']}: sent {res['sent']} = received {res['received']} + counted drops "
          f"{res['dropped']} ({100 * res['dropped'] / max(1, res['sent']):.2f} %); unexplained: "
          f"{len(res['problems'])}")
    for line in res["problems"]:
        print("  " + line)
    return 1 if res["problems"] else 0


if __name__ == "__main__":
    sys.exit(main())
