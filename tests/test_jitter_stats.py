"""plant_hil.jitter.stats: percentiles (nearest rank), misses, stddev, timing_report, histogram PNG;
plus the cyclictest output parser and the machine context."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu.rt.fixed_rate_loop import FixedRateLoop
from plant_hil.jitter import cyclictest, machine
from plant_hil.jitter.stats import histogram_bins, histogram_png, summarize, timing_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_known_percentiles_on_1_to_1000():
    rng = np.random.default_rng(1)
    values = rng.permutation(np.arange(1, 1001, dtype=np.int64))
    s = summarize(values, deadline_miss_threshold_ns=900)
    assert s["count"] == 1000
    assert (s["min_ns"], s["max_ns"]) == (1, 1000)
    assert s["mean_ns"] == pytest.approx(500.5)
    # population stddev of 1..N is sqrt((N^2 - 1) / 12)
    assert s["stddev_ns"] == pytest.approx(math.sqrt((1000**2 - 1) / 12))
    # nearest rank: x[ceil(p N)]
    assert s["p50_ns"] == 500
    assert s["p99_ns"] == 990
    assert s["p99_9_ns"] == 999
    assert s["p99_99_ns"] == 1000  # ceil(999.9) = 1000
    assert s["misses"] == 100  # 901..1000, strictly greater than 900
    assert s["miss_rate"] == pytest.approx(0.1)
    assert "nearest-rank" in s["percentile_method"]


def test_nearest_rank_is_not_interpolation():
    s = summarize(np.array([0, 10], dtype=np.int64))
    assert s["p50_ns"] == 0  # linear interpolation would give 5
    s = summarize(np.array([7, 3, 100, 5], dtype=np.int64))
    assert s["p50_ns"] == 5 and s["p99_ns"] == 100
    assert isinstance(s["p99_ns"], int)


def test_exact_rank_where_floats_would_round_wrong():
    # 99.9 % of 1000 in floats is 999.0000000000001 -> ceil 1000; the exact rank is 999.
    values = np.arange(1, 1001, dtype=np.int64) * 1000
    assert summarize(values)["p99_9_ns"] == 999_000


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(min_value=-10**12, max_value=10**12), min_size=1, max_size=400))
def test_matches_numpy_inverted_cdf(values):
    arr = np.array(values, dtype=np.int64)
    srt = np.sort(arr)
    n = arr.size
    s = summarize(arr)
    for key, num, den, q in (("p50_ns", 1, 2, 50), ("p99_ns", 99, 100, 99), ("p99_9_ns", 999, 1000, 99.9),
                             ("p99_99_ns", 9999, 10000, 99.99)):
        rank = -(-num * n // den)  # exact ceil(p N)
        assert s[key] == srt[rank - 1]
        if (num * n) % den:  # away from exact rank boundaries numpy's float q agrees
            assert s[key] == int(np.percentile(arr, q, method="inverted_cdf"))
    assert s["min_ns"] == arr.min() and s["max_ns"] == arr.max()
    assert s["stddev_ns"] == pytest.approx(float(np.std(arr.astype(np.float64))), rel=1e-9, abs=1e-3)


def test_empty_and_threshold_none():
    s = summarize(np.zeros(0, dtype=np.int64), deadline_miss_threshold_ns=5)
    assert s["count"] == 0 and s["p99_ns"] is None and s["misses"] == 0 and s["miss_rate"] is None
    s = summarize(np.array([1, 2, 3], dtype=np.int64))
    assert s["misses"] is None
    json.dumps(s)


def test_float_input_is_rejected():
    with pytest.raises(TypeError, match="integer nanoseconds"):
        summarize(np.array([1.5, 2.0]))


class _FakeClock:
    def __init__(self):
        self.now = 1_000_000_000

    def clock_ns(self):
        return self.now

    def sleep(self, s):
        self.now += round(s * 1e9) + 20_000


def test_timing_report_counts_misses_overruns_and_skips():
    fc = _FakeClock()
    loop = FixedRateLoop(1e-3, 100, clock_ns=fc.clock_ns, sleep_fn=fc.sleep)

    def cycle(k, d):
        fc.now += 2_600_000 if k == 10 else 100_000  # k=10 overruns, skipping slots 11 and 12
        return True

    rec = loop.run(cycle)
    rep = timing_report(rec, 1_000_000, miss_threshold_ns=15_000)
    assert rep["overruns"] == 1 and rep["skipped_cycles"] == 2
    assert rep["cycles"] == 98 and rep["deadlines"] == 100
    assert rep["late_cycles"] == 98  # every wake is 20 us late > 15 us
    assert rep["missed_deadlines"] == 100
    assert rep["miss_rate"] == pytest.approx(1.0)
    rep = timing_report(rec, 1_000_000, miss_threshold_ns=50_000)
    assert rep["late_cycles"] == 0 and rep["missed_deadlines"] == 2
    assert rep["miss_rate"] == pytest.approx(0.02)
    assert rep["lateness"]["p50_ns"] == 20_000
    assert rep["execution"]["max_ns"] == 2_600_000
    assert rep["period"]["count"] == 97 and rep["period"]["max_ns"] == 3_000_000
    assert rep["period_jitter"]["max_ns"] == 2_000_000
    json.dumps(rep)


def test_histogram_bins_1us_and_clipping():
    values = np.array([1_200, 1_800, 2_100, 5_999, 5_000_000], dtype=np.int64)
    h = histogram_bins(values, bin_width_ns=1000, max_bins=10)
    assert h["edges_ns"][0] == 1000 and h["edges_ns"][1] - h["edges_ns"][0] == 1000
    assert h["counts"].tolist()[:5] == [2, 1, 0, 0, 1]
    assert h["clipped"] == 1 and h["clip_edge_ns"] == 11_000
    assert h["counts"].sum() + h["clipped"] == values.size
    h = histogram_bins(values[:4], 1000, 10)
    assert h["clipped"] == 0 and h["clip_edge_ns"] is None and len(h["counts"]) == 5


def test_histogram_png_written(tmp_path):
    rng = np.random.default_rng(3)
    values = (rng.gamma(3.0, 10_000.0, size=5000)).astype(np.int64)
    values[:3] = [30_000_000, 45_000_000, 80_000_000]  # VM stalls: clipped tail
    path = histogram_png(values, tmp_path / "lat.png", "lateness 1 kHz")
    data = (tmp_path / "lat.png").read_bytes()
    assert str(path).endswith("lat.png")
    assert data[:8] == PNG_MAGIC and len(data) > 5000
    histogram_png(np.zeros(0, np.int64), tmp_path / "empty.png", "empty")
    assert (tmp_path / "empty.png").read_bytes()[:8] == PNG_MAGIC


def test_cyclictest_verbose_parser_and_command():
    out = (b"Max CPUs = 2\nOnline CPUs = 2\n# /dev/cpu_dma_latency set to 0us\nThread 0 Interval: 1500\n"
           b"       0:       0:   30871\n       0:       1:   21755\n       1:       0:   99999\n"
           b"       0:       2:   28978\n"
           b"T: 0 ( 3195) P:80 I:1000 C:      3 Min:  21755 Act:   28978 Avg:   27201 Max:   30871\n")
    np.testing.assert_array_equal(cyclictest.parse_verbose(out), [30871, 21755, 28978])
    cmd = cyclictest.build_command(1e-3, 500, "fifo", 80, cpu=1, lock_memory=True)
    assert cmd[:7] == ["cyclictest", "-q", "-v", "-N", "-i", "1000", "-l"]
    assert ["-p", "80", "--policy", "fifo"] == cmd[8:12] and "-m" in cmd and "--default-system" in cmd
    cmd = cyclictest.build_command(1e-3, 500, "fifo", 80, cpu=1, cpu_latency_us=0)
    assert "--latency=0" in cmd and "--default-system" not in cmd  # the same PM QoS request as our loop held
    with pytest.raises(ValueError):
        cyclictest.build_command(1e-3, 10, cpu_latency_us=-1)
    cmd = cyclictest.build_command(200e-6, 10, "other")
    assert cmd[cmd.index("-i") + 1] == "200" and cmd[cmd.index("-p") + 1] == "0" and "other" in cmd
    with pytest.raises(ValueError):
        cyclictest.build_command(1e-3, 10, "fifo", priority=0)


def test_cyclictest_missing_returns_reason():
    r = cyclictest.run_cyclictest(1e-3, 10, executable="no-such-cyclictest-binary")
    assert r.summary is None and "not found" in r.reason
    json.dumps(r.to_dict())


@pytest.mark.skipif(cyclictest.shutil.which("cyclictest") is None, reason="rt-tests not installed")
def test_cyclictest_runs_when_installed():
    r = cyclictest.run_cyclictest(1e-3, 50, "other", timeout_s=20)
    if r.reason and "scheduling policy" in r.reason:
        # rt-tests 2.4 checks for CAP_SYS_NICE even for --policy other: a refusal, reported, not a bug.
        assert r.summary is None and r.returncode != 0
        pytest.skip(f"cyclictest refused here: {r.reason}")
    assert r.reason is None, r.reason
    assert r.summary["count"] == 50
    assert r.summary["min_ns"] >= 0
    assert set(summarize(np.array([1], np.int64))) == set(r.summary)


def test_machine_context_is_json_and_has_the_keys():
    ctx = machine.machine_context()
    for key in ("kernel", "virtualisation", "cpu_count", "cpu_model", "loadavg_1_5_15", "clocksource",
                "timer_slack_ns", "python", "policy"):
        assert key in ctx
    assert ctx["cpu_count"] >= 1
    assert ctx["policy"]["source"] == "read back"
    json.dumps(ctx)

    class Rep:
        def to_dict(self):
            return {"policy": "SCHED_FIFO", "priority": 80}

    assert machine.machine_context(Rep())["policy"] == {"source": "RtReport", "policy": "SCHED_FIFO", "priority": 80}
