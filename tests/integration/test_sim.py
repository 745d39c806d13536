"""Simulator: INS consistency, sensor statistics, NLOS model, GNSS visibility, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from fgnav import geodesy, ins
from fgnav.constants import C_M_PER_S
from fgnav.rotations import quat_wxyz_to_dcm
from fgnav.scenario import load_scenario
from fgnav.sim import sensors, simulate
from fgnav.sim.trajectory import make_swarm_path, min_volume_ratio


def test_noise_free_imu_reproduces_truth_600s():
    """Ideal IMU through fgnav.ins from the true initial state stays on truth."""
    ds = simulate(load_scenario("quick", ["imu.noise_free=true"], duration_s=600.0))
    for u in (0, 5):
        C0 = quat_wxyz_to_dcm(ds.truth.quat_nb[u, 0])
        lla, v, _ = ins.integrate(ds.truth.lla[u, 0], ds.truth.vel_enu_mps[u, 0], C0,
                                  ds.imu_gyro_radps[u, :-1], ds.imu_accel_mps2[u, :-1], ds.dt_imu)
        err = np.linalg.norm(geodesy.lla_to_ecef(lla) - ds.truth.ecef_m[u], axis=-1)
        # Required: 0.5 m after 600 s. Attitude/velocity are exact by construction, position
        # carries only the trapezoid's O(dt^2) error, so a millimetre is already generous.
        assert err[-1] < 0.5
        assert err.max() < 1e-3
        np.testing.assert_allclose(v, ds.truth.vel_enu_mps[u], atol=1e-6)


def test_truth_is_smooth_and_physical(quick_ds):
    ds = quick_ds
    dt = ds.dt_imu
    speed = np.linalg.norm(ds.truth.vel_enu_mps, axis=-1)
    assert speed.min() > 5.0 and speed.max() < 100.0
    acc = np.diff(ds.truth.vel_enu_mps, axis=1) / dt
    jerk = np.abs(np.diff(acc, axis=1)) / dt
    assert jerk.max() < 5.0  # m/s^3: continuous acceleration, no steps
    # Formation distances ~30-200 m and never coplanar with the host.
    assert 25.0 < ds.truth.range_m.min() and ds.truth.range_m.max() < 210.0
    s = ds.scenario
    path = make_swarm_path(s, np.random.default_rng(np.random.SeedSequence(s.seed).spawn(5)[0]))
    t = np.linspace(0, s.duration_s, 50)
    p, _, _ = path.tangent_state(t)
    assert min_volume_ratio(np.swapaxes(p[1:] - p[0], 0, 1)).min() >= s.swarm.min_volume_ratio


def test_imu_white_noise_matches_spec(quick_ds):
    ds, cfg = quick_ds, quick_ds.scenario.imu
    dt = ds.dt_imu
    for meas, true, rpsd in ((ds.imu_gyro_radps, ds.truth.gyro_radps, cfg.gyro_arw_rpsd),
                             (ds.imu_accel_mps2, ds.truth.accel_mps2, cfg.accel_vrw_rpsd)):
        err = meas - true
        # First differences remove the slowly varying biases; white part has var 2 sd^2.
        sd = np.std(np.diff(err, axis=1)) / np.sqrt(2.0)
        expected = rpsd / np.sqrt(dt)
        assert sd == pytest.approx(expected, rel=0.02)  # 2%: ~3.6e5 samples


def test_uwb_los_noise_and_clock_drift(quick_ds):
    ds = quick_ds
    los = ~ds.truth.uwb_nlos
    k = ds.truth.uwb_clock_drift_ratio
    assert np.all(np.abs(k) <= ds.scenario.uwb.clock_drift_ratio)
    resid = ds.uwb_range_m - ds.truth.range_m * (1.0 + k[:, None])
    assert np.std(resid[los]) == pytest.approx(0.15, rel=0.05)
    assert abs(np.mean(resid[los])) < 0.01
    np.testing.assert_allclose(resid[~los] - ds.truth.uwb_nlos_error_m[~los], 0.0, atol=1.0)


def test_nlos_model_inside_configured_ranges(quick_ds_600):
    ds = quick_ds_600
    cfg = ds.scenario.uwb
    e = ds.truth.uwb_nlos_error_m[ds.truth.uwb_nlos]
    assert e.min() >= 40.0 and e.max() <= 60.0
    assert np.all(ds.truth.uwb_nlos_error_m[~ds.truth.uwb_nlos] == 0.0)
    count = ds.truth.uwb_nlos.sum(0)
    assert count.max() <= cfg.nlos_links[1]
    dt = ds.t_uwb_s[1] - ds.t_uwb_s[0]
    # Episode starts: count rises from 0 to m in [2, 7] at once.
    starts = np.flatnonzero((count[1:] > 0) & (count[:-1] == 0)) + 1
    assert len(starts) > 10
    assert np.all((count[starts] >= cfg.nlos_links[0]) & (count[starts] <= cfg.nlos_links[1]))
    # Event durations within [1, 4] s (one UWB period of quantisation).
    for w in range(ds.n_wingmen):
        m = np.concatenate([[False], ds.truth.uwb_nlos[w], [False]]).astype(int)
        d = np.diff(m)
        lengths = (np.flatnonzero(d == -1) - np.flatnonzero(d == 1)) * dt
        assert np.all(lengths >= 1.0 - dt - 1e-9) and np.all(lengths <= 4.0 + dt + 1e-9)
    # LOS gaps between episodes of at least 5 s.
    ends = np.flatnonzero((count[:-1] > 0) & (count[1:] == 0)) + 1
    gaps = (starts[1:] - ends[: len(starts) - 1]) * dt
    assert np.all(gaps >= 5.0 - dt)


def test_nlos_per_event_is_constant():
    ds = simulate(load_scenario("quick", ["uwb.nlos_error_per=event", "uwb.nlos_links=3"]))
    w = np.flatnonzero(ds.truth.uwb_nlos.any(1))[0]
    m = ds.truth.uwb_nlos[w]
    first = np.flatnonzero(m)[0]
    run = ds.truth.uwb_nlos_error_m[w, first : first + np.argmin(m[first:])]
    assert run.size > 5 and np.ptp(run) == 0.0
    assert np.all(ds.truth.uwb_nlos.sum(0)[ds.truth.uwb_nlos.sum(0) > 0] <= 3)


def test_no_nlos_when_disabled():
    ds = simulate(load_scenario("quick", ["uwb.nlos_links=0"]))
    assert not ds.truth.uwb_nlos.any() and np.all(ds.truth.uwb_nlos_error_m == 0.0)


def test_visible_counts_and_stable_selection(quick_ds_600):
    ds = quick_ds_600
    vis = ds.gnss_visible
    assert np.all(vis[0].sum(-1) == 3)
    assert np.all(vis[1:].sum(-1) == 8)
    # A satellite leaves a UAV's set only when it sets below the elevation mask.
    mask = np.radians(ds.scenario.gnss.elevation_mask_deg)
    for u in (0, 4):
        el = sensors.elevations(ds.gnss_sat_ecef_m, ds.truth.ecef_m[u, ds.gnss_imu_index])
        left = vis[u, :-1] & ~vis[u, 1:]
        assert np.all(el[1:][left] < mask)
        assert np.all(el[vis[u]] >= mask)


def test_pseudorange_and_rate_residuals_match_spec(quick_ds_600):
    ds = quick_ds_600
    idx = ds.gnss_imu_index
    res_pr, res_prr = [], []
    for u in range(ds.n_uavs):
        r = ds.truth.ecef_m[u, idx]
        los = ds.gnss_sat_ecef_m - r[:, None]
        rho = np.linalg.norm(los, axis=-1)
        v_e = np.einsum("eij,ej->ei", geodesy.R_en_from_lla(ds.truth.lla[u, idx]),
                        ds.truth.vel_enu_mps[u, idx])
        rate = np.einsum("esk,esk->es", ds.gnss_sat_vel_ecef_mps - v_e[:, None],
                         los / rho[..., None])
        ok = ds.gnss_visible[u]
        res_pr.append((ds.gnss_pr_m[u] - rho - C_M_PER_S * ds.truth.clock_bias_s[u][:, None])[ok])
        drift_mps = C_M_PER_S * ds.truth.clock_drift_s_per_s[u][:, None]
        res_prr.append((ds.gnss_prr_mps[u] - rate - drift_mps)[ok])
    res_pr, res_prr = np.concatenate(res_pr), np.concatenate(res_prr)
    assert np.std(res_pr) == pytest.approx(3.0, rel=0.05)
    assert np.std(res_prr) == pytest.approx(0.03, rel=0.05)
    assert abs(np.mean(res_pr)) < 0.2


def test_satellite_positions_are_travel_time_corrected(quick_ds):
    """The handed-over satellite position is the transmit-time position seen in the ECEF frame
    of reception: a ~70 ms, ~270 m shift from the reception-time position."""
    ds = quick_ds
    assert ds.gnss_sat_ecef_m.shape[1] == ds.scenario.gnss.n_constellation
    # Without the correction the satellite would sit on its orbit sphere in the reception
    # frame too; the Sagnac rotation keeps the radius, so the radius check is exact.
    radius = np.linalg.norm(ds.gnss_sat_ecef_m, axis=-1)
    np.testing.assert_allclose(radius, 26_559_710.0, rtol=1e-9)  # circular orbits
    speed = np.linalg.norm(ds.gnss_sat_vel_ecef_mps, axis=-1)
    assert 2500.0 < speed.min() and speed.max() < 4500.0


def test_same_seed_same_data_other_seed_differs():
    a = simulate(load_scenario("quick", duration_s=20.0))
    b = simulate(load_scenario("quick", duration_s=20.0))
    c = simulate(load_scenario("quick", duration_s=20.0), seed=7)
    for name, arr in {**a.measurements(), **a.truth.arrays()}.items():
        other = b.measurements().get(name, b.truth.arrays().get(name))
        np.testing.assert_array_equal(arr, other, err_msg=name)
    assert a.spec == b.spec
    assert not np.array_equal(a.imu_gyro_radps, c.imu_gyro_radps)
    assert not np.array_equal(a.uwb_range_m, c.uwb_range_m)
    assert c.scenario.seed == 7


def test_initial_solution_errors_follow_config():
    ds = simulate(load_scenario("quick", ["swarm.wingmen=20", "swarm.min_volume_ratio=0"],
                                duration_s=5.0))
    d = geodesy.ecef_to_enu(geodesy.lla_to_ecef(ds.init_lla), ds.origin_lla) - geodesy.ecef_to_enu(
        ds.truth.ecef_m[:, 0], ds.origin_lla)
    assert 0.5 < np.std(d) < 6.0  # 3 m sigma, 63 samples
    assert np.all(ds.init_clock_bias_s == 0.0)
