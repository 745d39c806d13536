"""GTSAM graphs: factors vs the simulator at truth, noise-free exactness, outages, agreement with
the EKF, failure recovery, robust-kernel direction, and the regression pin against the EKF."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgnav import geodesy
from fgnav.constants import C_M_PER_S
from fgnav.ekf import EkfConfig, run_cooperative, run_wingmen
from fgnav.graph import factors_uwb as FU
from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.settings import GraphSensorSettings, sensor_settings
from fgnav.graph.solver import GraphConfig, run_graph
from fgnav.metrics import position_metrics
from fgnav.pipelines import RunContext, get
from fgnav.rotations import quat_wxyz_to_dcm
from fgnav.scenario import load_scenario
from fgnav.sim import simulate

NOISE_FREE = [
    "imu.noise_free=true", "gnss.pr_sigma_m=0", "gnss.prr_sigma_mps=0", "init.pos_sd_m=0",
    "init.vel_sd_mps=0", "init.att_sd_deg=[0, 0, 0]", "gnss.clock_h0=0", "gnss.clock_h_2=0",
    "uwb.sigma_m=0", "uwb.nlos_links=0", "uwb.clock_drift_ratio=0",
]


@pytest.fixture(scope="module")
def noise_free_ds():
    return simulate(load_scenario("quick", NOISE_FREE, duration_s=40.0))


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


class _FailOnce:
    """Back-end test double: the first update that adds x(0, k) raises as gtsam does on an
    indeterminant system; everything else goes to the real back-end."""

    def __init__(self, inner, k):
        self.inner, self.key, self.armed = inner, K.pose_key(0, k), True

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def update(self, graph, values, stamps):
        if self.armed and values.exists(self.key):
            self.armed = False
            raise RuntimeError("Indeterminant linear system detected near variable 7")
        return self.inner.update(graph, values, stamps)


@pytest.mark.parametrize("solver", ["isam2", "fixedlag", "sliding"])
def test_failure_rebuild_keeps_the_wingman_chains_anchored(solver):
    """A forced failure at 30 s, with NLOS-like gaps in two links around it (one spans the
    sliding window's anchor at 30 s, so a chain continues from a point older than the anchor's
    keyframe through the re-anchoring at 35 s): the rebuild
    (QR, fixed-lag: the lag window only) gives nearly the same host position as the run
    without failure. Before the fixed-lag rebuild restarted chains cut by its window, their
    points floated (1.6 m at the rebuild, 6.7 m later, measured)."""
    ds = simulate(load_scenario("quick", ["uwb.nlos_links=0"], duration_s=60.0, seed=3))
    ctx = RunContext(ds)
    r = ds.uwb_range_m.copy()
    r[0, (ds.t_uwb_s > 22) & (ds.t_uwb_s <= 25)] = np.nan
    r[1, (ds.t_uwb_s > 27) & (ds.t_uwb_s <= 32)] = np.nan  # spans the sliding anchor at 30 s
    cfg = GraphConfig(solver=solver, fixed_lag_s=5.0, window_s=10.0)
    ref = run_graph(ds, cfg, "host", wingmen=ctx.wingmen, ranges=r).causal[0]
    out = run_graph(ds, cfg, "host", wingmen=ctx.wingmen, ranges=r,
                    wrap_backend=lambda backend: _FailOnce(backend, 30))
    assert [f["kind"] for f in out.info["failures"]] == ["indeterminant"]
    d = np.linalg.norm(out.causal[0].ecef - ref.ecef, axis=-1)[ref.t >= 30.0]
    assert d[0] < 0.3 and d.max() < 1.5, (d[0], d.max())


@pytest.mark.parametrize("hz", [0.5, 4.0])
def test_keyframe_rate_must_fit_gnss_and_uwb(hz, quick_ds):
    ctx = RunContext(quick_ds)
    with pytest.raises(ValueError, match="keyframe_hz"):
        run_graph(quick_ds, GraphConfig(keyframe_hz=hz), "host", wingmen=ctx.wingmen,
                  ranges=quick_ds.uwb_range_m)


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


@pytest.mark.parametrize("bias_model", ["random-walk", "gauss-markov"])
def test_noise_free_graph_reproduces_truth(noise_free_ds, bias_model):
    ds = noise_free_ds
    ctx = RunContext(ds)
    ranges = ds.uwb_range_m
    out = run_graph(ds, GraphConfig(imu_bias_model=bias_model), "host", wingmen=ctx.wingmen,
                    ranges=ranges)
    for sol in (out.causal[0], out.smoothed[0]):
        m = position_metrics(sol, ds, warmup_s=0.0)
        assert m.rmse_3d_m < 1e-3, m  # 1 mm: noise-free sensors, exact models


def test_zero_satellites_for_30s_continues():
    ds = simulate(load_scenario("quick", ["gnss.outage_start_s=50", "gnss.outage_duration_s=30",
                                          "uwb.nlos_links=0"], duration_s=120.0))
    out = run_graph(ds, GraphConfig(), "host")
    sol = out.causal[0]
    k = np.rint(sol.t / ds.dt_imu).astype(int)
    err = np.linalg.norm(sol.ecef - ds.truth.ecef_m[0, k], axis=-1)
    assert np.all(np.isfinite(err))
    during = err[(sol.t >= 50) & (sol.t < 80)]
    after = err[sol.t >= 110]
    assert during.max() < 200.0  # coasting on the IMU for 30 s
    assert after.max() < 5.0  # back on GNSS


def test_host_graph_agrees_with_ekf_one_wingman_los():
    """Same information, same answer: one wingman, LOS ranges, keyframes at the UWB rate."""
    ds = simulate(load_scenario("quick", ["swarm.wingmen=1", "uwb.nlos_links=0",
                                          "gnss.host_visible=3", "graph.keyframe_hz=10"],
                                duration_s=120.0, seed=4))
    cfg = EkfConfig()
    wingmen = run_wingmen(ds, cfg)
    ekf = run_cooperative(ds, wingmen, cfg)
    g = get("isam2:none").run(RunContext(ds, ds.scenario.estimators))[0].host
    t = ds.t_gnss_s[ds.t_gnss_s >= 60]
    d = np.linalg.norm(g.ecef[g.at(t)] - ekf.ecef[ekf.at(t)], axis=-1)
    e_ekf = position_metrics(ekf, ds).rmse_3d_m
    e_g = position_metrics(g, ds).rmse_3d_m
    # The two causal estimates differ by far less than either's error (linearisation and the
    # Doppler/clock formulation differ; the information is the same).
    assert np.sqrt(np.mean(d**2)) < 0.5 * e_ekf, (np.sqrt(np.mean(d**2)), e_ekf, e_g)
    assert e_g == pytest.approx(e_ekf, rel=0.5)


@pytest.mark.parametrize("solver", ["isam2", "sliding"])
def test_indeterminant_system_is_caught_and_recovered(solver):
    """With the implicit-drift clock at its exact sigma, Cholesky meets an indeterminant system
    (measured at the third keyframe); the run records it, rebuilds with QR, and finishes
    accurately -- the sliding window's re-anchorings included (they go on with QR)."""
    ds = simulate(load_scenario("quick", ["uwb.nlos_links=0"], duration_s=70.0))
    out = run_graph(ds, GraphConfig(solver=solver, window_s=10.0, fixed_lag_s=5.0,
                                    clock_model="second-difference", clock_sd_floor_s=0.0,
                                    factorization="CHOLESKY"), "host")
    if solver == "sliding":
        assert out.info["reanchors"] == 6  # anchors at 10, ..., 60 s, each used 5 s later
    fails = out.info["failures"]
    assert fails and fails[0]["kind"] == "indeterminant"
    assert fails[0]["key"].startswith(("b[", "c[", "x[", "v["))
    assert "t_s" in fails[0] and fails[0]["recovery"].startswith("rebuild")
    assert position_metrics(out.causal[0], ds, warmup_s=10.0).rmse_3d_m < 2.0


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


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_regression_best_graph_beats_thesis_ekf_on_quick(seed):
    """The pin users run: on quick.toml the best graph pipeline (iSAM2, causal, on the ranges the
    ch. 5 detector did not flag) beats every thesis EKF pipeline, causal against causal.

    Over 300 s (240 s scored after the warm-up), not quick's 120 s: 60 s scored hold about one
    wingman-error correlation time, and one realisation then decides. Measured with the error
    chain bridging NLOS gaps: seed 1 scores 0.425 m on 120 s against ekf:detect 0.367 m (0.358 m
    with chains restarted at every gap), while on 300 s it is 0.270 m against 0.364 m (restarted
    chains 0.289 m), and on 600 s 0.250 m against 0.308 m."""
    ds = simulate(load_scenario("quick", seed=seed, duration_s=300.0))
    ctx = RunContext(ds)
    rmse = {}
    for name in ("ekf:none", "ekf:detect", "ekf:irwgh", "isam2:flag"):
        rmse[name] = position_metrics(get(name).run(ctx)[0].host, ctx.ds).rmse_3d_m
    best_ekf = min(rmse["ekf:none"], rmse["ekf:detect"], rmse["ekf:irwgh"])
    assert rmse["isam2:flag"] < best_ekf, rmse


def test_batch_gnc_runs_and_rejects_nlos():
    """GNC (batch) on raw ranges: the graph holds non-noise-model clock factors, which GNC must
    be told to accept; the result is far below the raw-range EKF's error."""
    ds = simulate(load_scenario("quick", duration_s=90.0))
    ctx = RunContext(ds)
    gnc = get("batch:gnc").run(ctx)
    assert [r.mode for r in gnc] == ["smoothed"]
    raw = position_metrics(get("ekf:none").run(ctx)[0].host, ctx.ds).rmse_3d_m
    assert position_metrics(gnc[0].host, ctx.ds).rmse_3d_m < 0.1 * raw


@pytest.fixture(scope="module")
def quick_ds():
    return simulate(load_scenario("quick", duration_s=90.0, seed=3))


def test_gaussian_ranges_merge_into_one_factor_per_link_and_keyframe(quick_ds):
    """Cleaned (Gaussian) ranges: the samples of one link at one keyframe become one factor,
    and the solution is that of one factor per sample (a Huber kernel 1e6 sigmas wide keeps
    them separate and is Gaussian)."""
    ds = quick_ds
    ctx = RunContext(ds)
    ranges = np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m)
    # Relinearising every update makes iSAM2 independent of how the cost is split into
    # factors (with the default threshold its relinearisation decisions differ by ~1 cm).
    tight = dict(relinearize_threshold=0.01, relinearize_skip=1)
    merged = run_graph(ds, GraphConfig(**tight), "host", wingmen=ctx.wingmen, ranges=ranges)
    single = run_graph(ds, GraphConfig(kernel="huber", kernel_width=1e6, **tight), "host",
                       wingmen=ctx.wingmen, ranges=ranges)
    assert merged.info["uwb_samples"] == single.info["uwb_samples"] > 0
    n_uwb_single = single.info["factors"] - merged.info["factors"]
    assert n_uwb_single > 0.8 * single.info["uwb_samples"]  # ~9 of 10 samples merged away
    for a, b in ((merged.causal[0], single.causal[0]), (merged.smoothed[0], single.smoothed[0])):
        assert np.max(np.linalg.norm(a.ecef - b.ecef, axis=-1)) < 1e-3


@pytest.mark.parametrize("mode", ["host", "swarm"])
def test_sliding_window_isam2_follows_full_isam2(quick_ds, mode):
    """The sliding-window iSAM2 re-anchored on marginal priors (window 20 s, lag 5 s) follows
    the causal solution of the full-history iSAM2. Both relinearise every update here (with the
    default threshold the full history keeps stale linearisation points, which each
    re-anchoring refreshes: a difference of the full iSAM2, not of the marginals). What is
    left is the linearisation point each marginal freezes: measured, 1-4 cm on the host, and
    up to 0.25 m on one wingman whose first marginal (20 s) froze a not yet converged state,
    until the next re-anchoring (45 s); per UAV the RMSE stays within 6 %."""
    ds = quick_ds
    ctx = RunContext(ds)
    ranges = np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m)
    wingmen = ctx.wingmen if mode == "host" else None
    tight = dict(relinearize_threshold=0.01, relinearize_skip=1)
    full = run_graph(ds, GraphConfig(**tight), mode, wingmen=wingmen, ranges=ranges)
    slid = run_graph(ds, GraphConfig(solver="sliding", window_s=20.0, fixed_lag_s=5.0, **tight),
                     mode, wingmen=wingmen, ranges=ranges)
    assert slid.info["reanchors"] == 4 and not slid.info["failures"]
    assert slid.smoothed is None
    e_full, e_slid, diff = [], [], []
    for a, b in zip(full.causal, slid.causal, strict=True):
        sel = a.t >= 30.0
        d = np.linalg.norm(a.ecef[sel] - b.ecef[sel], axis=-1)
        diff.append(np.sqrt(np.mean(d**2)))
        e_full.append(position_metrics(a, ds, warmup_s=30.0).rmse_3d_m)
        e_slid.append(position_metrics(b, ds, warmup_s=30.0).rmse_3d_m)
        assert np.all(np.isfinite(b.cov_ecef[5:]))
    assert diff[0] < 0.15 * e_full[0], (diff[0], e_full[0])  # the host
    assert np.allclose(e_slid, e_full, rtol=0.1), (e_slid, e_full)
    assert np.mean(e_slid) == pytest.approx(np.mean(e_full), rel=0.05)


@pytest.mark.parametrize(("mode", "clock_model"), [
    ("host", "drift"), ("host", "second-difference"), ("swarm", "drift")])
def test_reanchoring_keeps_estimate_and_covariance(mode, clock_model):
    """Near-linear case (noise-free IMU, small sensor noise, exact initial state, relinearised
    every update, no wildfire threshold: the default 0.01 leaves ~1 cm unpropagated): a
    re-anchoring replaces the history by its marginal, so the newest estimate
    and the joint covariance of the newest pose and clock keys must not change. A boundary key
    left out grows the covariance, information counted twice shrinks it. (The swarm with the
    former second-difference clock keeps its covariances too, but its newest positions move by
    up to 1.7 cm at a re-anchoring, measured and not explained; that model is not the
    default.)"""
    ds = simulate(load_scenario("quick", [
        "imu.noise_free=true", "gnss.pr_sigma_m=0.3", "gnss.prr_sigma_mps=0.01",
        "init.pos_sd_m=0.01", "init.vel_sd_mps=0.001", "init.att_sd_deg=[0.001, 0.001, 0.001]",
        "uwb.nlos_links=0"], duration_s=40.0, seed=2))
    ctx = RunContext(ds)
    uavs = [0] if mode == "host" else list(range(ds.n_uavs))
    checks = []

    class Watch:
        """Reads the newest estimate and covariance around every re-anchoring."""

        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def after_update(self, k, t_k, boundary):
            keys = [K.pose_key(u, k) for u in uavs] + [K.clock_key(u, k) for u in uavs]
            if clock_model == "drift":
                keys += [K.clock_back_key(u, k) for u in uavs]

            def state():
                pos = [self.inner.pose(K.pose_key(u, k)).translation() for u in uavs]
                return np.array(pos), self.inner.joint_covariance(keys)

            before = state()
            moved = self.inner.after_update(k, t_k, boundary)
            if moved:
                checks.append((before, state()))
            return moved

    out = run_graph(ds, GraphConfig(solver="sliding", window_s=10.0, fixed_lag_s=5.0,
                                    clock_model=clock_model, relinearize_threshold=0.01,
                                    relinearize_skip=1, wildfire=1e-6), mode,
                    wingmen=ctx.wingmen if mode == "host" else None,
                    ranges=ds.uwb_range_m, wrap_backend=Watch)
    assert out.info["reanchors"] == 3
    assert len(checks) == 3
    for (p0, c0), (p1, c1) in checks:
        assert np.max(np.linalg.norm(p1 - p0, axis=-1)) < 1e-3
        sd0, sd1 = np.sqrt(np.diag(c0)), np.sqrt(np.diag(c1))
        assert np.max(np.abs(sd1 / sd0 - 1.0)) < 5e-3, np.max(np.abs(sd1 / sd0 - 1.0))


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
