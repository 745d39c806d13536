"""GNSS-only factor graphs over a whole observation file: ``static`` (one position) and
``kinematic`` (a position and velocity per epoch with a constant-velocity motion model), solved
by iSAM2 (causal: the estimate right after each epoch's update) and by Levenberg-Marquardt over
all epochs (smoothed).

Variables (tangent frame ``t``: ENU at the first SPP solution, :class:`.model.TangentFrame`):

* ``Pose3`` of the antenna (lever arm 0; its rotation is unobservable and held by a prior of
  1e-6 rad), one (static) or one per epoch (kinematic);
* ``Vector3`` velocity per epoch (kinematic) [m/s, tangent frame];
* receiver clock [b_k, d_k] of the GPS time scale (bias [s], drift [s/s]) carried, as in the
  simulation graphs, by the bias key c_k = b_k and the back key e_k = b_k - T d_k
  (:func:`.model.clock_state_matrix`), with the exact two-state transition and process noise
  S_f = (``clock_bias_rw_m_per_rt_s`` / c)^2, S_g = (``clock_drift_rw_mps_per_rt_s`` / c)^2
  (:func:`.model.clock_gaussian_factor`);
* one constant inter-system bias [m] for Galileo (``DifferentialPseudorangeFactorArm``'s
  correction key: minus the bias).

Factors: ``PseudorangeFactorArm`` per GPS pseudorange, ``DifferentialPseudorangeFactorArm``
per Galileo pseudorange (Gaussian or a robust kernel), ``DopplerFactorArm`` per Doppler in the
kinematic graph, the clock transitions, and for the kinematic graph the white-acceleration
motion model [p_k - p_{k-1} - T v_{k-1}, v_k - v_{k-1}] ~ N(0, q [[T^3/3, T^2/2], [T^2/2, T]])
(a ``CustomFactor``). The satellite positions come already rotated for the earth's rotation
(:mod:`fgnav.gnss.ephemeris`), so gtsam's own Sagnac term is cancelled in the measurement
(:func:`.model.sagnac_m`, :func:`.model.sagnac_rate_mps`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np

from fgnav import geodesy
from fgnav.constants import C_M_PER_S
from fgnav.gnss.config import GnssConfig
from fgnav.gnss.spp import WAVELENGTH_L1_M, GraphEpoch
from fgnav.graph import model

__all__ = ["GraphSolution", "solve_graph"]

_ROT_SD = 1e-6
_CLOCK0_SD = (1e-3, 1e-6)  # prior on [b_0 s, d_0 s/s] around SPP: 300 km, 300 m/s


@dataclass
class GraphSolution:
    """Positions (N, 3) ECEF [m] per epoch, causal (iSAM2) and smoothed (batch); post-fit
    residuals [m] per epoch (list of (K,) arrays) of each; the Galileo inter-system bias [m]
    (smoothed, NaN without Galileo); smoothed receiver clock bias c b_k [m] and drift c d_k
    [m/s] (N,); smoothed velocity (N, 3) ECEF [m/s] (kinematic; zeros for static); runtimes
    [s]."""

    kind: str
    r_causal_e_m: np.ndarray
    r_smoothed_e_m: np.ndarray
    resid_causal_m: list
    resid_smoothed_m: list
    isb_m: float
    clock_smoothed_m: np.ndarray
    clock_drift_smoothed_mps: np.ndarray
    v_smoothed_e_mps: np.ndarray
    runtime_causal_s: float
    runtime_smoothed_s: float


def _keys(kind):
    def X(k):
        return gtsam.symbol("x", 0 if kind == "static" else k)

    def V(k):
        return gtsam.symbol("v", k)

    def C(k):
        return gtsam.symbol("c", k)

    def D(k):
        return gtsam.symbol("d", k)

    return X, V, C, D, gtsam.symbol("i", 0)


def _pr_noise(sigma_m, cfg: GnssConfig):
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m))
    if cfg.kernel == "none":
        return base
    ctor, default = model.KERNELS[cfg.kernel]
    width = cfg.kernel_width if cfg.kernel_width > 0 else default
    return gtsam.noiseModel.Robust.Create(ctor.Create(width), base)


def _cv_factor(keys, T, q, R_fixed=None):
    """White-acceleration motion model on (x_{k-1}, v_{k-1}, x_k, v_k) (module doc)."""
    Q = q * np.array([[T**3 / 3.0, T**2 / 2.0], [T**2 / 2.0, T]])
    noise = gtsam.noiseModel.Gaussian.Covariance(np.kron(Q, np.eye(3)))

    def err(this, values, H):
        k = this.keys()
        x0, v0 = values.atPose3(k[0]), values.atVector(k[1])
        x1, v1 = values.atPose3(k[2]), values.atVector(k[3])
        e = np.r_[x1.translation() - x0.translation() - T * v0, v1 - v0]
        if H is not None:
            Z = np.zeros((3, 3))
            I3 = np.eye(3)
            H[0] = np.block([[Z, -x0.rotation().matrix()], [Z, Z]])
            H[1] = np.vstack([-T * I3, -I3])
            H[2] = np.block([[Z, x1.rotation().matrix()], [Z, Z]])
            H[3] = np.vstack([Z, I3])
        return e

    return gtsam.CustomFactor(noise, list(keys), err)


def _clock_transition(keys, T, cfg: GnssConfig, at):
    """[b_k, d_k] = F [b_{k-1}, d_{k-1}] + w on (c_{k-1}, e_{k-1}, c_k, e_k)."""
    sf = (cfg.clock_bias_rw_m_per_rt_s / C_M_PER_S) ** 2
    sg = (cfg.clock_drift_rw_mps_per_rt_s / C_M_PER_S) ** 2
    Q = np.array([[sf * T + sg * T**3 / 3.0, sg * T**2 / 2.0], [sg * T**2 / 2.0, sg * T]])
    M = model.clock_state_matrix(T)
    F = np.array([[1.0, T], [0.0, 1.0]])
    FM = F @ M
    blocks = [-FM[:, 0], -FM[:, 1], M[:, 0], M[:, 1]]
    return model.clock_gaussian_factor(keys, blocks, np.zeros(2), Q, at=at)


_CLOCK_STEP_M = 1000.0


def _clock_breaks(t, b_s) -> np.ndarray:
    """Epochs (N,) bool where the receiver clock steps (a receiver's millisecond jump): the SPP
    clock change departs from the median drift by more than 1 km. The clock chain restarts
    there from a prior instead of the transition."""
    out = np.zeros(t.size, bool)
    if t.size < 3:
        return out
    rate = np.diff(b_s) / np.diff(t)
    step = np.abs(rate - np.median(rate)) * np.diff(t) * C_M_PER_S > _CLOCK_STEP_M
    out[1:] = step
    return out


def _build(epochs: list, kind: str, cfg: GnssConfig, frame: model.TangentFrame):
    """Per-epoch lists of (new factors, new values) and the dt used (median epoch interval)."""
    X, V, C, D, ISB = _keys(kind)
    t = np.array([e.t_rx_s for e in epochs])
    T = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    ok = [e.spp.ok for e in epochs]
    # initial guesses from SPP (never from the marker)
    r0 = np.array([e.spp.r_e_m if e.spp.ok else e.r_lin_e_m for e in epochs])
    b0 = np.array([e.spp.clock_m.get("G", np.nan) if e.spp.ok else np.nan for e in epochs])
    isb0 = [e.spp.clock_m["E"] - e.spp.clock_m["G"] for e in epochs
            if e.spp.ok and {"G", "E"} <= set(e.spp.clock_m)]
    good = np.isfinite(b0)
    if not good.any():  # a Galileo-only run: its clock is the time scale's
        b0 = np.array([e.spp.clock_m.get("E", np.nan) if e.spp.ok else np.nan for e in epochs])
        good = np.isfinite(b0)
    b0 = np.interp(t, t[good], b0[good]) / C_M_PER_S
    breaks = _clock_breaks(t, b0)
    d0 = np.gradient(b0, t) if t.size > 1 else np.zeros(1)
    for k in np.flatnonzero(breaks):  # no drift estimate across a clock step
        d0[k] = d0[k + 1] if k + 1 < t.size and not breaks[k + 1] else d0[k - 1]
    has_gps = any(np.any(e.sys == "G") for e in epochs)
    has_gal = any(np.any(e.sys == "E") for e in epochs)
    use_isb = has_gps and has_gal
    steps = []
    rot_prior = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, _ROT_SD), np.full(3, 1e4)])
    pose0 = [gtsam.Pose3(gtsam.Rot3(), frame.to_t(r)) for r in r0]
    zero3 = np.zeros(3)
    for k, e in enumerate(epochs):
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        if k == 0 or kind == "kinematic":
            v.insert(X(k), pose0[k] if kind == "kinematic" else pose0[int(np.argmax(ok))])
            g.add(gtsam.PriorFactorPose3(X(k), v.atPose3(X(k)), rot_prior))
        if kind == "kinematic":
            vel0 = (frame.R_et.T @ (r0[min(k + 1, len(r0) - 1)] - r0[max(k - 1, 0)])
                    / max(t[min(k + 1, len(t) - 1)] - t[max(k - 1, 0)], 1e-9))
            v.insert(V(k), vel0 if t.size > 1 else zero3)
            if k == 0:
                g.add(gtsam.PriorFactorVector(V(0), v.atVector(V(0)),
                                              gtsam.noiseModel.Isotropic.Sigma(3, 100.0)))
            else:
                g.add(_cv_factor([X(k - 1), V(k - 1), X(k), V(k)], t[k] - t[k - 1],
                                 cfg.accel_sd_mps2**2))
        v.insert(C(k), float(b0[k]))
        v.insert(D(k), float(b0[k] - T * d0[k]))
        lin = gtsam.Values()
        if k == 0 or breaks[k]:
            M = model.clock_state_matrix(T)
            g.add(model.clock_gaussian_factor([C(k), D(k)], [M[:, 0], M[:, 1]],
                                              np.array([b0[k], d0[k]]),
                                              np.diag(np.square(_CLOCK0_SD)),
                                              at=np.array([b0[k], b0[k] - T * d0[k]])))
            if use_isb and k == 0:
                v.insert(ISB, -float(np.median(isb0)) if isb0 else 0.0)
        else:
            for key, val in ((C(k - 1), b0[k - 1]), (D(k - 1), b0[k - 1] - T * d0[k - 1]),
                             (C(k), b0[k]), (D(k), b0[k] - T * d0[k])):
                lin.insert(key, float(val))
            g.add(_clock_transition([C(k - 1), D(k - 1), C(k), D(k)], t[k] - t[k - 1], cfg,
                                    lin))
        r_lin = e.r_lin_e_m
        for i in range(e.pc_m.size):
            meas = float(e.pc_m[i] + model.sagnac_m(e.r_sat_e_m[i], r_lin))
            noise = _pr_noise(e.sigma_m[i], cfg)
            if e.sys[i] == "E" and use_isb:
                g.add(gtsam.DifferentialPseudorangeFactorArm(
                    X(k), C(k), ISB, meas, e.r_sat_e_m[i], zero3, frame.ecef_T_nav, 0.0, noise))
            else:
                g.add(gtsam.PseudorangeFactorArm(X(k), C(k), meas, e.r_sat_e_m[i], zero3,
                                                 frame.ecef_T_nav, 0.0, noise))
            if (kind == "kinematic" and cfg.use_doppler and np.isfinite(e.doppler_hz[i])):
                v_lin = frame.R_et @ v.atVector(V(k))
                # range rate -lambda D, plus the Sagnac rate gtsam adds to its prediction
                rate = (-WAVELENGTH_L1_M * e.doppler_hz[i]
                        + model.sagnac_rate_mps(e.r_sat_e_m[i], e.v_sat_e_mps[i], r_lin, v_lin))
                g.add(gtsam.DopplerFactorArm(
                    X(k), V(k), D(k), C(k), float(rate), -1.0, e.r_sat_e_m[i],
                    e.v_sat_e_mps[i], r_lin, zero3, frame.ecef_T_nav, zero3, T,
                    float(e.sat_clock_drift[i]),
                    gtsam.noiseModel.Isotropic.Sigma(1, cfg.doppler_sigma_mps)))
        steps.append((g, v))
    return steps, (X, V, C, D, ISB), use_isb, T


def _residual(e: GraphEpoch, k: int, est, keys, use_isb, frame):
    """Post-fit pseudorange residuals [m] of epoch ``k`` at the estimate ``est``."""
    X, _, C, _, ISB = keys
    isb = -est.atDouble(ISB) if use_isb else 0.0
    r = frame.to_e(est.atPose3(X(k)).translation())
    rho = np.linalg.norm(e.r_sat_e_m - r, axis=1)
    return e.pc_m - (rho + C_M_PER_S * est.atDouble(C(k)) + np.where(e.sys == "E", isb, 0.0))


def solve_graph(epochs: list[GraphEpoch], kind: str, cfg: GnssConfig) -> GraphSolution:
    """Build and solve the ``static`` or ``kinematic`` graph (module doc).

    Parameters
    ----------
    epochs : list of GraphEpoch
        All epochs of the file (:func:`fgnav.gnss.spp.graph_epochs`); at least one with an
        SPP solution.
    kind : {"static", "kinematic"}
    cfg : GnssConfig
    """
    if kind not in ("static", "kinematic"):
        raise ValueError(f"graph kind {kind!r}")
    first = next(e for e in epochs if e.spp.ok)
    frame = model.TangentFrame(geodesy.ecef_to_lla(first.spp.r_e_m))
    steps, keys, use_isb, T = _build(epochs, kind, cfg, frame)
    X = keys[0]
    # causal: iSAM2, one update per epoch
    t0 = time.perf_counter()
    p = gtsam.ISAM2Params()
    p.setFactorization(cfg.factorization)
    p.relinearizeSkip = 1
    p.setRelinearizeThreshold(1e-3)
    isam = gtsam.ISAM2(p)
    causal, resid_c = [], []
    for k, (g, v) in enumerate(steps):
        isam.update(g, v)
        isam.update()
        est = isam.calculateEstimate()
        causal.append(frame.to_e(est.atPose3(X(k)).translation()))
        resid_c.append(_residual(epochs[k], k, est, keys, use_isb, frame))
    t_causal = time.perf_counter() - t0
    # smoothed: Levenberg-Marquardt over everything
    t0 = time.perf_counter()
    graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    for g, v in steps:
        graph.push_back(g)
        init.insert(v)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setLinearSolverType("MULTIFRONTAL_QR" if cfg.factorization == "QR"
                           else "MULTIFRONTAL_CHOLESKY")
    lm.setMaxIterations(50)
    lm.setRelativeErrorTol(1e-10)
    lm.setAbsoluteErrorTol(1e-10)
    est = gtsam.LevenbergMarquardtOptimizer(graph, init, lm).optimize()
    smoothed = np.array([frame.to_e(est.atPose3(X(k)).translation())
                         for k in range(len(epochs))])
    t_smooth = time.perf_counter() - t0
    resid_s = [_residual(e, k, est, keys, use_isb, frame) for k, e in enumerate(epochs)]
    n = len(epochs)
    clock = np.array([C_M_PER_S * est.atDouble(keys[2](k)) for k in range(n)])
    back = np.array([C_M_PER_S * est.atDouble(keys[3](k)) for k in range(n)])
    vel = (np.array([frame.R_et @ est.atVector(keys[1](k)) for k in range(n)])
           if kind == "kinematic" else np.zeros((n, 3)))
    return GraphSolution(kind, np.array(causal), smoothed, resid_c, resid_s,
                         -est.atDouble(keys[4]) if use_isb else float("nan"), clock,
                         (clock - back) / T, vel, t_causal, t_smooth)
