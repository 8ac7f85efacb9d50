"""The paper's Table 1 and Figs. 6/8 on scenarios/paper.toml, offline."""

from __future__ import annotations

import numpy as np

from plant_hil.cli.compare import performance_index
from plant_hil.offline import simulate


def test_acm_beats_acs_by_half(paper_runs):
    pi = performance_index(paper_runs["acs"].summary["iae"], paper_runs["acm"].summary["iae"])
    assert pi >= 50.0, pi


def test_switching_near_1s_and_4s(paper_runs):
    times = [t for t, _ in paper_runs["acm"].summary["switches"]]
    assert any(1.0 <= t <= 1.2 for t in times)
    assert any(4.0 <= t <= 4.2 for t in times)
    assert all((1.0 <= t <= 1.2) or (4.0 <= t <= 4.2) for t in times), times
    # after the ice patch starts, the low-friction model is chosen; after it ends, a high one
    first_ice = [j for t, j in paper_runs["acm"].summary["switches"] if t < 2.0]
    assert first_ice[-1] == 1
    back = [j for t, j in paper_runs["acm"].summary["switches"] if t > 4.0]
    assert back[-1] >= 3


def test_mu_hat_follows_the_road(paper_runs):
    tr = paper_runs["acm"].trace
    t = tr["time_s"]
    settled = ((t > 1.3) & (t < 3.99)) | ((t > 5.0) & (t < 6.5))
    err = np.abs(tr["mu_hat"][settled] - tr["mu_true"][settled])
    assert err.max() < 0.06, err.max()
    # ACS follows too, but slowly (paper Fig. 4): still far off 0.5 s after the change
    acs = paper_runs["acs"].trace
    k = np.searchsorted(acs["time_s"], 1.5)
    assert abs(acs["mu_hat"][k] - acs["mu_true"][k]) > 0.2


def test_run_is_deterministic(paper_scenario):
    a = simulate(paper_scenario, "acm")
    b = simulate(paper_scenario, "acm")
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
    assert a.switch_events == b.switch_events


def test_noisy_sensor_run_is_deterministic(repo):
    from plant_hil.scenario import load_scenario

    sc = load_scenario(repo / "scenarios" / "paper_sensor.toml")
    a = simulate(sc, "acm").trace
    b = simulate(sc, "acm").trace
    assert np.array_equal(a["wheel_speed_radps"], b["wheel_speed_radps"])
    assert np.array_equal(a["slip_ecu"], b["slip_ecu"])
    assert not np.array_equal(a["slip_ecu"], a["slip"]), "the sensor model must do something"


def test_torque_is_bounded_and_never_negative(paper_runs):
    for res in paper_runs.values():
        tq = res.trace["torque_cmd_nm"]
        assert tq.min() >= 0.0 and tq.max() <= 2000.0
        assert res.trace["torque_applied_nm"].min() >= 0.0


def test_plant_substeps_converge(paper_scenario):
    import dataclasses

    fine = dataclasses.replace(paper_scenario, run=dataclasses.replace(paper_scenario.run, plant_substeps=64))
    a = simulate(paper_scenario, "acm").summary
    b = simulate(fine, "acm").summary
    assert abs(a["iae"] - b["iae"]) / b["iae"] < 0.05, (a["iae"], b["iae"])
    assert abs(a["stop_distance_m"] - b["stop_distance_m"]) < 0.5
