"""Indoor 2-D ranging graphs: a ground robot's wheel odometry and UWB ranges to fixed anchors.

States: a ``Pose2`` x(k) per range epoch (the range time stamps; the odometry is interpolated
onto them); with ``calibrate=True`` also a range bias ``b(a)`` [m] and scale error ``s(a)``
[-] per anchor ``a``.

Factors:

* ``BetweenFactorPose2`` x(k) -> x(k+1) from differential-drive odometry: forward speed
  ``v = (v_r + v_l) / 2``, lateral speed ``v_y``, yaw rate ``w = (v_l - v_r) / (2 b)`` with the
  file's wheel parameter ``b`` (the sign and the factor 2 as the data's convention requires:
  the other sign dead-reckons the Labyrinth track ten times worse), at the earlier epoch, over
  ``dt``; 1-sigmas from the speed variances: ``sd_v = sqrt(var_r + var_l) / 2``,
  ``sd_w = sqrt(var_r + var_l) / (2 b)``, times ``dt``;
* one range factor per measurement, predicted range ``(1 + s(a)) |p_k - P_a| + b(a)``
  (``calibrate``) or ``|p_k - P_a|``, 1-sigma from the file's variance, Gaussian or in a robust
  kernel (:data:`fgnav.graph.model.KERNELS`; the one-sided ones down-weight ranges measured
  too long), a ``gtsam.CustomFactor`` with analytic Jacobians;
* priors: x(0) loose (10 m, 10 rad: the first fixes decide); ``b(a) ~ N(0, 0.3 m)``,
  ``s(a) ~ N(0, 0.05)`` (antenna delays of tens of centimetres, clock and propagation-speed
  scale errors of a few per cent).

:func:`solve_indoor_batch` runs Levenberg-Marquardt (or GNC, or the EM mixture of
:mod:`fgnav.graph.mixture`); :func:`solve_indoor_causal` runs iSAM2 one epoch at a time and
can consult a ``gate`` (e.g. the thesis NLOS detector) that drops ranges before they enter.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgnav.errors import ConfigError, DataError, SolverError
from fgnav.graph import model
from fgnav.graph.mixture import Mixture, fit_mixture
from fgnav.graph.urban_init import align_dead_reckoning
from fgnav.measurements.librsf import Odometry2Diff, Ranges2

__all__ = ["IndoorProblem", "indoor_problem", "solve_indoor_batch", "solve_indoor_causal",
           "IndoorSolution", "INDOOR_HANDLINGS", "dead_reckon", "initial_pose"]

X = gtsam.symbol_shorthand.X
BIAS = gtsam.symbol_shorthand.B
SCALE = gtsam.symbol_shorthand.S

INDOOR_HANDLINGS = ("none", *model.KERNELS, "mixture")
"""Range handlings (GNC is absent: gtsam's GNC clones factors, which a ``CustomFactor``
cannot)."""
BIAS_PRIOR_SD_M = 0.3
SCALE_PRIOR_SD = 0.05
MIXTURE_START = Mixture(weight=np.array([[0.8, 0.2]]), mean=np.array([0.0, 3.0]),
                        spread=np.array([1.0, 3.0]))
"""Mixture start for ranges (normalised units): line of sight at the file's sigma and one
late component."""


@dataclass(frozen=True)
class IndoorProblem:
    """Ranges and odometry at the range epochs (never truth).

    ``t_s`` (K,) epoch times; ``range_m``, ``sigma_m`` (K,); ``anchor`` (K,) anchor index into
    ``anchor_xy_m`` (A, 2) / ``anchor_id`` (A,); ``v_mps``, ``vy_mps``, ``w_radps`` (K,) and
    their 1-sigmas ``sd_v``, ``sd_vy``, ``sd_w`` (K,).
    """

    t_s: np.ndarray
    range_m: np.ndarray
    sigma_m: np.ndarray
    anchor: np.ndarray
    anchor_xy_m: np.ndarray
    anchor_id: np.ndarray
    v_mps: np.ndarray
    vy_mps: np.ndarray
    w_radps: np.ndarray
    sd_v: np.ndarray
    sd_vy: np.ndarray
    sd_w: np.ndarray

    @property
    def n(self) -> int:
        return int(self.t_s.size)


def indoor_problem(rg: Ranges2, odo: Odometry2Diff) -> IndoorProblem:
    """Odometry interpolated onto the range epochs; anchors indexed by id.

    Raises
    ------
    DataError
        An anchor id at two different positions, or odometry not covering the ranges.
    """
    ids, anchor = np.unique(rg.anchor_id, return_inverse=True)
    xy = np.zeros((ids.size, 2))
    for a in range(ids.size):
        pts = rg.anchor_xy_m[anchor == a]
        if np.ptp(pts, axis=0).max() > 1e-6:
            raise DataError(f"anchor {ids[a]} appears at different positions")
        xy[a] = pts[0]
    if odo.t_s[0] > rg.t_s[0] + 1e-6 or odo.t_s[-1] < rg.t_s[-1] - 1e-6:
        raise DataError(f"odometry covers {odo.t_s[0]:.3f}..{odo.t_s[-1]:.3f} s but the ranges "
                        f"{rg.t_s[0]:.3f}..{rg.t_s[-1]:.3f} s")
    b = odo.wheel_base_m
    v = 0.5 * (odo.v_right_mps + odo.v_left_mps)
    w = (odo.v_left_mps - odo.v_right_mps) / (2.0 * b)
    sdv = 0.5 * np.sqrt(odo.var[:, 0] + odo.var[:, 1])
    sdw = np.sqrt(odo.var[:, 0] + odo.var[:, 1]) / (2.0 * b)
    t = rg.t_s
    return IndoorProblem(
        t_s=t, range_m=rg.range_m, sigma_m=np.sqrt(rg.var_m2), anchor=anchor, anchor_xy_m=xy,
        anchor_id=ids, v_mps=np.interp(t, odo.t_s, v),
        vy_mps=np.interp(t, odo.t_s, odo.v_lateral_mps), w_radps=np.interp(t, odo.t_s, w),
        sd_v=np.interp(t, odo.t_s, sdv), sd_vy=np.interp(t, odo.t_s, np.sqrt(odo.var[:, 2])),
        sd_w=np.interp(t, odo.t_s, sdw))


def initial_pose(pb: IndoorProblem, fixes_xy_m, upto: int | None = None) -> gtsam.Pose2:
    """Start pose from position fixes (K, 2) [m] (per-epoch trilateration, never truth): the
    dead reckoning from the origin rotated and shifted onto the fixes of epochs ``< upto``
    (default all) by :func:`~fgnav.graph.urban_init.align_dead_reckoning` (Cauchy width
    0.3 m, the size of UWB NLOS errors)."""
    dr = dead_reckon(pb, gtsam.Pose2())
    xy = np.array([[p.x(), p.y()] for p in dr])
    n = pb.n if upto is None else int(upto)
    ang, shift = align_dead_reckoning(xy[:n], np.asarray(fixes_xy_m)[:n], c_m=0.3)
    return gtsam.Pose2(float(shift[0]), float(shift[1]), float(ang))


def dead_reckon(pb: IndoorProblem, pose0: gtsam.Pose2) -> list:
    """Poses (K,) from ``pose0`` by composing the odometry increments."""
    out = [pose0]
    for k in range(pb.n - 1):
        out.append(out[-1].compose(_odo_delta(pb, k)))
    return out


def _odo_delta(pb, k):
    dt = float(pb.t_s[k + 1] - pb.t_s[k])
    return gtsam.Pose2(pb.v_mps[k] * dt, pb.vy_mps[k] * dt, pb.w_radps[k] * dt)


def _odo_factor(pb, k):
    dt = float(pb.t_s[k + 1] - pb.t_s[k])
    sd = np.maximum(np.array([pb.sd_v[k], pb.sd_vy[k], pb.sd_w[k]]) * dt, 1e-9)
    return gtsam.BetweenFactorPose2(X(k), X(k + 1), _odo_delta(pb, k),
                                    gtsam.noiseModel.Diagonal.Sigmas(sd))


def _range_error(anchor_xy, r_m, calibrate):
    P = np.asarray(anchor_xy, dtype=float)

    def err(this, values, H):
        keys = this.keys()
        pose = values.atPose2(keys[0])
        p = np.array([pose.x(), pose.y()])
        dvec = p - P
        d = float(np.hypot(*dvec))
        u = dvec / max(d, 1e-9)
        b = values.atDouble(keys[1]) if calibrate else 0.0
        s = values.atDouble(keys[2]) if calibrate else 0.0
        e = (1.0 + s) * d + b - r_m
        if H is not None:
            c, sn = math.cos(pose.theta()), math.sin(pose.theta())
            R = np.array([[c, -sn], [sn, c]])
            H[0] = np.r_[(1.0 + s) * (u @ R), 0.0].reshape(1, 3)
            if calibrate:
                H[1] = np.array([[1.0]])
                H[2] = np.array([[d]])
        return np.array([e])

    return err


def range_factor(pb: IndoorProblem, k: int, noise, calibrate: bool):
    """The range factor of epoch k (module docstring)."""
    a = int(pb.anchor[k])
    keys = [X(k), BIAS(a), SCALE(a)] if calibrate else [X(k)]
    return gtsam.CustomFactor(noise, keys, _range_error(pb.anchor_xy_m[a],
                                                        float(pb.range_m[k]), calibrate))


def _noise(sigma, handling):
    if handling in model.KERNELS:
        return model.range_noise(sigma, handling)
    return gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))


@dataclass
class IndoorSolution:
    """Positions (K, 2) [m] per range epoch, a weight (K,) per range in [0, 1] (robust, GNC
    or mixture line-of-sight weight; 0 for a range the gate dropped), the per-anchor bias [m]
    and scale when calibrated, run information."""

    t_s: np.ndarray
    pos_m: np.ndarray
    weight: np.ndarray
    runtime_s: float
    bias_m: np.ndarray | None = None
    scale: np.ndarray | None = None
    info: dict = field(default_factory=dict)


def _check(handling):
    if handling not in INDOOR_HANDLINGS:
        raise ConfigError("nlos", f"unknown range handling {handling!r}; one of "
                          f"{', '.join(INDOOR_HANDLINGS)}")


def _base(pb, init_pose, calibrate):
    g = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    for k, p in enumerate(dead_reckon(pb, init_pose)):
        vals.insert(X(k), p)
    g.add(gtsam.PriorFactorPose2(X(0), init_pose,
                                 gtsam.noiseModel.Diagonal.Sigmas(np.array([10.0, 10.0, 10.0]))))
    for k in range(pb.n - 1):
        g.add(_odo_factor(pb, k))
    if calibrate:
        _calib_priors(pb, g, vals)
    return g, vals


def _calib_priors(pb, g, vals):
    for a in range(pb.anchor_xy_m.shape[0]):
        vals.insert(BIAS(a), 0.0)
        vals.insert(SCALE(a), 0.0)
        g.add(gtsam.PriorFactorDouble(BIAS(a), 0.0,
                                      gtsam.noiseModel.Isotropic.Sigma(1, BIAS_PRIOR_SD_M)))
        g.add(gtsam.PriorFactorDouble(SCALE(a), 0.0,
                                      gtsam.noiseModel.Isotropic.Sigma(1, SCALE_PRIOR_SD)))


def _residuals(pb, vals, calibrate):
    """Measured minus predicted range [m] per epoch at ``vals``."""
    unit = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    return np.array([-range_factor(pb, k, unit, calibrate).unwhitenedError(vals)[0]
                     for k in range(pb.n)])


def _lm(g, v):
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    p.setRelativeErrorTol(1e-8)
    return gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()


def _kernel_weights(pb, handling, resid):
    if handling not in model.KERNELS:
        return np.ones(pb.n)
    return np.array([model.range_noise(pb.sigma_m[k], handling).robust().weight(
        resid[k] / pb.sigma_m[k]) for k in range(pb.n)])


def _calib(vals, pb, calibrate):
    if not calibrate:
        return None, None
    A = pb.anchor_xy_m.shape[0]
    return (np.array([vals.atDouble(BIAS(a)) for a in range(A)]),
            np.array([vals.atDouble(SCALE(a)) for a in range(A)]))


def solve_indoor_batch(pb: IndoorProblem, init_pose: gtsam.Pose2, handling: str = "none", *,
                       calibrate: bool = False, mixture_iterations: int = 20) -> IndoorSolution:
    """Smoothed solution over all epochs from the dead reckoning started at ``init_pose``
    (a causal fix, never truth); see the module docstring.

    Raises
    ------
    ConfigError
        Unknown handling.
    SolverError
        Non-finite solution.
    """
    _check(handling)
    t0 = time.perf_counter()
    base, vals = _base(pb, init_pose, calibrate)
    info: dict = {}
    if handling == "mixture":
        g = gtsam.NonlinearFactorGraph(base)
        for k in range(pb.n):
            g.add(range_factor(pb, k, _noise(pb.sigma_m[k], "none"), calibrate))
        res = _lm(g, vals)
        mix = MIXTURE_START
        for _ in range(mixture_iterations):
            z = _residuals(pb, res, calibrate) / pb.sigma_m
            mix = fit_mixture(z, mix)
            w, m = mix.factor_terms(z)
            g = gtsam.NonlinearFactorGraph(base)
            for k in range(pb.n):
                nm = gtsam.noiseModel.Isotropic.Sigma(1, pb.sigma_m[k] / math.sqrt(w[k]))
                f = range_factor(pb, k, nm, calibrate) if m[k] == 0 else _shifted(
                    pb, k, nm, calibrate, pb.sigma_m[k] * m[k])
                g.add(f)
            res = _lm(g, res)
        z = _residuals(pb, res, calibrate) / pb.sigma_m
        weight = mix.responsibilities(z)[:, 0]
        info["mixture"] = mix.as_dict()
    else:
        g = gtsam.NonlinearFactorGraph(base)
        for k in range(pb.n):
            g.add(range_factor(pb, k, _noise(pb.sigma_m[k], handling), calibrate))
        res = _lm(g, vals)
        weight = _kernel_weights(pb, handling, _residuals(pb, res, calibrate))
    pos = np.array([[res.atPose2(X(k)).x(), res.atPose2(X(k)).y()] for k in range(pb.n)])
    if not np.all(np.isfinite(pos)):
        raise SolverError(f"batch:{handling}: non-finite solution")
    bias, scale = _calib(res, pb, calibrate)
    return IndoorSolution(t_s=pb.t_s, pos_m=pos, weight=weight,
                          runtime_s=time.perf_counter() - t0, bias_m=bias, scale=scale,
                          info=info)


def _shifted(pb, k, nm, calibrate, offset_m):
    a = int(pb.anchor[k])
    keys = [X(k), BIAS(a), SCALE(a)] if calibrate else [X(k)]
    return gtsam.CustomFactor(nm, keys, _range_error(pb.anchor_xy_m[a],
                                                     float(pb.range_m[k] - offset_m),
                                                     calibrate))


def solve_indoor_causal(pb: IndoorProblem, init_pose: gtsam.Pose2, handling: str = "none", *,
                        calibrate: bool = False,
                        gate: Callable[[int, float, float], bool] | None = None
                        ) -> IndoorSolution:
    """iSAM2, one update per range epoch; the position of epoch k is x(k) right after its
    update (a filter output).

    ``gate(k, predicted_range_m, predicted_sd_m) -> keep`` is asked before range k enters,
    with the range predicted at the odometry-propagated pose; a dropped range adds no factor
    (weight 0). ``gnc`` and ``mixture`` are batch handlings.

    Raises
    ------
    ConfigError
        Unknown or batch-only handling.
    SolverError
        iSAM2 failed.
    """
    _check(handling)
    if handling == "mixture":
        raise ConfigError("nlos", "mixture is a batch handling; use the batch estimator")
    t0 = time.perf_counter()
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(0.001)
    p.relinearizeSkip = 1
    isam = gtsam.ISAM2(p)
    pos = np.full((pb.n, 2), np.nan)
    weight = np.ones(pb.n)
    est = None
    for k in range(pb.n):
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        if k == 0:
            vals.insert(X(0), init_pose)
            g.add(gtsam.PriorFactorPose2(X(0), init_pose, gtsam.noiseModel.Diagonal.Sigmas(
                np.array([10.0, 10.0, 10.0]))))
            if calibrate:
                _calib_priors(pb, g, vals)
            pred = init_pose
            lin = vals
        else:
            pred = est.atPose2(X(k - 1)).compose(_odo_delta(pb, k - 1))
            vals.insert(X(k), pred)
            g.add(_odo_factor(pb, k - 1))
            lin = gtsam.Values(est)
            lin.insert(X(k), pred)
        keep = True
        if gate is not None and k > 0:
            unit = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
            pred_r = float(pb.range_m[k] + range_factor(pb, k, unit, calibrate)
                           .unwhitenedError(lin)[0])
            try:
                cov = isam.marginalCovariance(X(k - 1))[:2, :2]
                a = pb.anchor_xy_m[pb.anchor[k]]
                u = np.array([pred.x(), pred.y()]) - a
                u = u / max(np.linalg.norm(u), 1e-9)
                sd = float(np.sqrt(max(u @ cov @ u, 0.0)))
            except RuntimeError:
                sd = 0.0
            keep = bool(gate(k, pred_r, sd))
        if keep:
            g.add(range_factor(pb, k, _noise(pb.sigma_m[k], handling), calibrate))
        else:
            weight[k] = 0.0
        try:
            isam.update(g, vals)
            est = isam.calculateEstimate()
        except RuntimeError as exc:
            raise SolverError(f"isam2:{handling}: update at epoch {k} failed "
                              f"({str(exc).strip().splitlines()[0]})") from None
        pk = est.atPose2(X(k))
        pos[k] = [pk.x(), pk.y()]
        if keep and handling in model.KERNELS:
            r = -range_factor(pb, k, gtsam.noiseModel.Isotropic.Sigma(1, 1.0), calibrate) \
                .unwhitenedError(est)[0]
            weight[k] = model.range_noise(pb.sigma_m[k], handling).robust().weight(
                r / pb.sigma_m[k])
    bias, scale = _calib(est, pb, calibrate)
    return IndoorSolution(t_s=pb.t_s, pos_m=pos, weight=weight,
                          runtime_s=time.perf_counter() - t0, bias_m=bias, scale=scale)
