"""Shared fixtures: small simulated datasets, built once per test session."""

from __future__ import annotations

import pytest

from fgnav.scenario import load_scenario
from fgnav.sim import simulate


@pytest.fixture(scope="session")
def quick_ds():
    """The shipped `quick` scenario (10 UAVs, 120 s, host 8 satellites), seed 1."""
    return simulate(load_scenario("quick"))


@pytest.fixture(scope="session")
def quick_ds_600():
    """`quick` stretched to 600 s with the host on 3 satellites, seed 2 (sensor statistics)."""
    return simulate(
        load_scenario("quick", ["gnss.host_visible=3"], seed=2, duration_s=600.0)
    )
