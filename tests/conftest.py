"""Shared fixtures: the repository root and the paper scenario."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from plant_hil import data

REPO = Path(__file__).resolve().parents[1]

# Tests stop their child processes with SIGINT (Ctrl-C) and expect it to work. A shell without job control starts
# a background job (`pytest ... &`, nohup, some CI runners) with SIGINT ignored, and an ignored signal stays
# ignored across exec, so every child would ignore Ctrl-C too. A handled signal is reset to the default on exec:
# handling it here gives each child the disposition it has when a user starts it from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def paper_scenario():
    from plant_hil.vehicle.scenario import load_scenario

    return load_scenario(data.folder("scenario") / "paper.toml")


@pytest.fixture(scope="session")
def paper_runs(paper_scenario):
    """ACS and ACM offline runs of the paper scenario (computed once per session)."""
    from plant_hil.runs.offline import simulate

    return {kind: simulate(paper_scenario, kind) for kind in ("acs", "acm")}
