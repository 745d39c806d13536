"""Numba kernels of the closed-loop EKF: propagation, sequential Joseph updates, feedback.

The nominal (total) state of one UAV lives in plain arrays that the kernels update in place:

``lla`` (3,)
    lat [rad], lon [rad], h [m];
``v_n`` (3,)
    ENU velocity [m/s];
``C_nb`` (3, 3)
    attitude body RFU -> ENU;
``bias`` (9,)
    IMU bias estimates: gyro constant drift (0:3) [rad/s], gyro Markov drift (3:6) [rad/s],
    accelerometer Markov bias (6:9) [m/s^2];
``clk`` (2 + S_e,)
    receiver clock bias c*dt [m] and drift [m/s], then the estimate of each satellite's
    correlated pseudorange error [m] (S_e = 0 without ``EkfConfig.gnss_error_states``, else
    the number of satellites the UAV tracks in the run, :mod:`fgnav.ekf.model`);
``P`` (20 + S_e, 20 + S_e)
    error covariance in the layout of :mod:`fgnav.ekf.model`.

The error state is zero between updates (closed loop: every update is fed back at once), so only
P is propagated. The cooperative host adds Schmidt-Kalman consider states (the wingmen's position
errors, never estimated): their cross-covariance ``Pxc`` (20 + S_e, 3W) with the filter
states and
their covariance ``Pcc`` (3W, 3W); every kernel takes them, with ``3W = 0`` for a plain filter.
The INS step is :func:`fgnav.ins._step` (the package's mechanization), fed with bias-corrected
IMU samples.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from fgnav import ins
from fgnav.ekf import model as _m
from fgnav.ekf import rows as _r

# Indices into the float parameter vector ``prm``.
PRM_DT = 0  # IMU interval [s]
PRM_NCOV = 1  # IMU samples per covariance step [-]
PRM_INV_TAU_G = 2  # 1 / gyro Markov tau [1/s]
PRM_INV_TAU_A = 3  # 1 / accel Markov tau [1/s]
PRM_DECAY_G = 4  # exp(-dt / tau_g): per-sample decay of the Markov drift estimate
PRM_DECAY_A = 5  # exp(-dt / tau_a)
PRM_VAR_PR = 6  # pseudorange variance [m^2]
PRM_VAR_PRR = 7  # pseudorange-rate variance [m^2/s^2]
PRM_USE_PRR = 8  # 1.0: use pseudorange rates
PRM_VAR_UWB = 9  # UWB LOS range variance [m^2]
PRM_INFLATE = 10  # 1.0: add e^T P_i e to the range variance (thesis 4.3; no consider states)
PRM_DECAY_E = 11  # exp(-dt / tau_e): per-sample decay of the pseudorange-error estimates
PRM_VAR_E = 12  # steady-state variance of a pseudorange-error state [m^2]
N_PRM = 13

# Indices into the int64 counter vector ``counts``.
CNT_GNSS_EPOCHS = 0  # GNSS epochs processed (incl. those with no satellite)
CNT_PR = 1  # pseudoranges used
CNT_PRR = 2  # pseudorange rates used
CNT_REJECTED = 3  # scalar updates skipped (innovation variance not positive / not finite)
CNT_LAST_NSAT = 4  # tracked satellites at the latest GNSS epoch
CNT_UWB_USED = 5  # UWB ranges used
CNT_UWB_SKIPPED = 6  # UWB ranges skipped (NaN from the processor or degenerate geometry)
CNT_COV_STEPS = 7  # covariance propagation steps
N_CNT = 8

# Integer and boolean arguments that jitted code passes to other jitted functions are numpy
# scalars, not literals: numba compiles a separate specialisation for every literal value.
NO_CONSIDER = np.int64(-1)  # scalar_update's ``ic`` when the row has no consider states


@numba.njit(cache=True, nogil=True)
def propagate(lla, v_n, C_nb, bias, clk, P, Pxc, gyro, accel, k0, k1, q_c, prm, counts):
    """Mechanize IMU samples ``k0 .. k1-1`` and propagate P, moving the state t_k0 -> t_k1.

    The covariance steps span ``prm[PRM_NCOV]`` samples (cut at ``k1``); each uses F at the
    nominal state at the start of its interval with the mean bias-corrected specific force over
    the interval (:func:`fgnav.ekf.model.error_dynamics`), then ``transition`` and
    ``propagate_cov`` with dt = the interval length. ``Pxc`` (20 + S_e, nc), the
    cross-covariance with consider states (nc = 0 without them), is propagated as ``Phi Pxc``;
    pseudorange-error states (S_e > 0) by :func:`fgnav.ekf.model.propagate_gnss_errors`, their
    estimates decaying by ``prm[PRM_DECAY_E]`` per sample.
    """
    dt = prm[PRM_DT]
    n_cov = int(prm[PRM_NCOV])
    dec_g, dec_a, dec_e = prm[PRM_DECAY_G], prm[PRM_DECAY_A], prm[PRM_DECAY_E]
    n_err = P.shape[0] - _m.GNSS_ERR0
    F = np.empty((_m.N_STATES, _m.N_STATES))
    Phi = np.empty((_m.N_STATES, _m.N_STATES))
    lla0 = np.empty(3)
    v0 = np.empty(3)
    C0 = np.empty((3, 3))
    w_b = np.empty(3)
    f_b = np.empty(3)
    f_sum = np.empty(3)
    k = k0
    while k < k1:
        n = min(n_cov, k1 - k)
        lla0[:] = lla
        v0[:] = v_n
        C0[:, :] = C_nb
        f_sum[:] = 0.0
        for kk in range(k, k + n):
            for i in range(3):
                w_b[i] = gyro[kk, i] - bias[i] - bias[3 + i]
                f_b[i] = accel[kk, i] - bias[6 + i]
            for i in range(3):
                f_sum[i] += C_nb[i, 0] * f_b[0] + C_nb[i, 1] * f_b[1] + C_nb[i, 2] * f_b[2]
            ins._step(lla, v_n, C_nb, w_b, f_b, dt)
            for i in range(3):
                bias[3 + i] *= dec_g
                bias[6 + i] *= dec_a
            clk[0] += clk[1] * dt
            for s in range(n_err):
                clk[2 + s] *= dec_e
        _m.error_dynamics(
            lla0, v0, C0, f_sum / n, prm[PRM_INV_TAU_G], prm[PRM_INV_TAU_A], F
        )
        _m.transition(F, n * dt, Phi)
        _m.propagate_cov(P, Phi, q_c, n * dt)
        if Pxc.shape[1] > 0:
            _m.propagate_cross(Pxc, Phi)
        if n_err > 0:
            _m.propagate_gnss_errors(P, Pxc, Phi, dec_e**n, prm[PRM_VAR_E])
        counts[CNT_COV_STEPS] += 1
        k += n


@numba.njit(cache=True)
def scalar_update(P, Pxc, Pcc, dx, h, ic, h_c, innov, r_var, counts):
    """One scalar (Schmidt-)Kalman update of (dx, P, Pxc) in place; returns False if skipped.

    Parameters
    ----------
    P : ndarray, shape (n, n)
        Error covariance of the estimated states.
    Pxc : ndarray, shape (n, nc)
        Cross-covariance with the consider states (nc may be 0).
    Pcc : ndarray, shape (nc, nc)
        Consider-state covariance (not updated: Schmidt-Kalman).
    dx : ndarray, shape (n,)
        Error-state estimate accumulated over the sequential updates of one epoch.
    h : ndarray, shape (n,)
        Measurement row on the estimated states, linearised at the epoch's prior (so the
        sequential scalar updates equal one batch update with a diagonal R when nc = 0).
    ic : int
        First index of the 3 consider states the measurement depends on; -1 for none.
    h_c : ndarray, shape (3,)
        Row on those consider states (ignored when ic < 0).
    innov : float
        ``z_hat(prior) - z``; the residual used is ``innov - h . dx``.
    r_var : float
        Measurement variance.
    """
    n = P.shape[0]
    nc = Pxc.shape[1]
    s = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * h[j]
        if ic >= 0:
            for j in range(3):
                acc += Pxc[i, ic + j] * h_c[j]
        s[i] = acc
    # sc = P_cx h + P_cc h_c: how the consider states co-vary with this measurement
    sc = np.empty(nc)
    for c in range(nc):
        acc = 0.0
        for j in range(n):
            acc += Pxc[j, c] * h[j]
        if ic >= 0:
            for j in range(3):
                acc += Pcc[c, ic + j] * h_c[j]
        sc[c] = acc
    S = r_var
    y = innov
    for i in range(n):
        S += h[i] * s[i]
        y -= h[i] * dx[i]
    if ic >= 0:
        for j in range(3):
            S += h_c[j] * sc[ic + j]
    if not (S > 0.0) or not math.isfinite(S) or not math.isfinite(y):
        counts[CNT_REJECTED] += 1
        return False
    K = s / S
    for i in range(n):
        dx[i] += K[i] * y
    # Joseph form (I - K h^T) P (I - K h^T)^T + K r K^T, evaluated as products of the rank-1
    # factors (consider gain 0): it stays symmetric positive semi-definite under round-off (many
    # 10 Hz updates, R floored near zero in noise-free runs), which P - K S K^T does not.
    M = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            M[i, j] = P[i, j] - K[i] * s[j]
    for i in range(n):
        for c in range(nc):
            Pxc[i, c] -= K[i] * sc[c]
    Mh = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += M[i, j] * h[j]
        if ic >= 0:
            for j in range(3):
                acc += Pxc[i, ic + j] * h_c[j]
        Mh[i] = acc
    for i in range(n):
        for j in range(i, n):
            a = M[i, j] - Mh[i] * K[j] + r_var * K[i] * K[j]
            b = M[j, i] - Mh[j] * K[i] + r_var * K[j] * K[i]
            P[i, j] = 0.5 * (a + b)
            P[j, i] = P[i, j]
    return True


@numba.njit(cache=True)
def feedback(dx, lla, v_n, C_nb, bias, clk):
    """Closed-loop correction with the error estimate ``dx`` (20 + S_e,) (estimate minus truth).

    ``C_nb <- exp([phi x]) C_nb`` (inverse of ``C_est = exp(-[phi x]) C_true``), and every other
    state ``x <- x - dx``. The caller resets dx to zero (P is left unchanged: the reset Jacobian
    ``I - [phi/2 x]`` differs from I by ~1e-5 for the tilts seen here).
    """
    E = np.empty((3, 3))
    phi = np.empty(3)
    for i in range(3):
        phi[i] = dx[_m._I_ATT + i]
    ins._exp3(phi, E)
    C_nb[:, :] = E @ C_nb
    for i in range(3):
        v_n[i] -= dx[_m._I_VEL + i]
        lla[i] -= dx[_m._I_POS + i]
    for i in range(9):
        bias[i] -= dx[_m._I_BGC + i]
    clk[0] -= dx[_m._I_CLK]
    clk[1] -= dx[_m._I_CLK + 1]
    for s in range(dx.shape[0] - _m.GNSS_ERR0):
        clk[2 + s] -= dx[_m.GNSS_ERR0 + s]


@numba.njit(cache=True, nogil=True)
def gnss_update(lla, v_n, C_nb, bias, clk, P, Pxc, Pcc, r_sat, v_sat, pr, prr, prm, counts):
    """Update with every tracked pseudorange (and rate) of one epoch, then feed back.

    All rows are linearised at the prior; NaN entries are untracked satellites. Zero tracked
    satellites leaves the state untouched (coasting). With pseudorange-error states (S_e =
    S > 0) satellite s's pseudorange is predicted with its error estimate ``clk[2 + s]`` added
    and has the row +1 on state ``20 + s``; its variance ``prm[PRM_VAR_PR]`` is then the white
    part. Rates have no row on the error states.

    Parameters
    ----------
    r_sat, v_sat : ndarray, shape (S, 3)
        Satellite ECEF positions [m] / velocities [m/s] of the epoch.
    pr, prr : ndarray, shape (S,)
        Pseudoranges [m] and rates [m/s]; NaN where not tracked.
    """
    r_e = np.empty(3)
    v_e = np.empty(3)
    dla = np.empty(3)
    dlo = np.empty(3)
    J = np.empty((3, 3))
    R = np.empty((3, 3))
    _r._gnss_geometry(lla, v_n, r_e, J, R, v_e, dla, dlo)
    n = P.shape[0]
    n_err = n - _m.GNSS_ERR0
    dx = np.zeros(n)
    h_pr = np.empty(n)
    h_prr = np.empty(n)
    var_pr = max(prm[PRM_VAR_PR], _m.VAR_FLOOR_M2)
    var_prr = max(prm[PRM_VAR_PRR], _m.VAR_FLOOR_M2_PER_S2)
    use_prr = prm[PRM_USE_PRR] > 0.5
    no_c = np.zeros(3)
    n_sat = 0
    any_used = False
    for s in range(pr.shape[0]):
        ok_pr = math.isfinite(pr[s])
        ok_prr = use_prr and math.isfinite(prr[s])
        if ok_pr:
            n_sat += 1
        if not (ok_pr or ok_prr):
            continue
        z_pr, z_prr = _r._pr_prr_rows(r_e, J, R, v_e, dla, dlo, clk, r_sat[s], v_sat[s], h_pr,
                                      h_prr)
        if n_err > 0:
            z_pr += clk[2 + s]
            h_pr[_m.GNSS_ERR0 + s] = 1.0
        if ok_pr and scalar_update(P, Pxc, Pcc, dx, h_pr, NO_CONSIDER, no_c, z_pr - pr[s],
                                   var_pr, counts):
            counts[CNT_PR] += 1
            any_used = True
        if ok_prr and scalar_update(P, Pxc, Pcc, dx, h_prr, NO_CONSIDER, no_c, z_prr - prr[s],
                                    var_prr, counts):
            counts[CNT_PRR] += 1
            any_used = True
    counts[CNT_GNSS_EPOCHS] += 1
    counts[CNT_LAST_NSAT] = n_sat
    if any_used:
        feedback(dx, lla, v_n, C_nb, bias, clk)


@numba.njit(cache=True, nogil=True)
def range_update(lla, v_n, C_nb, bias, clk, P, Pxc, Pcc, r_wing, cov_wing, ranges, extra_var,
                 prm, counts):
    """Distance-difference update with host-wingman UWB ranges (thesis secs. 4.2-4.3).

    ``z_i = rho_hat_i - rho_i`` with ``rho_hat_i = |r_host - r_wing_i|`` (ECEF, at the prior);
    row ``e_i^T J(lla_host)`` on the position errors; variance ``sigma_UWB^2 + extra_var_i``
    plus the wingman position error along the line of sight:

    * ``Pxc.shape[1] == 0`` (no consider states): ``+ e_i^T P_i e_i`` if ``prm[PRM_INFLATE]``
      (the thesis' R inflation, sec. 4.3);
    * consider states (``Pxc`` (20 + S_e, 3W), ``Pcc`` (3W, 3W), see
      :func:`consider_transition`):
      the row ``-e_i^T`` on wingman i's position-error states; the innovation variance then
      holds ``e_i^T P_i e_i`` through ``Pcc`` and the host-wingman error correlation through
      ``Pxc`` (Schmidt-Kalman), and ``prm[PRM_INFLATE]`` is ignored.

    NaN ranges are skipped.

    Parameters
    ----------
    r_wing : ndarray, shape (W, 3)
        Wingman ECEF positions [m] at the epoch.
    cov_wing : ndarray, shape (W, 3, 3)
        Their ECEF position covariances [m^2].
    ranges, extra_var : ndarray, shape (W,)
        Ranges to use [m] and additional variances [m^2].
    """
    r_e = np.empty(3)
    J = np.empty((3, 3))
    _m._lla_to_ecef(lla, r_e)
    _m._jac_ecef_lla(lla, J)
    dx = np.zeros(P.shape[0])
    h = np.empty(P.shape[0])
    h_c = np.empty(3)
    var0 = prm[PRM_VAR_UWB]
    consider = Pxc.shape[1] > 0
    inflate = prm[PRM_INFLATE] > 0.5 and not consider
    any_used = False
    for i in range(ranges.shape[0]):
        if not math.isfinite(ranges[i]):
            counts[CNT_UWB_SKIPPED] += 1
            continue
        rho, e = _r._range_row(r_e, J, r_wing[i], h)
        if not (rho > 0.0):
            counts[CNT_UWB_SKIPPED] += 1
            continue
        r_var = var0 + extra_var[i]
        if inflate:
            for a in range(3):
                for b in range(3):
                    r_var += e[a] * cov_wing[i, a, b] * e[b]
        r_var = max(r_var, _m.VAR_FLOOR_M2)
        ic = -1
        if consider:
            ic = 3 * i
            for a in range(3):
                h_c[a] = -e[a]
        if scalar_update(P, Pxc, Pcc, dx, h, ic, h_c, rho - ranges[i], r_var, counts):
            counts[CNT_UWB_USED] += 1
            any_used = True
        else:
            counts[CNT_UWB_SKIPPED] += 1
    if any_used:
        feedback(dx, lla, v_n, C_nb, bias, clk)


@numba.njit(cache=True, nogil=True)
def consider_transition(Pxc, Pcc, cov_wing, a):
    """Move the wingman consider states to a new UWB epoch (Schmidt-Kalman, in place).

    Wingman i's position error ``c_i`` (ECEF, 3) is modelled as ``c_i(t') = A_i c_i(t) + w``
    with ``A_i = a L_i(t') L_i(t)^-1`` (``L`` the Cholesky factor of the wingman's reported
    covariance ``P_i``, ``a = exp(-dt / tau)``) and ``cov(w) = (1 - a^2) P_i(t')``: a first-order
    Gauss-Markov error whose covariance is exactly the wingman's own ``P_i`` at every epoch. So
    ``Pcc_ii <- P_i(t')`` and ``Pxc_i <- Pxc_i A_i^T``; with ``a = 0`` (white wingman errors)
    the cross-covariance vanishes and the update reduces to the thesis' ``R + e^T P_i e``.

    Parameters
    ----------
    Pxc : ndarray, shape (20 + S_e, 3W)
    Pcc : ndarray, shape (3W, 3W)
        Block-diagonal (the wingmen's filters are independent).
    cov_wing : ndarray, shape (W, 3, 3)
        Wingman ECEF position covariances at the new epoch [m^2].
    a : float
        Correlation of a wingman's error over the interval, in [0, 1].
    """
    n = Pxc.shape[0]
    W = cov_wing.shape[0]
    jitter = np.eye(3) * 1e-9  # (0.03 mm)^2: Cholesky of a covariance that is still ~0
    for i in range(W):
        b = 3 * i
        if a > 0.0:
            L_old = np.linalg.cholesky(np.ascontiguousarray(Pcc[b : b + 3, b : b + 3]) + jitter)
            L_new = np.linalg.cholesky(np.ascontiguousarray(cov_wing[i]) + jitter)
            A = a * (L_new @ np.linalg.inv(L_old))
            X = np.ascontiguousarray(Pxc[:, b : b + 3]) @ A.T
            for r in range(n):
                for c in range(3):
                    Pxc[r, b + c] = X[r, c]
        else:
            Pxc[:, b : b + 3] = 0.0
        for r in range(3):
            for c in range(3):
                Pcc[b + r, b + c] = 0.5 * (cov_wing[i, r, c] + cov_wing[i, c, r])


@numba.njit(cache=True, nogil=True)
def advance(lla, v_n, C_nb, bias, clk, P, Pxc, Pcc, gyro, accel, q_c, prm, counts, k_cur,
            k_target, g, gnss_idx, sat_e, sat_v, pr, prr):
    """Propagate from sample ``k_cur`` to ``k_target``, processing the GNSS epochs on the way
    (``gnss_idx[g] <= k_target``, in order; an epoch at ``k_target`` is processed). Returns the
    index of the next unprocessed GNSS epoch."""
    k = k_cur
    E = gnss_idx.shape[0]
    while g < E and gnss_idx[g] <= k_target:
        kg = gnss_idx[g]
        if kg > k:
            propagate(lla, v_n, C_nb, bias, clk, P, Pxc, gyro, accel, k, kg, q_c, prm, counts)
            k = kg
        gnss_update(lla, v_n, C_nb, bias, clk, P, Pxc, Pcc, sat_e[g], sat_v[g], pr[g], prr[g],
                    prm, counts)
        g += 1
    if k_target > k:
        propagate(lla, v_n, C_nb, bias, clk, P, Pxc, gyro, accel, k, k_target, q_c, prm, counts)
    return g


@numba.njit(cache=True, nogil=True)
def run_tc(lla, v_n, C_nb, bias, clk, P, gyro, accel, q_c, prm, counts, gnss_idx, sat_e, sat_v,
           pr, prr, out_idx, out_lla, out_v, out_C, out_bias, out_clk, out_P_pos, out_P_diag,
           out_gnss_m, out_P_pe, out_P_ee):
    """Whole-run tightly coupled filter, recording the state after the updates at each sample
    ``out_idx[m]`` (increasing): ``out_lla`` (M, 3), ``out_v`` (M, 3), ``out_C`` (M, 3, 3),
    ``out_bias`` (M, 9), ``out_clk`` (M, 2 + S_e), the (lat, lon, h) covariance ``out_P_pos``
    (M, 3, 3) and the diagonal of P ``out_P_diag`` (M, 20 + S_e).

    At a GNSS epoch e on an output sample (``gnss_idx[e] == out_idx[m]``) it also records
    ``out_gnss_m[e] = m`` (left as is elsewhere), the covariance of the (lat, lon, h) error
    with the pseudorange-error states ``out_P_pe[e]`` (3, S_e) and theirs ``out_P_ee[e]``
    (S_e, S_e); with S_e = 0 these are empty."""
    Pxc = np.zeros((P.shape[0], 0))
    Pcc = np.zeros((0, 0))
    k = np.int64(0)  # not a literal: advance and propagate compile once for every caller
    g = np.int64(0)
    for m in range(out_idx.shape[0]):
        km = out_idx[m]
        g = advance(lla, v_n, C_nb, bias, clk, P, Pxc, Pcc, gyro, accel, q_c, prm, counts, k, km,
                    g, gnss_idx, sat_e, sat_v, pr, prr)
        k = km
        record(m, lla, v_n, C_nb, bias, clk, P, out_lla, out_v, out_C, out_bias, out_clk,
               out_P_pos, out_P_diag)
        if g > 0 and gnss_idx[g - 1] == km:
            out_gnss_m[g - 1] = m
            n_e = out_P_ee.shape[1]
            for i in range(n_e):
                for r in range(3):
                    out_P_pe[g - 1, r, i] = P[_m._I_POS + r, _m.GNSS_ERR0 + i]
                for j in range(n_e):
                    out_P_ee[g - 1, i, j] = P[_m.GNSS_ERR0 + i, _m.GNSS_ERR0 + j]


@numba.njit(cache=True)
def record(m, lla, v_n, C_nb, bias, clk, P, out_lla, out_v, out_C, out_bias, out_clk, out_P_pos,
           out_P_diag):
    """Store the state of output epoch ``m`` (see :func:`run_tc`)."""
    out_lla[m] = lla
    out_v[m] = v_n
    out_C[m] = C_nb
    out_bias[m] = bias
    out_clk[m] = clk
    for i in range(3):
        for j in range(3):
            out_P_pos[m, i, j] = P[_m._I_POS + i, _m._I_POS + j]
    for i in range(P.shape[0]):
        out_P_diag[m, i] = P[i, i]
