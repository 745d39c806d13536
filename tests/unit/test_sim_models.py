"""Simulator noise models on their own: first-order Gauss-Markov and receiver-clock statistics."""

from __future__ import annotations

import numpy as np
import pytest

from fgnav.scenario import load_scenario
from fgnav.sim import sensors


def test_gauss_markov_statistics():
    rng = np.random.default_rng(0)
    x = sensors.gauss_markov(400_000, 2.0, 50.0, 0.5, rng, (4,))
    assert np.std(x) == pytest.approx(2.0, rel=0.05)
    lag = 100  # one correlation time
    r = np.mean(x[:-lag] * x[lag:]) / np.var(x)
    assert r == pytest.approx(np.exp(-1.0), abs=0.05)


def test_clock_model_statistics():
    g = load_scenario("quick").gnss
    rng = np.random.default_rng(1)
    b, d = sensors.clock_states(g, 400, 1000, 1.0, rng)
    # Drift is a random walk: var(d_k - d_0) = S_g k dt.
    dd = d[:, -1] - d[:, 0]
    assert np.var(dd) == pytest.approx(g.clock_drift_rpsd**2 * 999, rel=0.2)
    assert np.std(b[:, 0]) == pytest.approx(g.clock_bias_init_sd_s, rel=0.2)
