"""Thesis-baseline EKF, whole filters on simulated data: noise-free exactness, statistical
consistency (NEES), behaviour (outage, 1 and 0 satellites, cooperation gains), the range-processor
hook and the Solution contract. Truth arrays are read here only, never by the estimators.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgnav import ekf
from fgnav.constants import C_M_PER_S
from fgnav.rotations import log_so3, quat_wxyz_to_dcm
from fgnav.scenario import load_scenario
from fgnav.sim import simulate
from fgnav.solution import Solution


def _err(sol: Solution, ds) -> np.ndarray:
    """ECEF position error (M, 3) [m] of a solution against truth at its epochs."""
    idx = np.rint(sol.t / ds.dt_imu).astype(int)
    return sol.ecef - ds.truth.ecef_m[sol.uav, idx]


def _rmse3d(sol, ds, t_min=60.0) -> float:
    e = _err(sol, ds)[sol.t >= t_min]
    return float(np.sqrt((e**2).sum(-1).mean()))


def _nees(sol, ds, t_min=60.0) -> float:
    """Mean 3-DoF NEES of the ECEF position after ``t_min`` (warm-up excluded)."""
    sel = sol.t >= t_min
    e = _err(sol, ds)[sel]
    return float(np.einsum("mi,mij,mj->m", e, np.linalg.inv(sol.cov_ecef[sel]), e).mean())


# ---- tier 2: noise-free exactness -------------------------------------------------------------


def test_noise_free_filters_stay_on_truth(noise_free_overrides):
    """Exact sensors and initial solution: TC filters and the cooperative host stay on truth.

    The noise-free INS alone holds truth to ~1 mm over minutes (tests/integration/test_sim.py)
    and the exact pseudoranges keep it there; 0.1 m (sub-decimetre) leaves room for the 1 mm
    variance floor and the linearisation of the updates.
    """
    ds = simulate(load_scenario("quick", noise_free_overrides, duration_s=120.0))
    wing = ekf.run_wingmen(ds)
    for sol in (ekf.run_tc(ds, 0), wing[3], ekf.run_cooperative(ds, wing)):
        err = np.linalg.norm(_err(sol, ds), axis=-1)
        assert err.max() < 0.1, (sol.uav, err.max())
    tr = ekf.trace_tc(ds, 2)
    clk_true = ds.truth.clock_bias_s[2, 0] * C_M_PER_S
    assert np.abs(tr.clock_bias_m - clk_true).max() < 0.1  # m; the true clock is constant
    assert tr.info["n_pr"] == 8 * ds.t_gnss_s.size and tr.info["n_rejected"] == 0


# ---- tier 3: statistical consistency -----------------------------------------------------------


# What the wingmen's TC filters read: their own rows (UAVs 1..W) of these, and the satellites.
_WINGMAN_ROWS = ("imu_gyro_radps", "imu_accel_mps2", "gnss_pr_m", "gnss_prr_mps", "init_lla",
                 "init_vel_enu_mps", "init_quat_nb", "init_clock_bias_s",
                 "init_clock_drift_s_per_s")
_SHARED = ("t_imu_s", "t_uwb_s", "gnss_imu_index", "uwb_imu_index", "gnss_sat_ecef_m",
           "gnss_sat_vel_ecef_mps")


def _same_wingman_inputs(a, b) -> bool:
    return (a.spec == b.spec
            and all(np.array_equal(getattr(a, n)[1:], getattr(b, n)[1:], equal_nan=True)
                    for n in _WINGMAN_ROWS)
            and all(np.array_equal(getattr(a, n), getattr(b, n), equal_nan=True)
                    for n in _SHARED))


@pytest.fixture(scope="module")
def los_runs():
    """LOS-only UWB, host on 8 and on 3 satellites, two seeds, 450 s; filters run once.

    The host's satellite count changes only the host's data (independent random streams per
    UAV), so the wingmen's filters of a seed run once when their inputs are identical.
    """
    out = {}
    for seed in (1, 2):
        first = None
        for n_sat in (8, 3):
            ds = simulate(load_scenario(
                "quick", [f"gnss.host_visible={n_sat}", "uwb.nlos_links=0"],
                seed=seed, duration_s=450.0))
            if first is not None and _same_wingman_inputs(first["ds"], ds):
                wing = first["wing"]
            else:
                wing = ekf.run_wingmen(ds)
            out[n_sat, seed] = dict(
                ds=ds,
                wing=wing,
                tc=ekf.run_tc(ds, 0),
                coop=ekf.run_cooperative(ds, wing),
                thesis=ekf.run_cooperative(ds, wing, ekf.EkfConfig(wingman_error_tau_s=0.0)),
            )
            first = first or out[n_sat, seed]
    return out


@pytest.mark.parametrize("n_sat", [8, 3])
def test_cooperative_host_nees_is_consistent(los_runs, n_sat):
    """Host position NEES (3 DoF, ECEF) with LOS-only UWB, mean over two seeds, after 60 s.

    Band [1.5, 6]: the expectation is 3; the errors are correlated over ~50 s, so a 390 s run
    holds ~8 independent samples per seed and the mean of two seeds scatters by about +-1.
    """
    nees = [_nees(los_runs[n_sat, s]["coop"], los_runs[n_sat, s]["ds"]) for s in (1, 2)]
    assert 1.5 < np.mean(nees) < 6.0, nees


@pytest.mark.parametrize("n_sat", [8, 3])
def test_tc_filter_nees_is_consistent(los_runs, n_sat):
    runs = [los_runs[n_sat, s] for s in (1, 2)]
    host = [_nees(r["tc"], r["ds"]) for r in runs]
    wing = [_nees(w, r["ds"]) for r in runs for w in r["wing"]]
    assert 1.5 < np.mean(host) < 6.0, host
    assert 1.5 < np.mean(wing) < 6.0, wing
    for r in runs:  # covariances stay symmetric positive definite (Joseph form)
        for sol in (r["tc"], r["coop"], r["wing"][0]):
            assert np.all(np.linalg.eigvalsh(sol.cov_ecef) > 0)


def test_thesis_white_wingman_errors_are_overconfident(los_runs):
    """Documents why ``wingman_error_tau_s`` defaults to 60 s: with the thesis' R inflation alone
    (white wingman errors) the host re-uses the same, slowly varying wingman errors at 10 Hz
    and its covariance collapses (NEES ~ 40-110 here), while the estimate barely changes."""
    for key, r in los_runs.items():
        assert _nees(r["thesis"], r["ds"]) > 15.0, key
        assert _rmse3d(r["thesis"], r["ds"]) < 1.3 * _rmse3d(r["coop"], r["ds"]), key


# ---- tier 4: behaviour ----------------------------------------------------------------------


def test_cooperation_beats_tc_only_on_3_satellites(los_runs):
    for seed in (1, 2):
        r = los_runs[3, seed]
        assert _rmse3d(r["coop"], r["ds"]) < 0.2 * _rmse3d(r["tc"], r["ds"])
        assert _rmse3d(r["coop"], r["ds"]) < 2.0  # m


def test_oracle_mask_beats_raw_ranges_with_nlos(quick_ds_600):
    ds = quick_ds_600  # host on 3 satellites, NLOS episodes 40-60 m on 2-7 links
    wing = ekf.run_wingmen(ds)
    raw = ekf.run_cooperative(ds, wing)
    oracle = ekf.run_cooperative(
        ds, wing, ranges=np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m))
    assert oracle.info["n_uwb_skipped"] == int(ds.truth.uwb_nlos.sum())
    assert _rmse3d(oracle, ds) < 0.5 * _rmse3d(raw, ds)
    assert _rmse3d(oracle, ds) < 2.0


def test_gnss_outage_coasts_and_recovers():
    """60 s without any satellite (t = 120..180 s): the filter coasts on the INS, the error grows
    moderately and is back within a few metres once the satellites return."""
    ds = simulate(load_scenario(
        "quick", ["gnss.outage_start_s=120", "gnss.outage_duration_s=60"], duration_s=300.0))
    tr = ekf.trace_tc(ds, 0)
    sol = tr.solution()
    err = np.linalg.norm(_err(sol, ds), axis=-1)
    t = sol.t
    before = err[(t > 60) & (t < 120)].max()
    during = err[(t >= 120) & (t < 180)].max()
    after = err[t >= 240]
    assert before < 5.0
    assert before < during < 100.0  # INS drift over 60 s with 0.01 g-class accelerometers
    assert after.max() < 5.0
    # the covariance grew during the outage and shrank after it
    sd = np.sqrt(np.trace(sol.cov_ecef, axis1=1, axis2=2))
    assert sd[np.searchsorted(t, 179.9)] > 3 * sd[np.searchsorted(t, 119.9)]
    assert sd[-1] < sd[np.searchsorted(t, 179.9)]
    assert tr.info["n_gnss_epochs"] == ds.t_gnss_s.size


@pytest.mark.parametrize("n_sat", [1, 0])
def test_one_and_zero_host_satellites_work(n_sat):
    ds = simulate(load_scenario("quick", [f"gnss.host_visible={n_sat}", "uwb.nlos_links=0"],
                                duration_s=120.0))
    tc = ekf.run_tc(ds, 0)
    wing = ekf.run_wingmen(ds)
    coop = ekf.run_cooperative(ds, wing)
    assert tc.info["n_pr"] == n_sat * ds.t_gnss_s.size
    for sol in (tc, coop):
        assert np.all(np.isfinite(sol.ecef)) and np.all(np.isfinite(sol.cov_ecef))
    # 120 s of (nearly) free inertial navigation with a 0.01 g-class accelerometer bias drifts
    # ~0.5 * 0.1 m/s^2 * (120 s)^2 ~ 700 m per axis: bounded means "within the filter's own
    # covariance": every epoch's NEES below the 99.9 % point of chi^2(3) (16.3), errors < 2 km.
    err = _err(tc, ds)
    nees = np.einsum("mi,mij,mj->m", err, np.linalg.inv(tc.cov_ecef), err)
    assert nees.max() < 16.3
    assert np.linalg.norm(err, axis=-1).max() < 2000.0
    assert _rmse3d(coop, ds, t_min=30.0) < 2.0  # the UWB ranges to 9 wingmen hold the host


def test_nan_imu_sample_is_refused_by_the_dataset(quick_ds):
    from dataclasses import replace

    from fgnav.errors import DataError

    gyro = quick_ds.imu_gyro_radps.copy()
    gyro[4, 777, 1] = np.nan
    with pytest.raises(DataError, match=r"'imu_gyro_radps' has 1 non-finite values \(first at"
                       r" index \(4, 777, 1\)\)"):
        replace(quick_ds, imu_gyro_radps=gyro)
    accel = quick_ds.imu_accel_mps2.copy()
    accel[0, 5, 0] = np.inf
    with pytest.raises(DataError, match="imu_accel_mps2"):
        replace(quick_ds, imu_accel_mps2=accel)


def test_range_processor_hook_and_solution_contract(quick_ds):
    ds = quick_ds
    wing = ekf.run_wingmen(ds)
    assert [w.uav for w in wing] == list(range(1, ds.n_uavs))
    np.testing.assert_array_equal(wing[2].ecef, ekf.run_tc(ds, 3).ecef)  # threads = serial
    seen = []

    def spy(ctx: ekf.UwbEpoch):
        seen.append(ctx)
        assert not ctx.ranges_m.flags.writeable
        return ekf.raw_ranges(ctx)

    sol = ekf.run_cooperative(ds, wing, range_processor=spy)
    ref = ekf.run_cooperative(ds, wing)
    np.testing.assert_array_equal(sol.ecef, ref.ecef)
    assert [c.m for c in seen] == list(range(ds.t_uwb_s.size))
    c = seen[25]
    W = ds.n_wingmen
    assert c.ranges_m.shape == (W,) and c.wing_ecef_m.shape == (W, 3)
    assert c.wing_cov_ecef_m2.shape == (W, 3, 3) and c.host_cov_ecef_pred_m2.shape == (3, 3)
    assert c.t_s == pytest.approx(ds.t_uwb_s[25])
    assert c.host_prev_t_s == pytest.approx(ds.t_uwb_s[24])
    np.testing.assert_allclose(c.host_prev_ecef_m, sol.ecef[24], atol=1e-6)
    np.testing.assert_array_equal(c.wing_ecef_m, np.stack([w.ecef[25] for w in wing]))
    assert c.n_sats == 8 and np.isnan(seen[0].host_prev_t_s)
    assert np.linalg.norm(c.host_ecef_pred_m - ds.truth.ecef_m[0, ds.uwb_imu_index[25]]) < 5.0
    assert sol.t.shape == ds.t_uwb_s.shape and sol.mode == "causal" and sol.uav == 0
    assert sol.info["n_uwb_used"] == ds.uwb_range_m.size

    # NaN everywhere -> exactly the TC-only host; huge extra variance -> nearly so
    def none(ctx):
        return np.full(W, np.nan), np.zeros(W)

    np.testing.assert_allclose(ekf.run_cooperative(ds, wing, range_processor=none).ecef,
                               ekf.run_tc(ds, 0).ecef, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="shapes"):
        ekf.run_cooperative(ds, wing, range_processor=lambda ctx: (ctx.ranges_m[:3], None))
    with pytest.raises(ValueError, match="extra variance"):
        ekf.run_cooperative(ds, wing, range_processor=lambda ctx: (ctx.ranges_m, -np.ones(W)))
    with pytest.raises(ValueError, match="wingman solutions"):
        ekf.run_cooperative(ds, wing[:-1])


def test_lower_covariance_rate_is_close_and_validated(quick_ds):
    ds = quick_ds
    fast = ekf.run_tc(ds, 0)
    slow = ekf.run_tc(ds, 0, ekf.EkfConfig(cov_rate_hz=10.0))
    assert slow.info["n_cov_steps"] * 10 == fast.info["n_cov_steps"]
    # same discretisation with dt = 0.1 s: position differs by centimetres, sigma by < 5 %
    assert np.abs(slow.ecef - fast.ecef).max() < 0.05
    sd_f = np.sqrt(np.trace(fast.cov_ecef, axis1=1, axis2=2))
    sd_s = np.sqrt(np.trace(slow.cov_ecef, axis1=1, axis2=2))
    np.testing.assert_allclose(sd_s, sd_f, rtol=0.05)
    for bad in (300.0, 7.0):
        with pytest.raises(ValueError, match="cov_rate_hz"):
            ekf.run_tc(ds, 0, ekf.EkfConfig(cov_rate_hz=bad))
    with pytest.raises(ValueError, match="cov_rate_hz"):
        ekf.EkfConfig(cov_rate_hz=-1.0)


def test_initial_state_comes_from_the_dataset_not_truth(quick_ds):
    ds = quick_ds
    tr = ekf.trace_tc(ds, 1, ekf.EkfConfig(use_prr=False))
    assert tr.info["n_prr"] == 0
    # Before the first update at t = 0 the filter holds init_* exactly: check through the
    # attitude at t = 0 (pseudoranges do not observe the heading within one epoch).
    C0 = quat_wxyz_to_dcm(ds.init_quat_nb[1])
    assert np.abs(log_so3(tr.C_nb[0] @ C0.T)).max() < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("name", ["thesis_8sats", "thesis_3sats"])
def test_full_length_thesis_scenario(name):
    """1 h, 10 UAVs: wingmen and host stay consistent; the oracle-mask host is sub-metre and
    the raw-range host (NLOS 40-60 m on 2-7 links) is far worse (the NLOS problem the thesis
    addresses). About 50 s per scenario on 2 cores."""
    ds = simulate(load_scenario(name))
    wing = ekf.run_wingmen(ds)
    assert 1.5 < np.mean([_nees(w, ds) for w in wing]) < 6.0
    oracle = ekf.run_cooperative(
        ds, wing, ranges=np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m))
    assert 1.5 < _nees(oracle, ds) < 6.0
    assert _rmse3d(oracle, ds) < 1.0
    raw = ekf.run_cooperative(ds, wing)
    assert _rmse3d(raw, ds) > 5 * _rmse3d(oracle, ds)
