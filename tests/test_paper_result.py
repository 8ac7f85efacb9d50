"""The paper's Table 1 and Figs. 6/8 on the packaged paper scenario, offline."""

from __future__ import annotations

import numpy as np

from plant_hil import data
from plant_hil.cli.compare import performance_index
from plant_hil.runs.offline import simulate


def test_acm_beats_acs_table1(paper_runs):
    """Table 1: the paper reports PI 58 %; the issue-11 target is 85 % (79.6 % before the data tests)."""
    pi = performance_index(paper_runs["acs"].summary["iae"], paper_runs["acm"].summary["iae"])
    assert pi >= 85.0, pi


def test_one_switch_per_road_change_as_in_fig8(paper_runs):
    """Fig. 8: two switches, "around 1 second and 4 second, as expected": to the 0.2 model after 1 s, to the
    0.9 model after 4 s (the 0.7 -> 0.9 switch must be able to fire), nothing else."""
    sw = paper_runs["acm"].summary["switches"]
    assert [j for _, j in sw] == [1, 4], sw
    assert 1.0 < sw[0][0] < 1.1 and 4.0 < sw[1][0] < 4.1, sw


def test_mu_hat_follows_the_road(paper_runs):
    """mu-hat within 0.03 of the road from 100 ms after each change to the end of the segment."""
    tr = paper_runs["acm"].trace
    t = tr["time_s"]
    for a, b in ((1.1, 3.999), (4.1, 6.5)):
        m = (t >= a) & (t < b)
        err = np.abs(tr["mu_hat"][m] - tr["mu_true"][m])
        assert err.max() < 0.03, (a, err.max())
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
    from plant_hil.vehicle.scenario import load_scenario

    sc = load_scenario(data.folder("scenario") / "paper_sensor.toml")
    a = simulate(sc, "acm").trace
    b = simulate(sc, "acm").trace
    assert np.array_equal(a["wheel_speed_radps"], b["wheel_speed_radps"])
    assert np.array_equal(a["slip_ecu"], b["slip_ecu"])
    assert not np.array_equal(a["slip_ecu"], a["slip"]), "the sensor model must do something"


def test_every_summary_carries_the_physical_limit(paper_runs, paper_scenario):
    from plant_hil.vehicle.physical_limit import limit_stop_distance_m

    for res in paper_runs.values():
        s = res.summary
        assert s["limit_stop_distance_m"] > 0
        assert s["stop_distance_ratio_to_limit"] == s["stop_distance_m"] / s["limit_stop_distance_m"]
        assert 1.0 < s["stop_distance_ratio_to_limit"] < 1.02
    assert paper_runs["acm"].summary["limit_stop_distance_m"] == limit_stop_distance_m(paper_scenario)


def test_torque_is_bounded_and_never_negative(paper_runs):
    for res in paper_runs.values():
        tq = res.trace["torque_cmd_nm"]
        assert tq.min() >= 0.0 and tq.max() <= 2000.0
        assert res.trace["torque_applied_nm"].min() >= 0.0


def test_vehicle_substeps_converge(paper_scenario):
    import dataclasses

    fine = dataclasses.replace(paper_scenario, run=dataclasses.replace(paper_scenario.run, vehicle_substeps=64))
    a = simulate(paper_scenario, "acm").summary
    b = simulate(fine, "acm").summary
    assert abs(a["iae"] - b["iae"]) / b["iae"] < 0.05, (a["iae"], b["iae"])
    assert abs(a["stop_distance_m"] - b["stop_distance_m"]) < 0.5
