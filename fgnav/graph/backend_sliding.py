"""Sliding-window iSAM2 re-anchored on marginal priors (``GraphConfig.solver = "sliding"``)."""

from __future__ import annotations

import gtsam

from fgnav.graph.backends import ISAM2Backend, collect
from fgnav.graph.config import GraphConfig
from fgnav.graph.recovery import failure_event
from fgnav.graph.store import FactorStore, subset_values

__all__ = ["SlidingWindowBackend"]


class SlidingWindowBackend(ISAM2Backend):
    """iSAM2 over a sliding window, re-anchored on marginal priors.

    Every ``window_s`` the joint marginal of the boundary variables at the newest keyframe
    ``a = k`` is taken from the Bayes tree (``ISAM2.joint``): right after the update at ``a``
    it holds exactly the information of the factors up to ``a``, linearised at the current
    linearisation point. ``fixed_lag_s`` later (at ``k = a + lag``) a fresh iSAM2 is started
    from that marginal (``LinearContainerFactor`` s, linearisation points fixed) and the
    factors after ``a``, so the history stays between ``fixed_lag_s`` and
    ``fixed_lag_s + window_s`` and no factor is counted twice. The fresh solver relinearises
    the window at the current estimate while the marginal keeps the point it was taken at, so
    the newest estimate can move at a re-anchoring. A marginal gtsam cannot compute is skipped
    (the window grows until the next anchor); a fresh solver gtsam fails on, with the current
    factorization and then with QR, is dropped and the old solver kept. A rebuild refeeds the
    current anchor's prior and the factors after it.
    """

    def __init__(self, cfg: GraphConfig, store: FactorStore, failures: list, kf_dt_s: float):
        super().__init__(cfg, store, failures, kf_dt_s)
        self.period_kf = max(1, int(round(cfg.window_s / kf_dt_s)))
        self.lag_kf = max(1, int(round(cfg.fixed_lag_s / kf_dt_s)))
        self.max_gap_kf = max(1, self.lag_kf - 1)
        self.anchor = None  # (keyframe a, prior factors) the current iSAM2 starts from
        self.pending = {}  # anchor keyframe -> prior factors, waiting to be used
        self.n_reanchors = 0

    def after_update(self, k, t_k, boundary) -> bool:
        """Take an anchor's marginal at ``k`` every ``window_s``; re-anchor on the one taken
        ``fixed_lag_s`` ago (returns True when it re-anchored)."""
        if k > 0 and k % self.period_kf == 0:
            keys = boundary(k)
            try:
                joint = self.solver.joint(keys)
            except RuntimeError as exc:
                self.failures.append(failure_event(t_k, "anchor marginal", exc,
                                                   "anchor skipped"))
            else:
                theta = subset_values(self.solver.getLinearizationPoint(), keys)
                self.pending[k] = [gtsam.LinearContainerFactor(joint.at(i), theta)
                                   for i in range(joint.size()) if joint.at(i) is not None]
        a = k - self.lag_kf
        if a in self.pending:
            return self.reanchor(k, t_k, a, self.pending.pop(a))
        return False

    def reanchor(self, k: int, t_k: float, a: int, prior: list) -> bool:
        """Replace the solver by a fresh iSAM2 on the marginal ``prior`` of keyframe ``a`` and
        the stored factors after it; False (old solver kept, recorded) if gtsam fails."""
        graph = gtsam.NonlinearFactorGraph()
        for f in prior:
            graph.add(f)
        collect(self.store, range(a + 1, k + 1), k, False, graph=graph)
        vals = subset_values(self.solver.calculateEstimate(), graph.keyVector())
        for factorization in dict.fromkeys((self.factorization, "QR")):
            solver = self._new_solver(factorization)
            try:
                solver.update(graph, vals)
            except RuntimeError as exc:
                self.failures.append(failure_event(t_k, "re-anchoring", exc,
                                                   f"{factorization} failed"))
                continue
            self.factorization = factorization
            break
        else:
            self.failures[-1]["recovery"] = "anchor skipped, old solver kept"
            return False
        self.solver = solver
        self.anchor = (a, prior)
        self.n_reanchors += 1
        # The Python copies before the anchor are no longer needed, even by a rebuild.
        for kk in range(a + 1):
            self.store.factors_by_kf[kk] = None
        self.store.forget_before(a - 1 - self.max_gap_kf)
        return True

    def _rebuild_graph(self, k, drop_measurements):
        graph = gtsam.NonlinearFactorGraph()
        first = 0
        if self.anchor is not None:  # the anchor's prior and the factors after it
            first = self.anchor[0] + 1
            for f in self.anchor[1]:
                graph.add(f)
        window = [kk for kk, fl in enumerate(self.store.factors_by_kf)
                  if fl is not None and kk >= first]
        return collect(self.store, window, k, drop_measurements, graph=graph)

    def smoothed(self):
        return None

    def info(self) -> dict:
        return {"reanchors": self.n_reanchors}
