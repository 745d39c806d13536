"""Causal self-tuning mixture for the urban GNSS graphs: a re-solved sliding window with EM.

At each epoch k the graph of :mod:`fgnav.graph.urban` over the epochs of the last
``window_s`` seconds is solved again (Levenberg-Marquardt, warm-started from the previous
window), with every pseudorange of the window weighted by the current mixture at the current
residuals (the E-step of :mod:`fgnav.graph.mixture`); after the solve the mixture is refitted
by EM to the window's normalised residuals (the M-step). The position reported for epoch k is
x(k) of the window ending at k: only data up to t_k is used. This is libRSF's sliding-window
adaptive mixture in spirit; unlike a fixed-lag smoother with weights frozen at insertion,
every measurement in the window is re-weighted as the mixture and the state improve.

Until the first window is full (``window_s`` after the start) the pseudoranges carry a robust
kernel (``bootstrap_kernel``, default the one-sided Tukey: reflected signals arrive late)
instead of the mixture: EM needs a window's worth of residuals to separate line-of-sight from
late signals, and the state it starts from must already be robust. The mixture is first fitted
to the residuals of that robust solution.

States leaving the window are dropped without a marginal prior; the window's first pose gets
the loose prior of :func:`fgnav.graph.urban.prior_factors`. While the vehicle has dead-reckoned
less than ``align_until_m``, a new pose starts at the dead reckoning aligned to the SPP fixes
so far (causal), afterwards at the previous estimate moved by the odometry.
"""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np

from fgnav.constants import C_M_PER_S
from fgnav.errors import SolverError
from fgnav.graph import model
from fgnav.graph.mixture import fit_mixture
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
from fgnav.graph.urban_init import align_dead_reckoning, dead_reckon_2d, predicted_range_m
from fgnav.graph.urban_solve import MIXTURE_START, UrbanSolution, cn0_class

__all__ = ["solve_window_mixture", "window_residuals"]


def window_residuals(pb: UrbanProblem, values: gtsam.Values, rows: np.ndarray) -> np.ndarray:
    """Measured minus predicted pseudorange [m] of ``rows`` at ``values`` (numpy; the same
    model as the factor: geometric range with the Sagnac term plus c times the clock)."""
    out = np.empty(rows.size)
    ks = pb.epoch[rows]
    for k in np.unique(ks):
        sel = ks == k
        r = rows[sel]
        r_e = pb.frame.to_e(values.atPose3(X(int(k))).translation())
        clk = np.where(pb.glonass[r], values.atDouble(G(int(k))) if has_glonass(pb, int(k))
                       else 0.0, values.atDouble(B(int(k))))
        out[sel] = pb.pr_m[r] - predicted_range_m(pb.sat_ecef_m[r], r_e) - C_M_PER_S * clk
    return out


def _keys(pb, k):
    return (X(k), B(k), D(k)) + ((G(k),) if has_glonass(pb, k) else ())


def solve_window_mixture(pb: UrbanProblem, *, clock: ClockModel = TCXO, window_s: float = 20.0,
                         align_until_m: float = 50.0, lm_iterations: int = 10,
                         em_iterations: int = 5, bootstrap_kernel: str | None = "atukey"
                         ) -> UrbanSolution:
    """The causal sliding-window mixture (module docstring).

    Raises
    ------
    SolverError
        The optimiser returned non-finite values.
    """
    t0 = time.perf_counter()
    E = pb.n_epochs
    pos = np.full((E, 3), np.nan)
    weight = np.ones(pb.pr_m.size)
    cls = cn0_class(pb.cn0_dbhz)
    mix = MIXTURE_START
    dr, dr_yaw = dead_reckon_2d(pb.t_s, pb.odo_vel_b_mps[:, 0], pb.odo_rate_b_radps[:, 2])
    travelled = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dr, axis=0), axis=1))]
    spp_t = pb.frame.to_t(pb.spp_ecef_m)
    est = gtsam.Values()
    est.insert(ISB, float(pb.init_isb_s))
    fixed: dict[int, list] = {}
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(lm_iterations)
    lm.setLinearSolverType("MULTIFRONTAL_QR")
    lo = 0
    for k in range(E):
        while pb.t_s[lo] < pb.t_s[k] - window_s:
            for key in _keys(pb, lo):
                est.erase(key)
            fixed.pop(lo, None)
            lo += 1
        if travelled[k] < align_until_m:
            ang, shift = align_dead_reckoning(dr[:k + 1], spp_t[:k + 1, :2])
            Rz = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
            up = float(np.nanmedian(spp_t[:k + 1, 2]))
            pose = gtsam.Pose3(gtsam.Rot3.Yaw(dr_yaw[k] + ang), np.r_[dr[k] @ Rz.T + shift, up])
            if k == 0:
                initial_values(pb, 0, est, pose=pose, clock_s=pb.init_clock_s[0], drift=0.0)
            else:
                dt = float(pb.t_s[k] - pb.t_s[k - 1])
                b, d = est.atDouble(B(k - 1)), est.atDouble(D(k - 1))
                initial_values(pb, k, est, pose=pose, clock_s=b + dt * d, drift=d)
        else:
            dt = float(pb.t_s[k] - pb.t_s[k - 1])
            pose = est.atPose3(X(k - 1)).compose(odometry_factor(pb, k - 1).measured())
            b, d = est.atDouble(B(k - 1)), est.atDouble(D(k - 1))
            initial_values(pb, k, est, pose=pose, clock_s=b + dt * d, drift=d)
        g = gtsam.NonlinearFactorGraph()
        for f in prior_factors(pb, est, first=lo):
            g.add(f)
        for j in range(lo, k + 1):
            if j not in fixed:
                fl = [level_factor(pb, j, est)]
                if has_glonass(pb, j):
                    fl.append(isb_factor(j, est))
                if j > 0:
                    fl.append(odometry_factor(pb, j - 1))
                    fl += clock_factors(pb, j - 1, clock, est) if est.exists(B(j - 1)) else []
                fixed[j] = fl
            for f in fixed[j][:2 if has_glonass(pb, j) else 1]:
                g.add(f)
            if j > lo:
                for f in fixed[j][2 if has_glonass(pb, j) else 1:]:
                    g.add(f)
        rows = np.concatenate([pb.rows(j) for j in range(lo, k + 1)])
        full = pb.t_s[k] - pb.t_s[0] >= window_s
        if full:
            z = window_residuals(pb, est, rows) / pb.sigma_m[rows]
            w, m = mix.factor_terms(z, cls[rows])
            for jj, i in enumerate(rows):
                sd = pb.sigma_m[i] / math.sqrt(w[jj])
                g.add(pseudorange_factor(pb, int(i), gtsam.noiseModel.Isotropic.Sigma(1, sd),
                                         pr_offset_m=pb.sigma_m[i] * m[jj]))
        else:
            for i in rows:
                g.add(pseudorange_factor(pb, int(i), model.range_noise(pb.sigma_m[i],
                                                                       bootstrap_kernel)))
        win = gtsam.Values()
        for key in [ISB] + [kk for j in range(lo, k + 1) for kk in _keys(pb, j)]:
            if gtsam.Symbol(key).chr() == ord("x"):
                win.insert(key, est.atPose3(key))
            else:
                win.insert(key, est.atDouble(key))
        res = gtsam.LevenbergMarquardtOptimizer(g, win, lm).optimize()
        p = res.atPose3(X(k)).translation()
        if not np.all(np.isfinite(p)):
            raise SolverError(f"window:mixture: non-finite estimate at epoch {k}")
        pos[k] = pb.frame.to_e(p)
        est.update(res)
        z = window_residuals(pb, res, rows) / pb.sigma_m[rows]
        if full or pb.t_s[k + 1 if k + 1 < E else k] - pb.t_s[0] >= window_s:
            mix = fit_mixture(z, mix, cls[rows], iterations=em_iterations)
        now = pb.rows(k)
        weight[now] = mix.responsibilities(z[-now.size:], cls[now])[:, 0]
    return UrbanSolution(t_s=pb.t_s, pos_ecef_m=pos, weight=weight,
                         runtime_s=time.perf_counter() - t0,
                         info={"window_s": window_s, "mixture": mix.as_dict()})
