"""Solver back-ends of the graph, one class per ``GraphConfig.solver``, behind :class:`Backend`.

* :class:`ISAM2Backend` (``"isam2"``): iSAM2 over the full history;
* :class:`FixedLagBackend` (``"fixedlag"``): gtsam's ``IncrementalFixedLagSmoother``;
* :class:`SlidingWindowBackend` (``"sliding"``, :mod:`.backend_sliding`): iSAM2 over a
  sliding window re-anchored on marginal priors;
* :class:`BatchBackend` (``"batch"``): the iSAM2 causal pass, then LM or GNC over everything.

Every back-end reads and writes the run's :class:`.store.FactorStore` (the Python copy of the
factors) and appends failure events to the run's ``failures`` list.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import gtsam
import numpy as np

from fgnav.graph.config import GraphConfig
from fgnav.graph.store import MEASUREMENT_KINDS, FactorStore, subset_values

__all__ = ["Backend", "ISAM2Backend", "FixedLagBackend", "BatchBackend", "threshold_map",
           "isam2_params", "optimize_lm", "optimize_gnc", "UNBOUNDED_GAP_KF"]

UNBOUNDED_GAP_KF = int(np.iinfo(np.int64).max)
"""``max_gap_kf`` of back-ends that keep every variable."""


class Backend(Protocol):
    """What the keyframe loop needs from a solver.

    Attributes
    ----------
    max_gap_kf : int
        Longest gap (keyframes) a wingman's error chain may bridge: its last point must still
        be a variable of the solver.
    restarts_chains : bool
        A rebuild may cut wingman chains, so the store keeps each link's start prior.
    weighs_each_factor : bool
        The optimizer weighs every factor (UWB samples are then never merged).
    """

    max_gap_kf: int
    restarts_chains: bool
    weighs_each_factor: bool

    def admit(self, k: int, t_k: float, values: gtsam.Values) -> dict:
        """Called once keyframe ``k``'s factors are in the store: the timestamps [s] of its new
        ``values`` for :meth:`update`."""

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               stamps: dict) -> None:
        """Add the new factors and variables and solve (raises ``RuntimeError`` on failure)."""

    def pose(self, key) -> gtsam.Pose3: ...

    def vector(self, key) -> np.ndarray: ...

    def bias(self, key): ...

    def scalar(self, key) -> float: ...

    def marginal_covariances(self, keys) -> list:
        """Marginal covariance (gtsam tangent order) of each key, None where gtsam fails."""

    def joint_covariance(self, keys) -> np.ndarray:
        """Joint marginal covariance of ``keys`` as one matrix."""

    def after_update(self, k: int, t_k: float, boundary: Callable[[int], list]) -> bool:
        """Called after keyframe ``k``'s update and reads; True if the estimate of ``k`` may
        have changed (re-read it). ``boundary(a)``: the variables factors after keyframe ``a``
        share with those up to ``a``."""

    def rebuild(self, k: int, t_k: float, drop_measurements: bool) -> None:
        """Replace the solver by a fresh QR one fed from the store (without keyframe ``k``'s
        GNSS and UWB factors if ``drop_measurements``); raises ``RuntimeError`` on failure."""

    def smoothed(self) -> gtsam.Values | None:
        """The estimate over the whole run, None if the back-end keeps no full history."""

    def info(self) -> dict:
        """Back-end specific entries of ``GraphRun.info``."""


def threshold_map():
    """Per-type relinearisation thresholds, every key type covered: poses 0.01 rad / 0.5 m,
    velocities 0.5 m/s, biases 1e-3, clocks 1e-7 s (30 m), wingman points 1 m,
    pseudorange corrections 0.5 m."""
    tm = gtsam.ISAM2ThresholdMap()
    tm.insert(("x", np.array([0.01, 0.01, 0.01, 0.5, 0.5, 0.5])))
    tm.insert(("v", np.full(3, 0.5)))
    tm.insert(("b", np.full(6, 1e-3)))
    tm.insert(("c", np.array([1e-7])))
    tm.insert(("d", np.array([1e-7])))
    tm.insert(("l", np.full(3, 1.0)))
    tm.insert(("g", np.array([0.5])))
    return tm


def isam2_params(cfg: GraphConfig, factorization: str) -> gtsam.ISAM2Params:
    """iSAM2 parameters of ``cfg`` with ``factorization`` ("CHOLESKY" or "QR")."""
    p = gtsam.ISAM2Params()
    p.relinearizeSkip = cfg.relinearize_skip
    if cfg.relinearize_threshold > 0:
        p.setRelinearizeThreshold(cfg.relinearize_threshold)
    else:
        p.setRelinearizeThreshold(threshold_map())
    p.setFactorization(factorization)
    p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(cfg.wildfire))
    return p


def collect(store: FactorStore, window, k: int, drop_measurements: bool,
            graph: gtsam.NonlinearFactorGraph | None = None,
            replace: Callable | None = None) -> gtsam.NonlinearFactorGraph:
    """The stored factors of the keyframes ``window`` added to ``graph`` (new if None), keyframe
    ``k``'s GNSS/UWB factors left out if ``drop_measurements``; ``replace(f, kind)`` may swap a
    factor for another."""
    graph = gtsam.NonlinearFactorGraph() if graph is None else graph
    for kk in window:
        for f, kind in store.factors_by_kf[kk]:
            if drop_measurements and kk == k and kind in MEASUREMENT_KINDS:
                continue
            graph.add(f if replace is None else replace(f, kind))
    return graph


class _SolverReads:
    """Estimates and marginals read from ``self.solver`` (an ``ISAM2`` or a fixed-lag
    smoother, whose Bayes tree is ``self._isam()``)."""

    solver: object

    def _isam(self):
        return self.solver

    def pose(self, key):
        return self.solver.calculateEstimatePose3(key)

    def vector(self, key):
        return self.solver.calculateEstimateVector(key)

    def bias(self, key):
        return self.solver.calculateEstimateConstantBias(key)

    def scalar(self, key):
        return self.solver.calculateEstimateDouble(key)

    def marginal_covariances(self, keys) -> list:
        """One ``jointMarginalCovariance`` over all ``keys`` (its diagonal blocks), falling back
        to one ``marginalCovariance`` per key if gtsam fails on the joint."""
        isam = self._isam()
        blocks: list = [None] * len(keys)
        try:
            if len(keys) == 1:
                blocks[0] = isam.marginalCovariance(keys[0])
            else:
                jm = isam.jointMarginalCovariance(keys)
                blocks = [jm.at(key, key) for key in keys]
        except RuntimeError:
            for j, key in enumerate(keys):
                try:
                    blocks[j] = isam.marginalCovariance(key)
                except RuntimeError:
                    pass
        return blocks

    def joint_covariance(self, keys) -> np.ndarray:
        return self._isam().jointMarginalCovariance(list(keys)).fullMatrix()


class ISAM2Backend(_SolverReads):
    """iSAM2 over the full history; a rebuild refeeds every stored factor."""

    restarts_chains = False
    weighs_each_factor = False

    def __init__(self, cfg: GraphConfig, store: FactorStore, failures: list, kf_dt_s: float):
        self.cfg, self.store, self.failures, self.kf_dt_s = cfg, store, failures, kf_dt_s
        self.factorization = cfg.factorization  # QR after a failure
        self.max_gap_kf = UNBOUNDED_GAP_KF
        self.solver = self._new_solver(self.factorization)

    def _new_solver(self, factorization: str):
        return gtsam.ISAM2(isam2_params(self.cfg, factorization))

    def admit(self, k, t_k, values) -> dict:
        return {}

    def update(self, graph, values, stamps) -> None:
        self.solver.update(graph, values)

    def after_update(self, k, t_k, boundary) -> bool:
        return False

    def _rebuild_graph(self, k: int, drop_measurements: bool) -> gtsam.NonlinearFactorGraph:
        window = [kk for kk, fl in enumerate(self.store.factors_by_kf) if fl is not None]
        return collect(self.store, window, k, drop_measurements)

    def rebuild(self, k, t_k, drop_measurements) -> None:
        self.solver = self._new_solver("QR")
        self.factorization = "QR"
        graph = self._rebuild_graph(k, drop_measurements)
        self.solver.update(graph, subset_values(self.store.values, graph.keyVector()))
        # The rebuild is linearised at the initial guesses: relinearise at its solution.
        for _ in range(2):
            self.solver.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None,
                               None, None, True)

    def smoothed(self):
        return self.solver.calculateEstimate()

    def info(self) -> dict:
        return {}


class FixedLagBackend(_SolverReads):
    """gtsam's ``IncrementalFixedLagSmoother`` with lag ``cfg.fixed_lag_s``.

    The store keeps twice the lag (a rebuild needs the lag window only). A rebuild refeeds
    the keyframes of the last lag plus one keyframe; a chain link (wingman point or
    pseudorange correction) whose previous variable is older than that window is replaced by
    the prior its variable would start a chain with.
    """

    restarts_chains = True
    weighs_each_factor = False

    def __init__(self, cfg: GraphConfig, store: FactorStore, failures: list, kf_dt_s: float):
        self.cfg, self.store, self.failures, self.kf_dt_s = cfg, store, failures, kf_dt_s
        self.factorization = cfg.factorization
        self.max_gap_kf = max(1, int(round(cfg.fixed_lag_s / kf_dt_s)) - 1)
        self.timestamps = {}
        self.solver = self._new_solver(self.factorization)

    def _new_solver(self, factorization: str):
        return gtsam.IncrementalFixedLagSmoother(self.cfg.fixed_lag_s,
                                                 isam2_params(self.cfg, factorization))

    def _isam(self):
        return self.solver.getISAM2()

    def admit(self, k, t_k, values) -> dict:
        stamps = {}
        for key in values.keys():
            stamps[key] = t_k
            self.timestamps[key] = t_k
        self._forget_before(k)
        return stamps

    def _forget_before(self, k: int) -> None:
        """Drop the Python copies of factors and values older than twice the lag."""
        n_keep = int(np.ceil(2.0 * self.cfg.fixed_lag_s / self.kf_dt_s)) + 2
        old = k - n_keep
        store = self.store
        if old < 0 or store.factors_by_kf[old] is None:
            return
        store.factors_by_kf[old] = None
        store.forget_keyframe(old)
        for key in [key for key in self.timestamps if gtsam.LabeledSymbol(key).index() == old]:
            del self.timestamps[key]

    def update(self, graph, values, stamps) -> None:
        self.solver.update(graph, values, stamps)

    def after_update(self, k, t_k, boundary) -> bool:
        return False

    def rebuild(self, k, t_k, drop_measurements) -> None:
        self.solver = self._new_solver("QR")
        self.factorization = "QR"
        t_min = t_k - self.cfg.fixed_lag_s
        store = self.store
        window = [kk for kk, fl in enumerate(store.factors_by_kf)
                  if fl is not None and store.t_kf[kk] >= t_min - self.kf_dt_s]

        def restart(f, kind):
            if (kind in ("wingman chain", "gnss error")
                    and gtsam.LabeledSymbol(f.keys()[0]).index() < window[0]):
                # the window starts after this chain's previous variable: the chain starts
                # here again, with the prior its variable would have had
                return store.chain_start_prior[f.keys()[1]]
            return f

        graph = collect(store, window, k, drop_measurements, replace=restart)
        for f in store.carried_information.get(window[0], []):  # the chains start there
            graph.add(f)
        keys = graph.keyVector()
        stamps = {key: self.timestamps[key] for key in keys if key in self.timestamps}
        self.solver.update(graph, subset_values(store.values, keys), stamps)

    def smoothed(self):
        return None

    def info(self) -> dict:
        return {}


def optimize_lm(graph, init, inliers):
    """Levenberg-Marquardt (30 iterations, multifrontal Cholesky); ``inliers`` unused."""
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(30)
    lm.setLinearSolverType("MULTIFRONTAL_CHOLESKY")
    return gtsam.LevenbergMarquardtOptimizer(graph, init, lm).optimize()


def optimize_gnc(graph, init, inliers):
    """``GncLMOptimizer`` (20 GNC and 20 LM iterations) with the factors at indices
    ``inliers`` known inliers."""
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(20)
    gp = gtsam.GncLMParams(lm)
    gp.setKnownInliers(inliers)
    # The clock factors are LinearContainerFactors (no noise model); they are known
    # inliers anyway, so GNC may carry them unweighted.
    gp.setAllowNonNoiseModelFactors(True)
    gp.setMaxIterations(20)
    return gtsam.GncLMOptimizer(graph, init, gp).optimize()


class BatchBackend(ISAM2Backend):
    """The iSAM2 causal pass, then ``optimize(graph, init, inliers)`` (:func:`optimize_lm` or
    :func:`optimize_gnc`) over every stored factor from the final iSAM2 estimate; every
    non-UWB factor is a known inlier."""

    def __init__(self, cfg: GraphConfig, store: FactorStore, failures: list, kf_dt_s: float,
                 optimize: Callable = optimize_lm, weighs_each_factor: bool = False):
        super().__init__(cfg, store, failures, kf_dt_s)
        self.optimize = optimize
        self.weighs_each_factor = weighs_each_factor
        self.runtime_s = float("nan")

    def smoothed(self):
        graph = gtsam.NonlinearFactorGraph()
        inliers = []
        for fl in self.store.factors_by_kf:
            for f, kind in fl:
                if kind != "uwb":
                    inliers.append(graph.size())
                graph.add(f)
        init = self.solver.calculateEstimate()
        t0 = time.perf_counter()
        result = self.optimize(graph, init, inliers)
        self.runtime_s = time.perf_counter() - t0
        return result

    def info(self) -> dict:
        return {"batch_runtime_s": self.runtime_s}
