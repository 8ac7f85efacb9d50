"""One run or test rig at a time on a SocketCAN link: a second one is refused naming the holder, before anything
starts; the claim goes with its holder (released on close, freed by the kernel when the holder is killed).

No SocketCAN interface is needed: the claim is on the link's name, taken before any node opens the bus."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from plant_hil.cli.main import main
from plant_hil.runs.bus_claim import BusInUse, claim_bus, shared_link
from plant_hil.testing.bus_host import BusHost

HOLDER = ("import sys, time; from plant_hil.runs.bus_claim import claim_bus\n"
          "c = claim_bus(sys.argv[1], 'holder')\n"
          "print('held', flush=True)\n"
          "time.sleep(120)\n")


@pytest.fixture
def link():
    """A link name no other test or session uses (the claim is machine-wide per network namespace)."""
    return f"socketcan:t{os.getpid() % 100000}{os.urandom(2).hex()}"


@pytest.fixture
def held(link):
    p = subprocess.Popen([sys.executable, "-c", HOLDER, link], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held", "the holder did not claim the link"
        yield link, p
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
        p.stdout.close()


@pytest.mark.parametrize("spec", ["unixdgram", "unixdgram:shared", "virtual:abs", "remote:ws://127.0.0.1:1"])
def test_buses_a_run_has_to_itself_or_shares_on_purpose_need_no_claim(spec):
    assert shared_link(spec) is None and claim_bus(spec) is None


def test_a_second_claim_is_refused_naming_the_holder_and_freed_on_release(link):
    assert shared_link(link.replace("socketcan:", "socketcan:")) == link
    first = claim_bus(link)
    assert first is not None and first.held
    with pytest.raises(BusInUse, match=rf"{link}: in use by another run or test rig, pid {os.getpid()} "):
        claim_bus(link)
    first.release()
    assert not first.held
    with claim_bus(link) as again:  # free again once released
        assert again is not None and again.held


def test_a_killed_holders_claim_is_freed_by_the_kernel(held):
    link, p = held
    with pytest.raises(BusInUse, match=rf"pid {p.pid} \(.*bus_claim"):
        claim_bus(link)
    p.send_signal(signal.SIGKILL)
    p.wait()
    deadline = time.monotonic() + 10
    while True:  # the name is freed as the killed process's sockets close
        try:
            claim = claim_bus(link)
            break
        except BusInUse:
            assert time.monotonic() < deadline, "a killed holder's claim was not freed"
            time.sleep(0.01)
    assert claim is not None
    claim.release()


def test_a_second_test_rig_on_the_link_is_refused_while_the_first_runs(link):
    with BusHost(link) as host, BusHost(link) as other:
        host.acquire()  # what Rig.start does
        assert host.claim is not None and host.claim.held
        with pytest.raises(BusInUse, match="give this test rig a link of its own"):
            other.acquire()
        host.acquire()  # a second rig on the same host (one after another in a session) shares its claim
        host.release()
        assert host.claim is not None and host.claim.held
        host.release()  # the last rig stopped: a run or another host may take the link between tests
        assert host.claim is None
        other.acquire()
        assert other.claim is not None and other.claim.held
    assert other.claim is None  # closed: freed


def test_a_run_on_a_link_in_use_is_refused_before_anything_starts(held, tmp_path, capsys):
    link, p = held
    out = tmp_path / "out"
    assert main(["run", "paper", "--lockstep", "--bus", link, "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"{link}: in use by another run or test rig, pid {p.pid}" in err, err
    assert not (out / "ecu").exists() and not (out / "vehicle").exists()


def test_a_rig_on_a_link_in_use_fails_to_start_naming_the_holder(held, tmp_path):
    from plant_hil.testing.rig import Rig, RigConfig

    link, p = held
    rig = Rig(RigConfig("paper", bus=link), workdir=tmp_path / "rig")
    with pytest.raises(BusInUse, match=rf"{link}: in use by another run or test rig, pid {p.pid}"):
        rig.start()
    assert rig.closed and not (tmp_path / "rig" / "ecu").exists()
