"""Thesis-baseline EKF, model pieces: geodesy kernels, F against finite differences of the
mechanization, discretisation, measurement rows, process noise, the Schmidt update, validation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgnav import ekf, geodesy
from fgnav.constants import C_M_PER_S
from fgnav.ekf import kernels as K
from fgnav.ekf import model as M
from fgnav.ekf import noise as ekf_noise
from fgnav.measurements import SensorSpec
from fgnav.rotations import exp_so3, log_so3
from fgnav.scenario import load_scenario

# ---- tier 1: model pieces against closed forms and finite differences -----------------------


def test_scalar_geodesy_kernels_match_fgnav_geodesy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        lla = np.array([rng.uniform(-1.4, 1.4), rng.uniform(-3, 3), rng.uniform(-100, 5000)])
        r, J, R = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
        M._lla_to_ecef(lla, r)
        M._jac_ecef_lla(lla, J)
        M._R_en(lla, R)
        np.testing.assert_allclose(r, geodesy.lla_to_ecef(lla), rtol=0, atol=1e-8)  # 10 nm
        np.testing.assert_allclose(J, geodesy.jacobian_ecef_wrt_lla(lla), rtol=1e-14, atol=1e-9)
        np.testing.assert_allclose(R, geodesy.R_en_from_lla(lla), atol=1e-15)
        # radii derivatives and gravity gradient vs central differences
        d = 1e-6
        R_M, R_N, dR_M, dR_N = M._radii_d(lla[0])
        (Mp, Np), (Mm, Nm) = geodesy.radii(lla[0] + d), geodesy.radii(lla[0] - d)
        assert math.isclose(dR_M, (Mp - Mm) / (2 * d), rel_tol=1e-6, abs_tol=1e-3)
        assert math.isclose(dR_N, (Np - Nm) / (2 * d), rel_tol=1e-6, abs_tol=1e-3)
        g, dg_dlat, dg_dh = M._gravity_d(lla[0], lla[2])
        assert math.isclose(g, geodesy.normal_gravity(lla[0], lla[2]), rel_tol=1e-14)
        num_lat = (geodesy.normal_gravity(lla[0] + d, lla[2])
                   - geodesy.normal_gravity(lla[0] - d, lla[2])) / (2 * d)
        num_h = (geodesy.normal_gravity(lla[0], lla[2] + 1.0)
                 - geodesy.normal_gravity(lla[0], lla[2] - 1.0)) / 2.0
        assert abs(dg_dlat - num_lat) < 1e-7  # m/s^2/rad; the gradient is ~0.05 sin(2 lat)
        assert abs(dg_dh - num_h) < 1e-12  # m/s^2/m; the free-air gradient is ~3.1e-6


# Nonlinear continuous-time mechanization written out independently of fgnav.ekf.model (it
# uses only fgnav.geodesy), to check F by finite differences.
def _nav_derivatives(lla, v, w_b, f_b, C):
    R_M, R_N = geodesy.radii(lla[0])
    w_ie = geodesy.omega_ie_n(lla)
    w_en = geodesy.omega_en_n(lla, v)
    lla_dot = np.array(
        [v[1] / (R_M + lla[2]), v[0] / ((R_N + lla[2]) * np.cos(lla[0])), v[2]]
    )
    v_dot = C @ f_b - np.cross(2 * w_ie + w_en, v) + geodesy.gravity_n(lla)
    return lla_dot, v_dot, w_ie + w_en


def _error_rate(x_true, dx, w_b, f_b, tau_g, tau_a):
    """d/dt of the error state (estimate minus truth) when the estimate is x_true (+) dx.

    The estimate's IMU input is corrected by its bias estimates: ``w_b - (dbg_c + dbg_m)``,
    ``f_b - dba`` (the filter's correction; the estimates err by dx's bias part). Position and
    velocity rates are differences of the nonlinear derivatives; the tilt rate is a central
    difference in time of ``-log(C_est C_true^T)`` over +-eps.
    """
    lla, v, C = x_true
    lla_e = lla + dx[M.POS]
    v_e = v + dx[M.VEL]
    C_e = exp_so3(-dx[M.ATT]) @ C
    w_e = w_b - dx[M.BG_CONST] - dx[M.BG_MARKOV]
    f_e = f_b - dx[M.BA_MARKOV]
    lla_dot, v_dot, w_in = _nav_derivatives(lla, v, w_b, f_b, C)
    lla_dot_e, v_dot_e, w_in_e = _nav_derivatives(lla_e, v_e, w_e, f_e, C_e)
    eps = 1e-2  # s

    def phi_at(t):
        Ct = exp_so3(-w_in * t) @ C @ exp_so3(w_b * t)
        Ct_e = exp_so3(-w_in_e * t) @ C_e @ exp_so3(w_e * t)
        return -log_so3(Ct_e @ Ct.T)

    out = np.zeros(M.N_STATES)
    out[M.ATT] = (phi_at(eps) - phi_at(-eps)) / (2 * eps)
    out[M.VEL] = v_dot_e - v_dot
    out[M.POS] = lla_dot_e - lla_dot
    out[M.BG_MARKOV] = -dx[M.BG_MARKOV] / tau_g
    out[M.BA_MARKOV] = -dx[M.BA_MARKOV] / tau_a
    out[M.CLK_BIAS] = dx[M.CLK_DRIFT]
    return out


def test_error_dynamics_F_matches_nonlinear_mechanization():
    """F against the derivative of the error between two nonlinear mechanizations (central
    differences in each error-state direction)."""
    lla = np.array([0.6, 1.9, 850.0])
    v = np.array([35.0, -22.0, 3.0])
    C = exp_so3(np.array([0.05, -0.08, 2.1]))
    w_b = np.array([0.01, -0.02, 0.15])
    f_b = np.array([0.8, 1.5, 9.9])
    tau_g, tau_a = 3600.0, 1800.0
    F = np.zeros((20, 20))
    M.error_dynamics(lla, v, C, C @ f_b, 1 / tau_g, 1 / tau_a, F)
    step = np.array([1e-4] * 3 + [0.1] * 3 + [1e-5, 1e-5, 50.0] + [1e-5] * 6 + [1e-3] * 3
                    + [10.0, 1.0])
    F_num = np.empty((20, 20))
    for j in range(20):
        dx = np.zeros(20)
        dx[j] = step[j]
        F_num[:, j] = (_error_rate((lla, v, C), dx, w_b, f_b, tau_g, tau_a)
                       - _error_rate((lla, v, C), -dx, w_b, f_b, tau_g, tau_a)) / (2 * step[j])
    # Absolute resolution of the differences per row group (round-off of the differenced
    # quantities over the steps above): tilt rows ~3e-10 [1/s], velocity rows ~1e-10, position
    # rows ~1e-16. The smallest entries that matter (earth rate x dlat ~4e-5 1/s, the gravity
    # gradient 3e-6 1/s^2, dR_M/dlat terms ~3e-8 1/s) sit far above these.
    atol = np.full(20, 1e-12)
    atol[M.ATT], atol[M.VEL], atol[M.POS] = 1e-9, 1e-9, 1e-14
    for i in range(20):
        np.testing.assert_allclose(F[i], F_num[i], rtol=1e-4, atol=atol[i],
                                   err_msg=f"row {M.STATE_NAMES[i]}")


def test_transition_and_covariance_step_match_dense_formulas():
    rng = np.random.default_rng(1)
    F = np.zeros((20, 20))
    M.error_dynamics(np.array([0.5, 2.0, 300.0]), np.array([10.0, 20.0, 1.0]),
                     exp_so3(np.array([0.1, -0.2, 1.0])), np.array([0.3, -0.2, 9.8]),
                     1 / 3600, 1 / 1800, F)
    for dt in (0.01, 1.0):
        Phi = np.zeros((20, 20))
        M.transition(F, dt, Phi)
        Phi_ref = np.eye(20) + F * dt + F @ F * dt**2 / 2
        np.testing.assert_allclose(Phi, Phi_ref, rtol=0, atol=1e-15)
        A = rng.standard_normal((20, 20))
        P0 = A @ A.T
        P0 = 0.5 * (P0 + P0.T)
        q = rng.uniform(0.0, 1.0, 20)
        Qc = np.diag(q)
        Qc[18:, 18:] = 0.0
        Qd = (Phi_ref @ Qc @ Phi_ref.T + Qc) * dt / 2  # trapezoid (van Loan, 2nd order)
        Qd[18, 18] = q[18] * dt + q[19] * dt**3 / 3  # exact clock (Brown & Hwang 9.3)
        Qd[18, 19] = Qd[19, 18] = q[19] * dt**2 / 2
        Qd[19, 19] = q[19] * dt
        P = P0.copy()
        M.propagate_cov(P, Phi, q, dt)
        np.testing.assert_allclose(P, Phi_ref @ P0 @ Phi_ref.T + Qd, rtol=1e-13, atol=1e-13)
        assert np.array_equal(P, P.T)
        X = rng.standard_normal((20, 6))
        X_ref = Phi_ref @ X
        M.propagate_cross(X, Phi)
        np.testing.assert_allclose(X, X_ref, rtol=1e-14, atol=1e-13)


def _fd_rows(fun, x0, steps):
    """Central-difference Jacobian of ``fun`` (returns (m,)) w.r.t. x0 (n,)."""
    cols = []
    for j, h in enumerate(steps):
        d = np.zeros_like(x0)
        d[j] = h
        cols.append((fun(x0 + d) - fun(x0 - d)) / (2 * h))
    return np.stack(cols, axis=-1)


def test_gnss_rows_match_finite_differences_through_error_state(quick_ds):
    """H of pseudorange and rate vs finite differences of the measurement function through the
    error state -> (lat, lon, h), v_n, clock -> ECEF chain (independent numpy models)."""
    ds = quick_ds
    e = 30
    vis = np.isfinite(ds.gnss_pr_m[0, e])
    sat_r, sat_v = ds.gnss_sat_ecef_m[e, vis], ds.gnss_sat_vel_ecef_mps[e, vis]
    lla = ds.init_lla[0] + np.array([1e-6, -2e-6, 15.0])
    v_n = np.array([21.0, -13.0, 1.5])
    clk = np.array([120.0, -3.0])
    z_pr, H_pr, z_prr, H_prr = ekf.gnss_rows(lla, v_n, clk, sat_r, sat_v)

    def unpack(x):  # error state -> perturbed estimate (estimate minus truth convention)
        return lla + x[M.POS], v_n + x[M.VEL], clk + x[M.CLK]

    def h_pr(x):
        p, _, c = unpack(x)
        return np.linalg.norm(sat_r - geodesy.lla_to_ecef(p), axis=-1) + c[0]

    def h_prr(x):
        p, v, c = unpack(x)
        d = sat_r - geodesy.lla_to_ecef(p)
        u = d / np.linalg.norm(d, axis=-1, keepdims=True)
        v_e = geodesy.R_en_from_lla(p) @ v
        return np.einsum("sk,sk->s", sat_v - v_e, u) + c[1]

    np.testing.assert_allclose(z_pr, h_pr(np.zeros(20)), rtol=0, atol=1e-6)  # 1 um
    np.testing.assert_allclose(z_prr, h_prr(np.zeros(20)), rtol=0, atol=1e-9)
    steps = np.array([1e-6] * 3 + [1e-3] * 3 + [1e-8, 1e-8, 1e-2] + [1e-6] * 9 + [1e-2, 1e-3])
    J_pr = _fd_rows(h_pr, np.zeros(20), steps)
    J_prr = _fd_rows(h_prr, np.zeros(20), steps)
    # lat/lon columns are ~6.4e6 m/rad; 1e-8 rad steps resolve them to ~1e-6 relative.
    np.testing.assert_allclose(H_pr, J_pr, rtol=1e-6, atol=1e-6)
    # rate w.r.t. position is ~1e-4 (m/s)/m, w.r.t. lat/lon ~ 1e3 (m/s)/rad.
    np.testing.assert_allclose(H_prr, J_prr, rtol=1e-5, atol=1e-7)
    assert np.all(H_pr[:, M.ATT] == 0) and np.all(H_prr[:, M.BG_CONST.start:18] == 0)

    # the plain ECEF models agree with the error-state rows through J and R_en
    J = geodesy.jacobian_ecef_wrt_lla(lla)
    R_en = geodesy.R_en_from_lla(lla)
    r_rx = geodesy.lla_to_ecef(lla)
    for s in range(sat_r.shape[0]):
        z, h = ekf.pseudorange_model(r_rx, sat_r[s], clk[0])
        assert z == pytest.approx(z_pr[s], abs=1e-6)
        np.testing.assert_allclose(h[:3] @ J, H_pr[s, M.POS], rtol=1e-12, atol=1e-9)
        z, h = ekf.pseudorange_rate_model(r_rx, R_en @ v_n, sat_r[s], sat_v[s], clk[1])
        assert z == pytest.approx(z_prr[s], abs=1e-9)
        np.testing.assert_allclose(h[3:6] @ R_en, H_prr[s, M.VEL], rtol=1e-12, atol=1e-12)


def test_range_rows_match_finite_differences_through_error_state(quick_ds):
    ds = quick_ds
    lla = ds.init_lla[0]
    r_w = ds.truth.ecef_m[1:, 0] + 0.7  # any wingman positions
    rho, H, e = ekf.range_rows(lla, r_w)

    def h(x):
        return np.linalg.norm(geodesy.lla_to_ecef(lla + x[M.POS]) - r_w, axis=-1)

    steps = np.full(20, 1e-6)
    steps[M.POS] = (1e-9, 1e-9, 1e-3)
    np.testing.assert_allclose(rho, h(np.zeros(20)), rtol=0, atol=1e-9)
    # columns ~6.4e6 m/rad for lat/lon: 1e-9 rad steps (6 mm) resolve them to ~1e-7.
    np.testing.assert_allclose(H, _fd_rows(h, np.zeros(20), steps), rtol=1e-6, atol=1e-6)
    for i in range(r_w.shape[0]):
        z, row = ekf.range_model(geodesy.lla_to_ecef(lla), r_w[i])
        assert z == pytest.approx(rho[i], abs=1e-9)
        np.testing.assert_allclose(row, e[i], atol=1e-12)
        np.testing.assert_allclose(row @ geodesy.jacobian_ecef_wrt_lla(lla), H[i, M.POS],
                                   rtol=1e-12, atol=1e-9)


def test_process_noise_and_initial_covariance_units():
    s = load_scenario("thesis_8sats")
    spec = SensorSpec.from_scenario(s)
    q = ekf_noise.process_noise(spec)
    assert q[M.ATT] == pytest.approx([s.imu.gyro_arw_rpsd**2] * 3)
    assert q[M.BA_MARKOV][0] == pytest.approx(
        2 * (0.01 * 9.80665) ** 2 / 1800.0
    )
    assert np.all(q[M.POS] == 0) and np.all(q[M.BG_CONST] == 0)
    assert q[M.CLK_BIAS] == pytest.approx(s.gnss.clock_h0 / 2 * C_M_PER_S**2)
    assert q[M.CLK_DRIFT] == pytest.approx(2 * math.pi**2 * s.gnss.clock_h_2 * C_M_PER_S**2)
    lla0 = np.array([0.5, 2.0, 300.0])
    P0 = ekf_noise.initial_covariance(spec, lla0)
    J = geodesy.jacobian_ecef_wrt_lla(lla0)
    R = geodesy.R_en_from_lla(lla0)
    cov_enu = R.T @ J @ P0[M.POS, M.POS] @ J.T @ R
    # pos_sd_m is per ENU axis: the (lat, lon, h) sigmas map back to 3 m on E, N and U.
    np.testing.assert_allclose(np.sqrt(np.diag(cov_enu)), [3.0, 3.0, 3.0], rtol=1e-12)
    assert math.sqrt(P0[M.CLK_BIAS, M.CLK_BIAS]) == pytest.approx(1e-6 * C_M_PER_S)


def test_schmidt_update_with_white_wingman_reduces_to_thesis_inflation():
    """With zero host-wingman cross-covariance a consider-state update is exactly the thesis'
    R + e^T P_i e update (sec. 4.3)."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((20, 20))
    P = A @ A.T * 1e-2
    B = rng.standard_normal((3, 3))
    P_i = B @ B.T
    e = rng.standard_normal(3)
    e /= np.linalg.norm(e)
    h = np.zeros(20)
    h[6:9] = rng.standard_normal(3)
    counts = np.zeros(K.N_CNT, dtype=np.int64)
    P1, dx1 = P.copy(), np.zeros(20)
    K.scalar_update(P1, np.zeros((20, 0)), np.zeros((0, 0)), dx1, h, -1, np.zeros(3), 0.4,
                    0.0225 + e @ P_i @ e, counts)
    P2, dx2 = P.copy(), np.zeros(20)
    Pxc, Pcc = np.zeros((20, 6)), np.zeros((6, 6))
    Pcc[3:, 3:] = P_i
    K.scalar_update(P2, Pxc, Pcc, dx2, h, 3, -e, 0.4, 0.0225, counts)
    np.testing.assert_allclose(P2, P1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(dx2, dx1, rtol=1e-12)
    # Joseph form result equals the textbook short form for the optimal gain
    s = P @ h
    S = h @ s + 0.0225 + e @ P_i @ e
    np.testing.assert_allclose(P1, P - np.outer(s, s) / S, rtol=1e-10, atol=1e-14)
    # and the cross-covariance became -K (P_cc h_c)^T for wingman 2's block only
    np.testing.assert_allclose(Pxc[:, :3], 0.0)
    np.testing.assert_allclose(Pxc[:, 3:], -np.outer(s / S, -P_i @ e), rtol=1e-12)


def test_config_validation():
    with pytest.raises(ValueError, match="wingman_error_tau_s"):
        ekf.EkfConfig(wingman_error_tau_s=-1.0)
    with pytest.raises(ValueError, match="uwb_sigma_m"):
        ekf.EkfConfig(uwb_sigma_m=-0.1)
    ekf.EkfConfig(wingman_error_tau_s=math.inf)  # random-constant wingman errors: allowed
