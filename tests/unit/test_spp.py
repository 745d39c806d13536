"""SPP on the real Septentrio epochs: fault detection and exclusion of an injected
pseudorange fault, per-system clocks, and too few satellites reported, not raised."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fgnav.gnss.config import GnssConfig
from fgnav.gnss.rinex import read_nav, read_obs
from fgnav.gnss.spp import prepare_epoch, solve_epoch

DATA = Path(__file__).resolve().parents[1] / "data" / "rinex"
MARKER = np.array([-3962108.673, 3381309.574, 3668678.638])


@pytest.fixture(scope="module")
def files():
    return read_obs(DATA / "SEPT078M1.21O", "GE"), read_nav(DATA / "SEPT078M.21P")


def test_fde_excludes_an_injected_fault(files):
    obs, nav = files
    cfg = GnssConfig()
    m = prepare_epoch(obs, nav, 30)
    clean = solve_epoch(m, nav, cfg, None, "GE")
    assert clean.ok and clean.excluded == []
    j = int(np.flatnonzero(m.sats == "G09")[0])
    bad = replace(m, pr_m=m.pr_m + np.where(np.arange(m.pr_m.size) == j, 30.0, 0.0))
    no_fde = solve_epoch(bad, nav, replace(cfg, fde=False), None, "GE")
    fde = solve_epoch(bad, nav, cfg, None, "GE")
    assert fde.excluded == ["G09"]
    assert not fde.used[j]
    err_fde = np.linalg.norm(fde.r_e_m - clean.r_e_m)
    err_raw = np.linalg.norm(no_fde.r_e_m - clean.r_e_m)
    assert err_raw > 3.0 and err_fde < 0.5, (err_raw, err_fde)  # m


def test_one_clock_per_system(files):
    obs, nav = files
    e = solve_epoch(prepare_epoch(obs, nav, 0), nav, GnssConfig(), None, "GE")
    assert set(e.clock_m) == {"G", "E"}
    # the receiver clock is ~ -138 km; the two systems differ by the inter-system bias (m)
    assert abs(e.clock_m["G"] - e.clock_m["E"]) < 30.0
    assert np.linalg.norm(e.r_e_m - MARKER) < 5.0  # scoring only


def test_too_few_satellites_is_a_result_not_an_exception(files):
    obs, nav = files
    m = prepare_epoch(obs, nav, 0)
    keep = np.isin(m.sats, ["G01", "G03", "G04"])
    few = replace(m, sats=m.sats[keep], sys=m.sys[keep], pr_m=m.pr_m[keep],
                  doppler_hz=m.doppler_hz[keep],
                  states=type(m.states)(**{k: getattr(m.states, k)[keep]
                                           for k in m.states.__slots__}))
    e = solve_epoch(few, nav, GnssConfig(), None, "G")
    assert not e.ok and "3 satellites" in e.reason


def _subset(m, keep):
    return replace(m, sats=m.sats[keep], sys=m.sys[keep], pr_m=m.pr_m[keep],
                   doppler_hz=m.doppler_hz[keep],
                   states=type(m.states)(**{k: getattr(m.states, k)[keep]
                                            for k in m.states.__slots__}))


def test_systems_argument_keeps_only_those_observations(files):
    """GPS+Galileo measurements solved with systems="G" give the GPS-only solution: the
    Galileo observations are not used (not folded into the GPS clock)."""
    obs, nav = files
    m = prepare_epoch(obs, nav, 20)
    gps_only = solve_epoch(_subset(m, m.sys == "G"), nav, GnssConfig(), None, "G")
    e = solve_epoch(m, nav, GnssConfig(), None, "G")
    assert e.ok and set(e.clock_m) == {"G"}
    assert not e.used[m.sys == "E"].any()
    assert np.all(np.isnan(e.residual_m[m.sys == "E"]))
    np.testing.assert_allclose(e.r_e_m, gps_only.r_e_m, atol=1e-6)  # 1 um: same equations
