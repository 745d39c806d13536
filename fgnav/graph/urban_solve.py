"""Solvers of the urban GNSS graphs (:mod:`fgnav.graph.urban`): smoothed (batch) and causal.

Pseudorange handlings (``handling``):

* ``"none"``: Gaussian factors with the file's 1-sigma;
* a kernel of :data:`fgnav.graph.model.KERNELS` (``huber``, ``cauchy``, ``dcs``, ``tukey``,
  ``gm``, and the one-sided ``acauchy``, ``atukey`` which down-weight only pseudoranges
  measured too long, the direction of reflected signals), width in units of the 1-sigma;
* ``"gnc"``: graduated non-convexity with the truncated-least-squares loss
  (``GncLMOptimizer``; odometry, clock and prior factors known inliers), inlier threshold the
  chi-square 99 % quantile of one degree of freedom (|r| < 2.58 sigma); smoothed only;
* ``"mixture"``: the self-tuning error model (:mod:`fgnav.graph.mixture`): alternately
  solve with the current mixture's factor terms, then fit the mixture to the normalised
  residuals by EM.

:func:`solve_batch` is Levenberg-Marquardt over all epochs (the smoother).
:func:`solve_causal` is gtsam's ``BatchFixedLagSmoother`` (QR, older states marginalised), one
update per epoch; the position reported for epoch k is the estimate right after epoch k's
update (a filter output), for the Gaussian and kernel handlings. The causal mixture is
:func:`fgnav.graph.urban_window.solve_window_mixture` (a fixed-lag smoother freezes each
factor's weight at insertion, which the mixture cannot live with: measured 37.8 m 2-D).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgnav.errors import ConfigError, SolverError
from fgnav.graph import model
from fgnav.graph.mixture import Mixture, fit_mixture
from fgnav.graph.urban import (
    ISB,
    TCXO,
    B,
    ClockModel,
    D,
    G,
    UrbanProblem,
    X,
    clock_factors,
    has_glonass,
    initial_values,
    isb_factor,
    level_factor,
    odometry_factor,
    prior_factors,
    pseudorange_factor,
)
from fgnav.graph.urban_init import align_dead_reckoning, dead_reckon_2d

__all__ = ["HANDLINGS", "UrbanSolution", "solve_batch", "solve_causal", "MIXTURE_START",
           "pseudorange_residuals"]

HANDLINGS = ("none", *model.KERNELS, "gnc", "mixture")

CN0_BANDS_DBHZ = (30.0, 40.0)
"""C/N0 band edges [dB-Hz] of the mixture's classes: below 30 (weak, mostly reflected
signals), 30-40, above 40 (strong, mostly direct)."""

MIXTURE_START = Mixture(weight=np.array([[0.6, 0.25, 0.15]] * (len(CN0_BANDS_DBHZ) + 1)),
                        mean=np.array([0.0, 2.0, 8.0]),
                        spread=np.array([1.0, 3.0, 10.0]))
"""Start of the self-tuning mixture, normalised units: a line-of-sight component at the
file's 1-sigma, and two late (positive) components for moderate and strong multipath."""

GNC_CHI2_99 = 6.634896601021214
"""Chi-square 99 % quantile, one degree of freedom: the GNC inlier threshold (whitened)."""


@dataclass
class UrbanSolution:
    """Positions (E, 3) ECEF [m] per epoch (NaN where not estimated), the per-pseudorange
    weight (N,) in [0, 1] at the solution (robust weight, GNC weight, or the mixture's
    line-of-sight responsibility; 1 for Gaussian) and run information."""

    t_s: np.ndarray
    pos_ecef_m: np.ndarray
    weight: np.ndarray
    runtime_s: float
    info: dict = field(default_factory=dict)


def _noise(sigma_m: float, handling: str):
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m))
    if handling in model.KERNELS:
        return model.range_noise(sigma_m, handling)
    return base


def _check(handling: str, causal: bool) -> None:
    if handling not in HANDLINGS:
        raise ConfigError("nlos", f"unknown pseudorange handling {handling!r}; one of "
                          f"{', '.join(HANDLINGS)}")
    if causal and handling in ("gnc", "mixture"):
        raise ConfigError("nlos", f"{handling} is not a fixed-lag handling (gnc: batch only;"
                          " the causal mixture is urban_window.solve_window_mixture)")


def _base_graph(pb: UrbanProblem, clock: ClockModel):
    """Initial values and the non-pseudorange factors of all epochs."""
    vals = gtsam.Values()
    vals.insert(ISB, float(pb.init_isb_s))
    for k in range(pb.n_epochs):
        initial_values(pb, k, vals)
    g = gtsam.NonlinearFactorGraph()
    for f in prior_factors(pb, vals):
        g.add(f)
    for k in range(pb.n_epochs):
        if has_glonass(pb, k):
            g.add(isb_factor(k, vals))
        g.add(level_factor(pb, k, vals))
        if k + 1 < pb.n_epochs:
            g.add(odometry_factor(pb, k))
            for f in clock_factors(pb, k, clock, vals):
                g.add(f)
    return g, vals


def pseudorange_residuals(pb: UrbanProblem, values: gtsam.Values, rows=None) -> np.ndarray:
    """Measured minus predicted pseudorange [m] of ``rows`` (default all) at ``values``."""
    rows = np.arange(pb.pr_m.size) if rows is None else np.asarray(rows)
    unit = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    out = np.empty(rows.size)
    for j, i in enumerate(rows):
        out[j] = -pseudorange_factor(pb, int(i), unit).unwhitenedError(values)[0]
    return out


def _positions(pb: UrbanProblem, values: gtsam.Values) -> np.ndarray:
    p = np.array([values.atPose3(X(k)).translation() for k in range(pb.n_epochs)])
    return pb.frame.to_e(p)


def _kernel_weights(pb, handling, resid_m):
    """The kernel's weight of each pseudorange at residual ``resid_m`` (measured - predicted).

    gtsam's ``Robust`` model evaluates its estimator at minus the factor's whitened error
    h(x) - z, i.e. at (z - h(x)) / sigma (checked numerically: a one-sided kernel's loss is
    reduced for a measurement too long), so the weight is taken at ``resid_m / sigma``.
    """
    if handling not in model.KERNELS:
        return np.ones(resid_m.size)
    w = np.empty(resid_m.size)
    for i in range(resid_m.size):
        nm = model.range_noise(pb.sigma_m[i], handling)
        w[i] = nm.robust().weight(resid_m[i] / pb.sigma_m[i])
    return w


def _lm(graph, init, iters=100):
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(iters)
    p.setRelativeErrorTol(1e-6)
    p.setLinearSolverType("MULTIFRONTAL_CHOLESKY")
    return gtsam.LevenbergMarquardtOptimizer(graph, init, p).optimize()


def solve_batch(pb: UrbanProblem, handling: str = "none", *, clock: ClockModel = TCXO,
                mixture_iterations: int = 12) -> UrbanSolution:
    """Smoothed solution over all epochs (Levenberg-Marquardt, or GNC, or EM for the
    mixture); see the module docstring.

    Raises
    ------
    ConfigError
        Unknown ``handling``.
    SolverError
        The optimiser returned non-finite values.
    """
    _check(handling, causal=False)
    t0 = time.perf_counter()
    base, vals = _base_graph(pb, clock)
    n_base = base.size()
    info: dict = {}
    if handling == "mixture":
        res, weight, info = _batch_mixture(pb, base, vals, mixture_iterations)
    else:
        g = gtsam.NonlinearFactorGraph(base)
        for i in range(pb.pr_m.size):
            g.add(pseudorange_factor(pb, i, _noise(pb.sigma_m[i], handling)))
        if handling == "gnc":
            res = _lm(g, vals)  # Gaussian start
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(30)
            gp = gtsam.GncLMParams(lm)
            gp.setKnownInliers(list(range(n_base)))
            gp.setAllowNonNoiseModelFactors(True)
            gp.setMaxIterations(30)
            opt = gtsam.GncLMOptimizer(g, res, gp)
            opt.setInlierCostThresholds(GNC_CHI2_99 / 2.0)
            res = opt.optimize()
            weight = np.asarray(opt.getWeights())[n_base:]
        else:
            res = _lm(g, vals)
            weight = _kernel_weights(pb, handling, pseudorange_residuals(pb, res))
    pos = _positions(pb, res)
    if not np.all(np.isfinite(pos)):
        raise SolverError(f"batch:{handling}: the optimiser returned non-finite positions")
    return UrbanSolution(t_s=pb.t_s, pos_ecef_m=pos, weight=weight,
                         runtime_s=time.perf_counter() - t0, info=info)


def cn0_class(cn0_dbhz) -> np.ndarray:
    """Mixture class (0, 1, 2) of each pseudorange by its C/N0 band (:data:`CN0_BANDS_DBHZ`)."""
    return np.searchsorted(np.asarray(CN0_BANDS_DBHZ), np.asarray(cn0_dbhz), side="right")


def _mixture_graph(pb, base, terms_w, terms_m, rows=None):
    g = gtsam.NonlinearFactorGraph(base)
    rows = range(pb.pr_m.size) if rows is None else rows
    for i in rows:
        sd = pb.sigma_m[i] / math.sqrt(terms_w[i])
        g.add(pseudorange_factor(pb, i, gtsam.noiseModel.Isotropic.Sigma(1, sd),
                                 pr_offset_m=pb.sigma_m[i] * terms_m[i]))
    return g


def _batch_mixture(pb, base, vals, iterations):
    """Generalised EM: Gaussian solve, then ``iterations`` rounds of (fit the mixture to the
    normalised residuals, solve with its factor terms)."""
    g = _mixture_graph(pb, base, np.ones(pb.pr_m.size), np.zeros(pb.pr_m.size))
    res = _lm(g, vals)
    mix = MIXTURE_START
    cls = cn0_class(pb.cn0_dbhz)
    history = []
    for _ in range(iterations):
        z = pseudorange_residuals(pb, res) / pb.sigma_m
        mix = fit_mixture(z, mix, cls)
        history.append(mix.neg_log_likelihood(z, cls))
        w, m = mix.factor_terms(z, cls)
        res = _lm(_mixture_graph(pb, base, w, m), res)
    z = pseudorange_residuals(pb, res) / pb.sigma_m
    weight = mix.responsibilities(z, cls)[:, 0]
    return res, weight, {"mixture": mix.as_dict(), "mixture_nll": history}




def solve_causal(pb: UrbanProblem, handling: str = "none", *, clock: ClockModel = TCXO,
                 lag_s: float = 60.0, align_until_m: float = 50.0) -> UrbanSolution:
    """Causal fixed-lag smoother (gtsam ``BatchFixedLagSmoother``: Levenberg-Marquardt over
    the last ``lag_s`` seconds, older states marginalised), one update per epoch; the position
    of epoch k is x(k) right after its update (module docstring).

    Initial values use only the past: while the vehicle has dead-reckoned less than
    ``align_until_m``, a new pose is the dead reckoning aligned to the SPP fixes so far
    (:func:`~fgnav.graph.urban_init.align_dead_reckoning`); afterwards the previous estimate
    moved by the odometry. The causal mixture is
    :func:`fgnav.graph.urban_window.solve_window_mixture` (it re-weights the whole window).

    Raises
    ------
    ConfigError
        Unknown handling, or ``gnc`` (batch only).
    SolverError
        The smoother failed or returned non-finite values.
    """
    _check(handling, causal=True)
    t0 = time.perf_counter()
    E = pb.n_epochs
    pos = np.full((E, 3), np.nan)
    weight = np.ones(pb.pr_m.size)
    dr, dr_yaw = dead_reckon_2d(pb.t_s, pb.odo_vel_b_mps[:, 0], pb.odo_rate_b_radps[:, 2])
    travelled = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dr, axis=0), axis=1))]
    spp_t = pb.frame.to_t(pb.spp_ecef_m)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(20)
    lm.setLinearSolverType("MULTIFRONTAL_QR")
    smoother = gtsam.BatchFixedLagSmoother(lag_s, lm)
    est = None
    for k in range(E):
        vals = gtsam.Values()
        g = gtsam.NonlinearFactorGraph()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        if travelled[k] < align_until_m:
            ang, shift = align_dead_reckoning(dr[:k + 1], spp_t[:k + 1, :2])
            Rz = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
            p = np.r_[dr[k] @ Rz.T + shift, np.nanmedian(spp_t[:k + 1, 2])]
            pose = gtsam.Pose3(gtsam.Rot3.Yaw(dr_yaw[k] + ang), p)
        else:
            pose = est.atPose3(X(k - 1)).compose(odometry_factor(pb, k - 1).measured())
        if k == 0:
            vals.insert(ISB, float(pb.init_isb_s))
            initial_values(pb, 0, vals, pose=pose, clock_s=pb.init_clock_s[0], drift=0.0)
            for f in prior_factors(pb, vals):
                g.add(f)
            lin = vals
        else:
            dt = float(pb.t_s[k] - pb.t_s[k - 1])
            b, d = est.atDouble(B(k - 1)), est.atDouble(D(k - 1))
            lin = gtsam.Values()
            lin.insert(ISB, est.atDouble(ISB))
            initial_values(pb, k, lin, pose=pose, clock_s=b + dt * d, drift=d)
            for key in (X(k), B(k), D(k)) + ((G(k),) if has_glonass(pb, k) else ()):
                if key == X(k):
                    vals.insert(key, lin.atPose3(key))
                else:
                    vals.insert(key, lin.atDouble(key))
            lin.insert(B(k - 1), b)
            lin.insert(D(k - 1), d)
            g.add(odometry_factor(pb, k - 1))
            for f in clock_factors(pb, k - 1, clock, lin):
                g.add(f)
        for key in (X(k), B(k), D(k)) + ((G(k),) if has_glonass(pb, k) else ()):
            stamps.insert((key, float(pb.t_s[k])))
        stamps.insert((ISB, float(pb.t_s[k])))  # kept in the window
        g.add(level_factor(pb, k, lin))
        if has_glonass(pb, k):
            g.add(isb_factor(k, lin))
        rows = pb.rows(k)
        for i in rows:
            g.add(pseudorange_factor(pb, int(i), _noise(pb.sigma_m[i], handling)))
        try:
            smoother.update(g, vals, stamps)
            est = smoother.calculateEstimate()
        except RuntimeError as exc:
            raise SolverError(f"window:{handling}: update at epoch {k} failed "
                              f"({str(exc).strip().splitlines()[0]})") from None
        p = est.atPose3(X(k)).translation()
        if not np.all(np.isfinite(p)):
            raise SolverError(f"window:{handling}: non-finite estimate at epoch {k}")
        pos[k] = pb.frame.to_e(p)
        r = pseudorange_residuals(pb, est, rows)
        weight[rows] = _kernel_weights(pb, handling, r)
    info = {"lag_s": lag_s}
    return UrbanSolution(t_s=pb.t_s, pos_ecef_m=pos, weight=weight,
                         runtime_s=time.perf_counter() - t0, info=info)
