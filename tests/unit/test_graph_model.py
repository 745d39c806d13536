"""GTSAM graph model pieces: factors against the simulator at truth, the clock and bias
transitions, keys, wingman error chains, robust-kernel direction, configuration checks.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgnav import geodesy
from fgnav.constants import C_M_PER_S
from fgnav.graph import factors_uwb as FU
from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.settings import GraphSensorSettings, sensor_settings
from fgnav.graph.solver import GraphConfig
from fgnav.rotations import quat_wxyz_to_dcm


def _sensors(**changes) -> GraphSensorSettings:
    """Sensor settings with the ``quick`` scenario's noise (SI), ``changes`` applied."""
    fields = dict(
        gyro_arw_rpsd=np.deg2rad(0.1) / 60.0, accel_vrw_rpsd=0.05 / 60.0,
        gyro_bias_sd_rad_s=np.deg2rad(0.1) / 3600.0,
        gyro_markov_sd_rad_s=np.deg2rad(0.1) / 3600.0, gyro_markov_tau_s=3600.0,
        accel_markov_sd_m_s2=0.01 * 9.80665, accel_markov_tau_s=1800.0, gnss_rate_hz=1.0,
        pr_sigma_m=3.0, prr_sigma_mps=0.03, clock_bias_rpsd=np.sqrt(2e-19 / 2.0),
        clock_drift_rpsd=np.sqrt(2.0 * np.pi**2 * 2e-20), clock_bias_init_sd_s=1e-6,
        clock_drift_init_sd_s_per_s=1e-7, uwb_rate_hz=10.0, uwb_sigma_m=0.15,
        init_pos_sd_m=3.0, init_vel_sd_mps=0.1, init_att_sd_rad=(8.7e-4, 8.7e-4, 5.2e-3))
    fields.update(changes)
    return GraphSensorSettings(**fields)


def _truth_state(ds, frame, u, i):
    C = quat_wxyz_to_dcm(ds.truth.quat_nb[u, i])
    return frame.nav_state(ds.truth.lla[u, i], ds.truth.vel_enu_mps[u, i], C)


def test_factor_residuals_vanish_at_truth(noise_free_ds):
    """Simulator and gtsam factors agree: residuals at the true state are ~0."""
    ds = noise_free_ds
    sensors = sensor_settings(ds)
    frame = model.TangentFrame(ds.origin_lla)
    u, e = 0, 10
    i = int(ds.gnss_imu_index[e])
    st = _truth_state(ds, frame, u, i)
    st0 = _truth_state(ds, frame, u, int(ds.gnss_imu_index[e - 1]))
    vals = gtsam.Values()
    vals.insert(K.pose_key(u, 1), st.pose())
    vals.insert(K.vel_key(u, 1), st.velocity())
    vals.insert(K.pose_key(u, 0), st0.pose())
    vals.insert(K.vel_key(u, 0), st0.velocity())
    vals.insert(K.clock_key(u, 1), float(ds.truth.clock_bias_s[u, e]))
    vals.insert(K.clock_key(u, 0), float(ds.truth.clock_bias_s[u, e - 1]))
    vals.insert(K.bias_key(u, 0), gtsam.imuBias.ConstantBias())
    vals.insert(K.bias_key(u, 1), gtsam.imuBias.ConstantBias())
    r_rx = ds.truth.ecef_m[u, i]
    v_rx = geodesy.R_en_from_lla(ds.truth.lla[u, i]) @ ds.truth.vel_enu_mps[u, i]
    nm = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    vis = np.flatnonzero(np.isfinite(ds.gnss_pr_m[u, e]))
    assert vis.size == 8
    for si in vis:
        sat, satv = ds.gnss_sat_ecef_m[e, si], ds.gnss_sat_vel_ecef_mps[e, si]
        pr = ds.gnss_pr_m[u, e, si] + model.sagnac_m(sat, r_rx)
        f = gtsam.PseudorangeFactorArm(K.pose_key(u, 1), K.clock_key(u, 1), pr, sat, np.zeros(3),
                                       frame.ecef_T_nav, 0.0, nm)
        assert abs(f.unwhitenedError(vals)[0]) < 1e-4  # 0.1 mm
        rate = ds.gnss_prr_mps[u, e, si] + model.sagnac_rate_mps(sat, satv, r_rx, v_rx)
        fd = gtsam.DopplerFactorArm(K.pose_key(u, 1), K.vel_key(u, 1), K.clock_key(u, 0),
                                    K.clock_key(u, 1), rate, -1.0, sat, satv, r_rx, np.zeros(3),
                                    frame.ecef_T_nav, np.zeros(3), 1.0, 0.0, nm)
        assert abs(fd.unwhitenedError(vals)[0]) < 1e-5  # 10 um/s (constant drift here)
    # IMU factor between the true states with the ideal IMU.
    params = model.imu_params(sensors, frame.n_gravity(st0.position()), frame.omega_t, 1e-6)
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    for j in range(int(ds.gnss_imu_index[e - 1]), i):
        pim.integrateMeasurement(ds.imu_accel_mps2[u, j], ds.imu_gyro_radps[u, j], ds.dt_imu)
    f = gtsam.CombinedImuFactor(K.pose_key(u, 0), K.vel_key(u, 0), K.pose_key(u, 1),
                                K.vel_key(u, 1), K.bias_key(u, 0), K.bias_key(u, 1), pim)
    err = f.unwhitenedError(vals)
    # [rot, pos, vel, bias]: 1 s of preintegration; Euler error ~ 1e-6 (gtsam, 100 Hz).
    assert np.all(np.abs(err[:3]) < 1e-6) and np.all(np.abs(err[3:9]) < 1e-3)
    # UWB range factor at truth.
    m = int(np.searchsorted(ds.uwb_imu_index, i))
    pt = frame.to_t(ds.truth.ecef_m[3, i])
    vals.insert(K.point_key(3, 1), pt)
    fr = gtsam.RangeFactor3D(K.pose_key(u, 1), K.point_key(3, 1), ds.uwb_range_m[2, m], nm)
    assert abs(fr.unwhitenedError(vals)[0]) < 1e-6
    # The implicit-drift clock factor b_k - 2 b_{k-1} + b_{k-2} at the true (noise-free,
    # constant-drift) clock: zero, with a sigma of 1 ps it would show any mismatch.
    b = ds.truth.clock_bias_s[u]
    ks = [K.clock_key(u, 10 + j) for j in range(3)]
    vals_c = gtsam.Values()
    for j, key in enumerate(ks):
        vals_c.insert(key, float(b[e - 2 + j]))
    lin = gtsam.Values()  # the factor is linear: any linearisation point gives the same error
    for key in ks:
        lin.insert(key, 1e-3)
    for at in (vals_c, lin):
        assert model.linear_clock_factor(ks, [1.0, -2.0, 1.0], 1e-12, at).error(vals_c) < 1e-3
    assert C_M_PER_S * abs(b[e] - 2 * b[e - 1] + b[e - 2]) < 1e-6
    # The two-state clock ("drift" model): the transition factor at the true [bias, drift] of
    # two epochs is ~0 (noise-free clock, process noise floored at 1e-30 s^2/s), and the
    # Doppler factor on the back key b - T d and the bias key is ~0 at truth.
    T = 1.0 / sensors.gnss_rate_hz
    d = ds.truth.clock_drift_s_per_s[u]
    M = model.clock_state_matrix(T)
    F = np.array([[1.0, T], [0.0, 1.0]])
    kc = [K.clock_key(u, 20), K.clock_back_key(u, 20), K.clock_key(u, 21),
          K.clock_back_key(u, 21)]
    z = [b[e - 1], b[e - 1] - T * d[e - 1], b[e], b[e] - T * d[e]]
    ft = model.clock_gaussian_factor(kc, list(-(F @ M).T) + list(M.T), np.zeros(2),
                                     model.clock_process_noise(sensors, T), at=z)
    vals_t = gtsam.Values()
    for key, zj in zip(kc, z, strict=True):
        vals_t.insert(key, float(zj))
    assert ft.error(vals_t) < 1e-3
    vals.insert(K.clock_back_key(u, 1), float(b[e] - T * d[e]))
    for si in vis:
        sat, satv = ds.gnss_sat_ecef_m[e, si], ds.gnss_sat_vel_ecef_mps[e, si]
        rate = ds.gnss_prr_mps[u, e, si] + model.sagnac_rate_mps(sat, satv, r_rx, v_rx)
        fd = gtsam.DopplerFactorArm(K.pose_key(u, 1), K.vel_key(u, 1), K.clock_back_key(u, 1),
                                    K.clock_key(u, 1), rate, -1.0, sat, satv, r_rx, np.zeros(3),
                                    frame.ecef_T_nav, np.zeros(3), T, 0.0, nm)
        assert abs(fd.unwhitenedError(vals)[0]) < 1e-5  # 10 um/s


def test_clock_gaussian_factor_is_the_gaussian():
    """The four-key clock factor (HessianFactor summed from three-key pieces) has the cost
    0.5 r^T C^-1 r of r = sum_i A_i x_i - mean, and the exact two-state process noise."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((2, 4))
    mean = rng.standard_normal(2)
    C = np.array([[2.0, 0.5], [0.5, 1.0]])
    keys = [K.clock_key(0, j) for j in range(2)] + [K.clock_back_key(0, j) for j in range(2)]
    x = rng.standard_normal(4)
    f = model.clock_gaussian_factor(keys, list(A.T), mean, C, at=x + rng.standard_normal(4))
    vals = gtsam.Values()
    for key, xi in zip(keys, x, strict=True):
        vals.insert(key, float(xi))
    r = A @ x - mean
    assert f.error(vals) == pytest.approx(0.5 * r @ np.linalg.solve(C, r), rel=1e-12)
    sensors = _sensors()
    sf, sg = sensors.clock_bias_rpsd**2, sensors.clock_drift_rpsd**2
    Q = model.clock_process_noise(sensors, 2.0)
    assert Q == pytest.approx(np.array([[2 * sf + 8 * sg / 3, 2 * sg], [2 * sg, 2 * sg]]))


def test_keys_are_gtsam_labeled_symbols():
    for c, fn in zip(K.TYPE_CHARS, (K.pose_key, K.vel_key, K.bias_key, K.clock_key,
                                    K.clock_back_key, K.point_key), strict=True):
        for u, k in ((0, 0), (9, 3599), (25, 2**40 + 7)):
            assert fn(u, k) == gtsam.LabeledSymbol(ord(c), ord("a") + u, k).key()
            assert K.describe_key(fn(u, k)) == f"{c}[uav {u}, k {k}]"
    with pytest.raises(ValueError):
        K.pose_key(26, 0)
    with pytest.raises(ValueError):
        K.pose_key(0, -1)


def test_wingman_error_chain_keeps_the_shared_covariance():
    """The normalised Gauss-Markov chain gives each wingman point exactly the covariance the
    wingman shares and its mean, also while that covariance shrinks (a converging filter) and
    rotates; a chain e_k = phi e_{k-1} + w with var(w) = (1 - phi^2) P_k would keep ~phi^2 of
    the start-up covariance."""
    rng = np.random.default_rng(5)
    n, phi = 40, float(np.exp(-1.0 / 60.0))
    covs, means = [], []
    for k in range(n):
        Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        d = np.array([25.0, 16.0, 36.0]) * np.exp(-k / 4.0) + np.array([0.1, 0.15, 0.3])
        covs.append(Q @ np.diag(d) @ Q.T)
        means.append(rng.standard_normal(3) * 100.0)
    keys = [K.point_key(1, k) for k in range(n)]
    L_inv = [np.linalg.inv(np.linalg.cholesky(C)) for C in covs]
    factors = [gtsam.PriorFactorPoint3(keys[0], means[0],
                                       gtsam.noiseModel.Gaussian.Covariance(covs[0]))]
    for k in range(1, n):
        factors.append(model.wingman_error_factor(keys[k - 1], keys[k], means[k - 1], means[k],
                                                  L_inv[k - 1], L_inv[k], phi))
    graph = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    for f in factors:
        graph.add(f)
    for key in keys:
        vals.insert(key, np.zeros(3))
    est = gtsam.LevenbergMarquardtOptimizer(graph, vals).optimize()
    marg = gtsam.Marginals(graph, est)
    for k in (1, 5, 20, n - 1):
        assert marg.marginalCovariance(keys[k]) == pytest.approx(covs[k], rel=1e-6, abs=1e-9)
        assert est.atPoint3(keys[k]) == pytest.approx(means[k], abs=1e-6)
    # consecutive points are correlated by phi in normalised coordinates
    J = marg.jointMarginalCovariance([keys[10], keys[11]]).fullMatrix()
    C_norm = L_inv[11] @ J[3:, :3] @ L_inv[10].T
    assert C_norm == pytest.approx(phi * np.eye(3), abs=1e-6)


def test_wingman_points_follow_the_shared_ecef_covariance_across_gaps(noise_free_ds):
    """The wingman-point builder: points in the tangent frame get the shared ECEF covariance
    rotated, a gap of n keyframes is bridged with phi^n (in the ECEF-Cholesky normalisation),
    and a NaN or non-positive-definite shared covariance adds no point."""
    R = model.TangentFrame(noise_free_ds.origin_lla).R_et
    kf_dt, tau = 1.0, GraphConfig().wingman_error_tau_s
    rng = np.random.default_rng(8)
    graph, vals, covs, means, kinds = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, {}, []
    end = None
    for k in (0, 1, 2, 5):
        Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        covs[k] = Q @ np.diag(np.array([9.0, 4.0, 16.0]) * np.exp(-k) + 0.2) @ Q.T
        means[k] = rng.standard_normal(3) * 50.0
        wp = FU.wingman_point(1, k, means[k], covs[k], end, R_et=R, kf_dt_s=kf_dt, tau_s=tau,
                              max_gap_kf=10**9)
        assert wp.key == K.point_key(1, k) and wp.start_prior is None
        graph.add(wp.factor)
        vals.insert(wp.key, wp.value)
        kinds.append(wp.kind)
        end = wp.end
    assert kinds == ["wingman"] + ["wingman chain"] * 3  # one prior, three chain links
    marg = gtsam.Marginals(graph, vals)
    for k, C in covs.items():
        C_t = R.T @ (C + np.eye(3) * 1e-8) @ R
        assert marg.marginalCovariance(K.point_key(1, k)) == pytest.approx(C_t, rel=1e-6)
    J = marg.jointMarginalCovariance([K.point_key(1, 2), K.point_key(1, 5)]).fullMatrix()
    Li = [np.linalg.inv(R.T @ np.linalg.cholesky(covs[k] + np.eye(3) * 1e-8)) for k in (2, 5)]
    phi3 = np.exp(-3 * kf_dt / tau)
    assert Li[1] @ J[3:, :3] @ Li[0].T == pytest.approx(phi3 * np.eye(3), abs=1e-6)
    bad = np.diag([1.0, -1.0, 1.0])
    for cov in (bad, np.full((3, 3), np.nan)):
        assert FU.wingman_point(1, 6, means[5], cov, end, R_et=R, kf_dt_s=kf_dt, tau_s=tau,
                                max_gap_kf=10**9) is None
    # a link keeps the prior a restarted chain would start with; a gap beyond max_gap_kf, or
    # tau = 0, starts a new chain
    wp = FU.wingman_point(1, 6, means[5], covs[5], end, R_et=R, kf_dt_s=kf_dt, tau_s=tau,
                          max_gap_kf=1, with_start_prior=True)
    assert wp.kind == "wingman chain" and isinstance(wp.start_prior, gtsam.PriorFactorPoint3)
    for gap_kf, tau_s in ((2, tau), (1, 0.0)):
        wp = FU.wingman_point(1, 5 + gap_kf, means[5], covs[5], end, R_et=R, kf_dt_s=kf_dt,
                              tau_s=tau_s, max_gap_kf=1, with_start_prior=True)
        assert wp.kind == "wingman" and wp.start_prior is None


def test_gauss_markov_bias_transition_is_stationary():
    """Accelerometer bias: exact first-order Gauss-Markov (variance stays sigma^2); gyro: random
    walk with the Markov part's PSD (variance grows by 2 sigma^2 dt / tau per step)."""
    imu = _sensors()
    dt, n = 1.0, 30
    phi, sd = model.bias_transition(imu, dt)
    assert phi[:3] == pytest.approx(np.exp(-dt / imu.accel_markov_tau_s))
    assert np.all(phi[3:] == 1.0)
    s0 = model.bias_prior_sigmas(imu)
    keys = [K.bias_key(0, k) for k in range(n)]
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorConstantBias(keys[0], gtsam.imuBias.ConstantBias(),
                                            gtsam.noiseModel.Diagonal.Sigmas(s0)))
    vals = gtsam.Values()
    for key in keys:
        vals.insert(key, gtsam.imuBias.ConstantBias(np.full(3, 0.01), np.full(3, 1e-5)))
    for k in range(1, n):
        graph.add(model.bias_transition_factor(keys[k - 1], keys[k], phi, sd, vals))
    est = gtsam.LevenbergMarquardtOptimizer(graph, vals).optimize()
    var = np.diag(gtsam.Marginals(graph, est).marginalCovariance(keys[-1]))
    assert var[:3] == pytest.approx(np.full(3, imu.accel_markov_sd_m_s2**2), rel=1e-6)
    q_g = 2.0 * imu.gyro_markov_sd_rad_s**2 / imu.gyro_markov_tau_s
    assert var[3:] == pytest.approx(s0[3:] ** 2 + (n - 1) * q_g * dt, rel=1e-6)
    assert np.abs(est.atConstantBias(keys[-1]).vector()).max() < 1e-12
    # the factor's cost is that of b_k - phi b_{k-1} (sign and [acc, gyro] order)
    b1, b2 = np.r_[0.02, -0.01, 0.03, 1e-5, -2e-5, 3e-5], np.r_[0.01, 0.0, -0.02, 2e-5, 0.0, 1e-5]
    at = gtsam.Values()
    at.insert(keys[0], gtsam.imuBias.ConstantBias(b1[:3], b1[3:]))
    at.insert(keys[1], gtsam.imuBias.ConstantBias(b2[:3], b2[3:]))
    f = model.bias_transition_factor(keys[0], keys[1], phi, sd, vals)
    assert f.error(at) == pytest.approx(0.5 * np.sum(((b2 - phi * b1) / sd) ** 2), rel=1e-9)


def test_asymmetric_cauchy_is_one_sided():
    """The one-sided kernel down-weights ranges measured too long (NLOS) only."""
    vals = gtsam.Values()
    vals.insert(K.pose_key(0, 0), gtsam.Pose3())
    vals.insert(K.point_key(1, 0), np.array([10.0, 0.0, 0.0]))

    def cost(kernel, measured):
        f = gtsam.RangeFactor3D(K.pose_key(0, 0), K.point_key(1, 0), measured,
                                model.range_noise(0.1, kernel))
        return f.error(vals)

    gauss = cost(None, 11.0)  # 10 sigma either way: 50
    assert cost("acauchy", 11.0) < 0.2 * gauss  # too long: robust
    assert cost("acauchy", 9.0) == pytest.approx(cost(None, 9.0))  # too short: Gaussian
    assert cost("cauchy", 9.0) == pytest.approx(cost("cauchy", 11.0))  # symmetric kernel


@pytest.mark.parametrize("bad", [dict(solver="slidng"), dict(batch_optimizer="gn"),
                                 dict(kernel="cauchyy"), dict(window_s=0.0),
                                 dict(clock_model="tcxo"), dict(imu_bias_model="markov")])
def test_graph_config_rejects_unknown_settings(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        GraphConfig(**bad)


def test_ranges_are_moved_along_the_wingman_arc_not_its_update_jump():
    """Samples before a keyframe are moved to it along the wingman's propagated arc
    (extrapolated from its samples since the previous keyframe), not with its updated position
    at the keyframe: a quadratic arc is continued exactly and a jump at t_k is ignored."""
    kf_idx = np.array([0, 100, 200])
    uwb_idx = np.arange(0, 201, 10)
    t = uwb_idx.astype(float)
    arc = np.stack([0.5 + 0.01 * t, -2.0 + 0.003 * t**2, 7.0 - 0.02 * t], axis=1)
    wt = arc.copy()
    wt[10] += np.array([0.3, -0.2, 0.1])  # the wingman's update at keyframe 1 (t = 100)
    wt[20] += np.array([-0.1, 0.4, 0.2])
    for k, m_k in ((1, 10), (2, 20)):
        end = FU.wing_arc_end(wt, m_k, k, kf_idx, uwb_idx)
        assert end == pytest.approx(arc[m_k], abs=1e-9)
    assert np.all(FU.wing_arc_end(wt, 0, 0, kf_idx, uwb_idx) == wt[0])
