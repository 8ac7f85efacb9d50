"""ecu.rt.rt_options: refusals are reported (never raised), grants are undone by restore()."""

from __future__ import annotations

import errno
import gc
import json
import os
import struct

import pytest

from ecu.rt import rt_options as rto


def _policy():
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def test_invalid_priority_and_cpu_are_refused_with_errno_text_not_raised():
    before_policy, before_aff = _policy(), os.sched_getaffinity(0)
    rep = rto.apply_rt_options(cpu=100_000, fifo_priority=1000, lock_memory=False, freeze_gc=False)
    assert rep.fifo.requested and not rep.fifo.granted and rep.fifo.refused
    assert rep.fifo.error.startswith("EINVAL:") and "Invalid argument" in rep.fifo.error
    assert rep.affinity.refused and rep.affinity.error.startswith("EINVAL:")
    assert not rep.mlockall.requested and not rep.gc_freeze.requested
    assert not rep.all_granted
    assert _policy() == before_policy and os.sched_getaffinity(0) == before_aff
    d = rep.to_dict()
    json.dumps(d)
    assert d["options"]["sched_fifo"] == {"requested": True, "granted": False, "value": 1000,
                                          "error": rep.fifo.error}


def test_permission_refusals_reported(monkeypatch):
    def eperm(*_a, **_k):
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(rto.os, "sched_setscheduler", eperm)
    monkeypatch.setattr(rto.os, "sched_setaffinity", eperm)
    monkeypatch.setattr(rto, "_mlockall", lambda flags: errno.ENOMEM)
    rep = rto.apply_rt_options(cpu=0, fifo_priority=80, lock_memory=True, freeze_gc=False)
    try:
        assert rep.fifo.error == f"EPERM: {os.strerror(errno.EPERM)}"
        assert rep.affinity.error.startswith("EPERM:")
        assert rep.mlockall.refused and rep.mlockall.error == f"ENOMEM: {os.strerror(errno.ENOMEM)}"
        assert rep.mlockall.value == rto.MCL_CURRENT | rto.MCL_FUTURE
        assert rep.policy == "SCHED_OTHER"
        # restore() must not try to undo what was refused
        calls = []
        monkeypatch.setattr(rto, "_munlockall", lambda: calls.append("munlockall") or 0)
        assert rto.restore(rep) == {}
        assert calls == []
    finally:
        rto.restore(rep)


def test_missing_libc_symbol_reported(monkeypatch):
    def no_libc(flags):
        raise AttributeError("undefined symbol: mlockall")

    monkeypatch.setattr(rto, "_mlockall", no_libc)
    rep = rto.apply_rt_options(None, None, lock_memory=True, freeze_gc=False)
    assert rep.mlockall.refused and "mlockall" in rep.mlockall.error


def test_gc_freeze_and_restore():
    assert gc.isenabled()
    with rto.rt_options(freeze_gc=True) as rep:
        assert rep.gc_freeze.granted
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_real_fifo_affinity_mlock_granted_or_refused_then_restored():
    """Root gets all of them, an unprivileged runner gets refusals: both must report and restore."""
    before_policy, before_aff = _policy(), os.sched_getaffinity(0)
    cpu = min(before_aff)
    with rto.rt_options(cpu=cpu, fifo_priority=1, lock_memory=True, freeze_gc=True) as rep:
        for outcome in (rep.affinity, rep.fifo, rep.mlockall, rep.gc_freeze):
            assert outcome.requested
            assert outcome.granted == (outcome.error is None)
        if rep.fifo.granted:
            assert rep.policy == "SCHED_FIFO" and rep.priority == 1
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        else:
            assert rep.fifo.error.startswith("EPERM")
        if rep.affinity.granted:
            assert os.sched_getaffinity(0) == {cpu} and rep.cpus == (cpu,)
        json.dumps(rep.to_dict())
    assert _policy() == before_policy
    assert os.sched_getaffinity(0) == before_aff
    assert gc.isenabled()


def test_restore_after_exception_in_context():
    before = _policy()
    with pytest.raises(RuntimeError):
        with rto.rt_options(fifo_priority=1, freeze_gc=True):
            raise RuntimeError("boom")
    assert _policy() == before and gc.isenabled()


def test_cpu_latency_request_is_written_as_s32_and_held_until_restore(tmp_path, monkeypatch):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(rto, "PM_QOS_PATH", str(dev))
    rep = rto.apply_rt_options(None, None, lock_memory=False, freeze_gc=False, cpu_latency_us=7)
    assert rep.cpu_latency == rto.OptionOutcome(True, True, 7) and rep.all_granted
    assert dev.read_bytes() == struct.pack("=i", 7)  # what the PM QoS device takes: a native s32, in us
    fd = rep.pm_qos_fd
    os.fstat(fd)  # the request lasts while this descriptor is open
    assert rep.to_dict()["options"]["cpu_dma_latency"]["granted"]
    assert rto.restore(rep) == {"cpu_dma_latency": None}
    with pytest.raises(OSError):
        os.fstat(fd)
    assert rto.restore(rep) == {}  # once: a second restore must not close a descriptor reused since


def test_cpu_latency_refusals_reported(tmp_path, monkeypatch):
    monkeypatch.setattr(rto, "PM_QOS_PATH", str(tmp_path / "absent"))
    rep = rto.apply_rt_options(None, None, lock_memory=False, freeze_gc=False, cpu_latency_us=0)
    assert rep.cpu_latency.refused and rep.cpu_latency.error.startswith("ENOENT:") and not rep.all_granted
    assert rep.pm_qos_fd is None and rto.restore(rep) == {}
    out, fd = rto.request_cpu_latency(-1)
    assert out.refused and "ValueError" in out.error and fd is None
    assert not rto.apply_rt_options(None, None, False, False).cpu_latency.requested


def _system_cpu_latency_us() -> int:
    fd = os.open(rto.PM_QOS_PATH, os.O_RDONLY)
    try:
        return struct.unpack("=i", os.read(fd, 4))[0]
    finally:
        os.close(fd)


@pytest.mark.skipif(not os.access(rto.PM_QOS_PATH, os.W_OK), reason="no writable /dev/cpu_dma_latency here")
def test_real_cpu_latency_request_is_the_systems_until_released():
    """Reading the device gives the kernel's effective request (the strictest of all holders)."""
    before = _system_cpu_latency_us()
    if before == 0:
        pytest.skip("another process holds a 0 us request: ours could not be seen")
    out, fd = rto.request_cpu_latency(0)
    try:
        assert out.granted and _system_cpu_latency_us() == 0
    finally:
        rto.release_cpu_latency(fd)
    assert _system_cpu_latency_us() == before
