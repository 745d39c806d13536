"""Frames, noise models and factor construction for the GTSAM graphs. Only :mod:`fgnav.graph`
imports gtsam.

Tangent frame ``t``: ENU at the dataset's origin, earth-fixed. A UAV pose is ``Pose3(R_tb, p_t)``
(gtsam tangent order [rot, trans], perturbation on the right: the translation block of a pose
covariance is resolved in the body frame). ``ecef_T_nav`` maps tangent coordinates to ECEF for
the GNSS factors.

Earth model in the IMU factors: gtsam integrates ``a = f + n_gravity - 2 w x v - w x (w x p_t)``
when ``omegaCoriolis = w`` is set, with ``p_t`` from the tangent origin and ``n_gravity``
constant over a factor. Each factor therefore gets
``n_gravity = g_t(p_k) + w x (w x p_k)``: the plumb-bob normal gravity at its start keyframe
``p_k`` resolved in the tangent frame, plus the centrifugal difference that gtsam subtracts
back, so the two together give gravitation minus the centrifugal acceleration at ``p_k``
exactly (Somigliana gravity, WGS84, as in the simulator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import gtsam
import numpy as np

from fgnav import geodesy
from fgnav.constants import C_M_PER_S, OMEGA_IE_RAD_PER_S
from fgnav.graph.settings import GraphSensorSettings
from fgnav.rotations import quat_wxyz_to_dcm

__all__ = ["TangentFrame", "ChainTerm", "conditional_wingman_factor", "linear_factor",
           "imu_params", "bias_prior_sigmas", "range_noise", "KERNELS", "sagnac_m",
           "sagnac_rate_mps",
           "clock_second_difference_sd_s", "doppler_sigma_mps", "linear_clock_factor",
           "clock_process_noise", "clock_state_matrix", "clock_gaussian_factor"]


@dataclass(frozen=True)
class TangentFrame:
    """Earth-fixed ENU tangent frame at ``origin_lla`` (lat, lon [rad], h [m])."""

    origin_lla: np.ndarray

    @cached_property
    def r0_e(self) -> np.ndarray:
        return geodesy.lla_to_ecef(self.origin_lla)

    @cached_property
    def R_et(self) -> np.ndarray:
        """Rotation tangent ENU -> ECEF."""
        return geodesy.R_en_from_lla(self.origin_lla)

    @cached_property
    def ecef_T_nav(self) -> gtsam.Pose3:
        return gtsam.Pose3(gtsam.Rot3(self.R_et), self.r0_e)

    @cached_property
    def omega_t(self) -> np.ndarray:
        """Earth rate resolved in the tangent frame [rad/s]."""
        return self.R_et.T @ np.array([0.0, 0.0, OMEGA_IE_RAD_PER_S])

    def to_t(self, r_e):
        """ECEF positions (..., 3) -> tangent coordinates [m]."""
        return (np.asarray(r_e, dtype=float) - self.r0_e) @ self.R_et

    def to_e(self, p_t):
        """Tangent coordinates (..., 3) -> ECEF [m]."""
        return np.asarray(p_t, dtype=float) @ self.R_et.T + self.r0_e

    def R_tn(self, lla):
        """Rotation local ENU at ``lla`` -> tangent ENU, (..., 3, 3)."""
        return self.R_et.T @ geodesy.R_en_from_lla(lla)

    def n_gravity(self, p_t) -> np.ndarray:
        """The ``n_gravity`` of an IMU factor starting at tangent position ``p_t`` (module doc)."""
        p_t = np.asarray(p_t, dtype=float)
        lla = geodesy.ecef_to_lla(self.to_e(p_t))
        g_t = self.R_tn(lla) @ geodesy.gravity_n(lla)
        w = self.omega_t
        return g_t + w * (w @ p_t) - p_t * (w @ w)  # w x (w x p)

    def nav_state(self, lla, v_n, C_nb) -> gtsam.NavState:
        """A NavState in the tangent frame from geodetic position, local-ENU velocity and
        attitude body -> local ENU."""
        R_tn = self.R_tn(lla)
        p_t = self.to_t(geodesy.lla_to_ecef(lla))
        return gtsam.NavState(gtsam.Rot3(R_tn @ C_nb), p_t, R_tn @ np.asarray(v_n, float))

    def init_state(self, ds, uav: int) -> gtsam.NavState:
        """The dataset's initial solution of ``uav`` (never truth) as a tangent NavState."""
        return self.nav_state(ds.init_lla[uav], ds.init_vel_enu_mps[uav],
                              quat_wxyz_to_dcm(ds.init_quat_nb[uav]))


def imu_params(sensors: GraphSensorSettings, n_gravity, omega_t, integration_cov: float,
               combined=True):
    """Preintegration parameters from the IMU noise in ``sensors``.

    White noises are the continuous PSDs of ``sensors`` (ARW^2, VRW^2); ``integration_cov``
    regularises the position integration (see GraphConfig). ``combined`` (for
    ``CombinedImuFactor``, ``PreintegrationCombinedParams``): gtsam's biases are random walks;
    the first-order Gauss-Markov biases of the IMU model are given the random-walk PSD
    ``2 sigma^2 / tau`` of the same driving noise (the Markov decay over one keyframe interval,
    dt/tau <= 1/1800, is negligible), and the constant gyro drift rides in the prior. Otherwise
    ``PreintegrationParams`` for ``ImuFactor``, the biases carried by :func:`bias_transition`
    factors (``GraphConfig.imu_bias_model = "gauss-markov"``).
    """
    imu = sensors
    cls = gtsam.PreintegrationCombinedParams if combined else gtsam.PreintegrationParams
    p = cls(np.asarray(n_gravity, dtype=float))
    p.setGyroscopeCovariance(np.eye(3) * max(imu.gyro_arw_rpsd, 1e-12) ** 2)
    p.setAccelerometerCovariance(np.eye(3) * max(imu.accel_vrw_rpsd, 1e-12) ** 2)
    p.setIntegrationCovariance(np.eye(3) * integration_cov)
    p.setOmegaCoriolis(np.asarray(omega_t, dtype=float))
    if combined:
        q_ba = 2.0 * imu.accel_markov_sd_m_s2**2 / imu.accel_markov_tau_s
        q_bg = 2.0 * imu.gyro_markov_sd_rad_s**2 / imu.gyro_markov_tau_s
        p.setBiasAccCovariance(np.eye(3) * max(q_ba, 1e-16))
        p.setBiasOmegaCovariance(np.eye(3) * max(q_bg, 1e-24))
    return p


def bias_transition(sensors: GraphSensorSettings, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(phi (6,), sd (6,)) of the bias transition b_k = diag(phi) b_{k-1} + w, w ~ N(0,
    diag(sd^2)), ConstantBias order [acc, gyro], over ``dt_s``.

    Accelerometer: the IMU model's first-order Gauss-Markov bias, exact: phi = exp(-dt/tau),
    var(w) = (1 - phi^2) sigma^2. Gyro: the constant drift plus a Gauss-Markov part in one key
    cannot revert to an unknown constant, so it stays a random walk (phi = 1) with the
    Markov part's PSD 2 sigma^2 / tau, as in :func:`imu_params`.
    """
    imu = sensors
    phi_a = math.exp(-dt_s / imu.accel_markov_tau_s)
    var_a = max((1.0 - phi_a**2) * imu.accel_markov_sd_m_s2**2, 1e-16 * dt_s)
    var_g = max(2.0 * imu.gyro_markov_sd_rad_s**2 / imu.gyro_markov_tau_s * dt_s,
                1e-24 * dt_s)
    return (np.r_[np.full(3, phi_a), np.ones(3)],
            np.sqrt(np.r_[np.full(3, var_a), np.full(3, var_g)]))


def bias_transition_factor(key_prev, key, phi, sd, lin: gtsam.Values):
    """The linear factor b_k - diag(phi) b_{k-1} ~ N(0, diag(sd^2)) on two ConstantBias keys,
    a ``LinearContainerFactor`` linearised at ``lin`` (a vector space: any point is exact)."""
    b1 = lin.atConstantBias(key_prev).vector()
    b2 = lin.atConstantBias(key).vector()
    jf = gtsam.JacobianFactor(key_prev, -np.diag(phi), key, np.eye(6), -(b2 - phi * b1),
                              gtsam.noiseModel.Diagonal.Sigmas(sd))
    return gtsam.LinearContainerFactor(jf, lin)


def wingman_error_factor(key_prev, key, p_prev, p, L_inv_prev, L_inv, phi: float):
    """Linear factor of a wingman's solution error chain (host-centric graph).

    The points l_{k-n} (``key_prev``), l_k (``key``) carry the wingman's shared positions
    ``p_prev``, ``p`` (3,) with covariance square roots P = L L^T (``L_inv_prev``, ``L_inv``:
    L^-1); the normalised errors z = L^-1 (l - p) follow z_k = phi z_{k-n} + w,
    w ~ N(0, (1 - phi^2) I), phi = exp(-n dt / tau) over the n keyframes between the points,
    so the error's marginal is the shared P at every point (the EKF's
    consider-state transition, :func:`fgnav.ekf.kernels.consider_transition`). Whitened
    residual ``(L_k^-1 (l_k - p_k) - phi L_{k-n}^-1 (l_{k-n} - p_{k-n})) / sqrt(1 - phi^2)``;
    a ``LinearContainerFactor`` at 0 (exact: the factor is linear).
    """
    sq = math.sqrt(max(1.0 - phi**2, 1e-12))
    A1, A2 = -(phi / sq) * np.asarray(L_inv_prev), np.asarray(L_inv) / sq
    lin = gtsam.Values()
    lin.insert(key_prev, np.zeros(3))
    lin.insert(key, np.zeros(3))
    jf = gtsam.JacobianFactor(key_prev, A1, key, A2, A2 @ p + A1 @ p_prev,
                              gtsam.noiseModel.Unit.Create(3))
    return gtsam.LinearContainerFactor(jf, lin)


@dataclass(frozen=True)
class ChainTerm:
    """One point of a wingman's error chain in linear form: the normalised error
    z = L^-1 (l + A_t g - m) of point ``key`` with ``L_inv`` (3, 3), the corrections
    ``g_keys`` (n) with gains ``A_t`` (3, n) (n = 0: a plain point) and the mean ``m`` (3,)."""

    key: int
    L_inv: np.ndarray
    m: np.ndarray
    g_keys: list
    A_t: np.ndarray


def conditional_wingman_factor(prev: ChainTerm | None, here: ChainTerm, phi: float):
    """Linear factor of a wingman's error chain whose points may be conditioned on
    pseudorange corrections (:class:`.factors_uwb.Conditioning`).

    Whitened residual ``(z_k - phi z_{k-n}) / sqrt(1 - phi^2)`` with z = L^-1 (l + A_t g - m)
    (:class:`ChainTerm`); ``prev = None``: the chain's start, residual z_k (phi ignored). The
    factor's keys are l_{k-n} (if any), l_k, then the corrections, as for
    :func:`wingman_error_factor`; the rows are rotated so that the block of l_k is upper
    triangular (the cost is unchanged). A ``LinearContainerFactor`` at 0 (exact: the factor
    is linear).
    """
    sq = 1.0 if prev is None else math.sqrt(max(1.0 - phi**2, 1e-12))
    blocks = ([] if prev is None else [(prev, -phi / sq)]) + [(here, 1.0 / sq)]
    points, corrections, d = [], [], np.zeros(3)
    for t, w in blocks:
        Li = w * np.asarray(t.L_inv)
        points.append((t.key, Li))
        G = Li @ t.A_t
        corrections += [(gk, G[:, j : j + 1]) for j, gk in enumerate(t.g_keys)]
        d += Li @ t.m
    Q, _ = np.linalg.qr(points[-1][1])
    return linear_factor([(key, Q.T @ A) for key, A in points + corrections], Q.T @ d)


def linear_factor(terms, b):
    """The whitened linear factor ``sum_i A_i x_i - b ~ N(0, I)`` on any number of vector
    (Point3: 3 columns) or double (1 column) keys, ``terms = [(key, A_i), ...]``, in C++.

    gtsam's Python ``JacobianFactor`` takes at most three keys; a ``GaussianConditional``
    built from a term list takes any number and, converted to a ``JacobianFactor``, is the
    same factor. Held in a ``LinearContainerFactor`` linearised at 0 (exact: it is linear).
    """
    lin = gtsam.Values()
    for key, A in terms:
        lin.insert(key, np.zeros(A.shape[1]) if A.shape[1] > 1 else 0.0)
    gc = gtsam.GaussianConditional(terms, 1, np.asarray(b, dtype=float),
                                   gtsam.noiseModel.Unit.Create(len(b)))
    return gtsam.LinearContainerFactor(gtsam.JacobianFactor(gc), lin)


def bias_prior_sigmas(sensors: GraphSensorSettings) -> np.ndarray:
    """Prior 1-sigma of ConstantBias [acc (3) m/s^2, gyro (3) rad/s]."""
    imu = sensors
    sa = max(imu.accel_markov_sd_m_s2, 1e-6)
    sg = max(math.hypot(imu.gyro_bias_sd_rad_s, imu.gyro_markov_sd_rad_s), 1e-9)
    return np.r_[np.full(3, sa), np.full(3, sg)]


KERNELS = {
    # name: (constructor, default width in units of the measurement sigma)
    "huber": (gtsam.noiseModel.mEstimator.Huber, 1.345),
    "cauchy": (gtsam.noiseModel.mEstimator.Cauchy, 2.3849),
    "dcs": (gtsam.noiseModel.mEstimator.DCS, 1.0),
    "tukey": (gtsam.noiseModel.mEstimator.Tukey, 4.6851),
    "gm": (gtsam.noiseModel.mEstimator.GemanMcClure, 1.0),
    "acauchy": (gtsam.noiseModel.mEstimator.AsymmetricCauchy, 2.3849),
    "atukey": (gtsam.noiseModel.mEstimator.AsymmetricTukey, 4.6851),
}
"""Robust kernels for UWB range factors. The asymmetric ones use ``ReweightScheme.Scalar``:
only then are they one-sided in gtsam 4.3; they down-weight ranges measured too
long, the direction of NLOS errors."""


def range_noise(sigma_m: float, kernel: str | None = None, width: float = 0.0):
    """Noise model of one UWB range: Gaussian, or wrapped in a robust kernel."""
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m))
    if kernel is None:
        return base
    ctor, default = KERNELS[kernel]
    k = float(width) if width > 0 else default
    if kernel.startswith("a"):
        est = ctor(k, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar)
    else:
        est = ctor.Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)


def sagnac_m(r_sat_e, r_rx_e):
    """gtsam's Sagnac term w/c (x_s y_r - y_s x_r) [m] (PseudorangeFactor's geodist).

    fgnav hands over satellite positions already rotated for the earth's rotation during signal
    travel, so its pseudoranges hold no Sagnac term; the graph adds this term to the measurement
    to cancel the one gtsam predicts. Its sensitivity to the receiver position is w |r_s| / c ~
    6e-6 m/m, so the predicted receiver position is exact enough.
    """
    r_sat_e = np.asarray(r_sat_e)
    return OMEGA_IE_RAD_PER_S / C_M_PER_S * (r_sat_e[..., 0] * r_rx_e[1]
                                            - r_sat_e[..., 1] * r_rx_e[0])


def sagnac_rate_mps(r_sat_e, v_sat_e, r_rx_e, v_rx_e):
    """Time derivative of :func:`sagnac_m` [m/s] (DopplerFactor's correction)."""
    r_sat_e, v_sat_e = np.asarray(r_sat_e), np.asarray(v_sat_e)
    return OMEGA_IE_RAD_PER_S / C_M_PER_S * (
        v_sat_e[..., 0] * r_rx_e[1] + r_sat_e[..., 0] * v_rx_e[1]
        - v_sat_e[..., 1] * r_rx_e[0] - r_sat_e[..., 1] * v_rx_e[0]
    )


def doppler_sigma_mps(sensors: GraphSensorSettings, dt_s: float) -> float:
    """1-sigma of a Doppler factor [m/s].

    gtsam's DopplerFactorArm models the clock drift as (b_k - b_{k-1}) / dt, the mean drift over
    the interval, while the receiver measures the drift at t_k. For a random-walk drift of PSD
    S_g the two differ by a variance S_g dt / 3, added to the measurement noise
    (0.11 m/s for the TCXO default against 0.03 m/s of noise).
    """
    g = sensors
    return math.sqrt(g.prr_sigma_mps**2 + C_M_PER_S**2 * g.clock_drift_rpsd**2 * dt_s / 3.0)


def clock_second_difference_sd_s(sensors: GraphSensorSettings, dt_s: float) -> float:
    """1-sigma [s] of b_k - 2 b_{k-1} + b_{k-2} under the simulator's two-state clock.

    The drift is implicit in consecutive biases (the GNSS factors have no drift key). With
    S_f = h0/2 and S_g = 2 pi^2 h_-2: var = (2/3) S_g dt^3 + 2 S_f dt (the MA(1) correlation
    between consecutive second differences is neglected). A floor of 1e-12 s keeps the factor
    finite for a noise-free clock.
    """
    g = sensors
    var = 2.0 / 3.0 * g.clock_drift_rpsd**2 * dt_s**3 + 2.0 * g.clock_bias_rpsd**2 * dt_s
    return max(math.sqrt(var), 1e-12)


def linear_clock_factor(keys, coeffs, sd: float, lin: gtsam.Values):
    """A linear factor sum_i coeffs[i] x_i ~ N(0, sd^2) on double keys, in C++.

    ``LinearContainerFactor`` over a ``JacobianFactor`` linearised at the values ``lin`` holds
    for ``keys`` (any point: the model is linear; ``lin`` may hold other keys too), so no
    Python callback runs in the solver and no Python float is inserted into a ``Values``.
    """
    coeffs = [float(c) for c in coeffs]
    x0 = sum(c * lin.atDouble(k) for k, c in zip(keys, coeffs, strict=True))
    args = []
    for k, c in zip(keys, coeffs, strict=True):
        args += [k, np.array([[c]])]
    # error = A (x - x0) - b with b = -A x0, i.e. sum_i c_i x_i, whitened by sd.
    jf = gtsam.JacobianFactor(*args, np.array([-x0]), _sigma1(sd))
    return gtsam.LinearContainerFactor(jf, lin)


@lru_cache(maxsize=64)
def _sigma1(sd: float):
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sd]))


def clock_process_noise(sensors: GraphSensorSettings, dt_s: float) -> np.ndarray:
    """Discrete process noise (2, 2) of the two-state clock [bias s, drift s/s] over ``dt_s``.

    Exact discretisation of the simulator's clock (bias random walk S_f = h0/2, drift random
    walk S_g = 2 pi^2 h_-2; Brown & Hwang 2012, sec. 9.3), as in the EKF (fgnav.ekf.model):
    ``[[S_f dt + S_g dt^3 / 3, S_g dt^2 / 2], [S_g dt^2 / 2, S_g dt]]``. Floors of 1e-30 s^2/s
    keep it positive definite for a noise-free clock.
    """
    g = sensors
    sf = max(g.clock_bias_rpsd**2, 1e-30)
    sg = max(g.clock_drift_rpsd**2, 1e-30)
    return np.array([[sf * dt_s + sg * dt_s**3 / 3.0, sg * dt_s**2 / 2.0],
                     [sg * dt_s**2 / 2.0, sg * dt_s]])


def clock_state_matrix(T_s: float) -> np.ndarray:
    """M (2, 2) with [b_k, d_k] = M [c_k, e_k]: bias key c_k [s] and back key
    e_k = b_k - T d_k [s] (:func:`fgnav.graph.keys.clock_back_key`).

    gtsam's DopplerFactorArm has no drift key: it predicts the drift as the difference of two
    clock keys over its ``dt``. Given (e_k, c_k) and dt = T, that is (c_k - e_k) / T = d_k, the
    drift at t_k that the receiver measures, not the mean drift over the last interval, so the
    Doppler factor keeps the measurement sigma and needs no inflation.
    """
    return np.array([[1.0, 0.0], [1.0 / T_s, -1.0 / T_s]])


def clock_gaussian_factor(keys, blocks, mean, cov, at=None):
    """The linear factor sum_i blocks[i] x_i ~ N(mean, cov) on double keys (blocks (m,) each),
    in C++ (a ``LinearContainerFactor``, as :func:`linear_clock_factor`), held around the
    values ``at``: a sequence (n,) (default 0), or a ``gtsam.Values`` holding the keys (used
    as it is, without inserting Python floats, see :func:`linear_clock_factor`).

    The Python wrapper builds JacobianFactors of at most three keys and the clock transition
    has four, so the factor is carried as its information form: the ``HessianFactor`` of
    ``G = B^T B``, ``g = B^T b``, ``f = b^T b`` (B, b whitened by cov = L L^T), summed by
    ``HessianFactor(GaussianFactorGraph)`` from pieces of at most three keys (the pieces alone
    need not be positive semi-definite, their sum is). The information form evaluates the
    residual as a difference of squares, so the factor is stored around ``at`` (the predicted
    clock): with whitened Jacobians ~1e9 / s and clock values ~1e-6 s, around 0 the terms
    would be (1e3)^2 larger than the residual itself.
    """
    keys = list(keys)
    n = len(keys)
    L = np.linalg.cholesky(np.asarray(cov, dtype=float))
    B = np.linalg.solve(L, np.column_stack([np.asarray(A, dtype=float) for A in blocks]))
    if isinstance(at, gtsam.Values):
        x0 = np.array([at.atDouble(k) for k in keys])
    else:
        x0 = np.zeros(n) if at is None else np.asarray(at, dtype=float)
    b = np.linalg.solve(L, np.asarray(mean, dtype=float)) - B @ x0
    G, g, f = B.T @ B, B.T @ b, float(b @ b)
    if n > 4:
        raise ValueError("clock_gaussian_factor takes at most four keys")
    m11 = lambda x: np.array([[float(x)]])  # noqa: E731
    v1 = lambda x: np.array([float(x)])  # noqa: E731
    m = min(n, 3)
    gg = gtsam.GaussianFactorGraph()
    # keys 0..m-1 with all their blocks and the constant
    if m == 1:
        gg.push_back(gtsam.HessianFactor(keys[0], m11(G[0, 0]), v1(g[0]), f))
    elif m == 2:
        gg.push_back(gtsam.HessianFactor(keys[0], keys[1], m11(G[0, 0]), m11(G[0, 1]),
                                         v1(g[0]), m11(G[1, 1]), v1(g[1]), f))
    else:
        gg.push_back(gtsam.HessianFactor(keys[0], keys[1], keys[2], m11(G[0, 0]),
                                         m11(G[0, 1]), m11(G[0, 2]), v1(g[0]), m11(G[1, 1]),
                                         m11(G[1, 2]), v1(g[1]), m11(G[2, 2]), v1(g[2]), f))
    if n == 4:
        # blocks (0, 3), (1, 3), (3, 3) and g[3]; then (2, 3)
        z = m11(0.0)
        gg.push_back(gtsam.HessianFactor(keys[0], keys[1], keys[3], z, z, m11(G[0, 3]),
                                         v1(0.0), z, m11(G[1, 3]), v1(0.0), m11(G[3, 3]),
                                         v1(g[3]), 0.0))
        gg.push_back(gtsam.HessianFactor(keys[2], keys[3], z, m11(G[2, 3]), v1(0.0), z,
                                         v1(0.0), 0.0))
    hf = gtsam.HessianFactor(gg)
    if isinstance(at, gtsam.Values):
        return gtsam.LinearContainerFactor(hf, at)
    lin = gtsam.Values()
    for k, xk in zip(keys, x0, strict=True):
        lin.insert(k, float(xk))
    return gtsam.LinearContainerFactor(hf, lin)
