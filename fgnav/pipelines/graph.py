"""Graph pipelines: ``isam2``, ``fixedlag``, ``sliding``, ``batch`` (host-centric,
thesis-equivalent: the wingmen's own EKF solutions enter as priors) and ``swarm-isam2``,
``swarm-fixedlag``, ``swarm-sliding``, ``swarm-batch`` (every UAV in one graph), each with every
NLOS handling a graph can take (:mod:`fgnav.nlos.handlings`).

Rows: ``isam2`` gives a causal row (the estimate of keyframe k read right after the update at
k) and a smoothed row (the final estimate); ``batch`` its optimum (smoothed); ``fixedlag`` and
``sliding`` causal only. See ``docs/pipelines.md``.
"""

from __future__ import annotations

import time

from fgnav.errors import SolverError
from fgnav.graph.solver import GraphConfig, GraphFailure, run_graph
from fgnav.nlos.handlings import HANDLINGS, NlosHandling
from fgnav.pipelines.base import PipelineResult, PipelineSpec, RunContext

__all__ = ["graph_specs", "graph_config", "GRAPH_ESTIMATORS"]

GRAPH_ESTIMATORS = {
    "isam2": "host-centric GTSAM graph (wingman Point3 priors + RangeFactor3D), iSAM2",
    "fixedlag": "host-centric GTSAM graph, IncrementalFixedLagSmoother (causal)",
    "sliding": "host-centric GTSAM graph, iSAM2 over a sliding window re-anchored on a"
               " marginal prior (causal)",
    "batch": "host-centric GTSAM graph, Levenberg-Marquardt over the whole run (smoothed)",
    "swarm-isam2": "joint swarm graph (RangeFactorPose3 between UAV poses), iSAM2",
    "swarm-fixedlag": "joint swarm graph, IncrementalFixedLagSmoother (causal)",
    "swarm-sliding": "joint swarm graph, sliding-window iSAM2 (causal)",
    "swarm-batch": "joint swarm graph, Levenberg-Marquardt over the whole run (smoothed)",
}
"""Graph estimators -> description."""


def graph_config(ctx: RunContext, solver: str, h: NlosHandling) -> GraphConfig:
    """The solver configuration of one graph pipeline from the ``[graph]`` section."""
    return GraphConfig.from_section(
        ctx.config.graph, solver=solver, batch_optimizer=h.optimizer, kernel=h.kernel,
        wingman_error_tau_s=ctx.config.ekf.wingman_error_tau_s)


def _runner(estimator: str, h: NlosHandling):
    swarm = estimator.startswith("swarm-")
    solver = estimator.removeprefix("swarm-")
    name = f"{estimator}:{h.name}"

    def run(ctx: RunContext) -> list[PipelineResult]:
        ds = ctx.ds
        ctx.check_handling(h)
        cfg = graph_config(ctx, solver, h)
        ranges, extra = h.graph_ranges(ds, ctx.record_of)
        wingmen = None if swarm else ctx.wingmen
        t0 = time.perf_counter()
        try:
            out = run_graph(ds, cfg, "swarm" if swarm else "host", wingmen=wingmen,
                            ranges=ranges, extra_var=extra)
        except GraphFailure as exc:
            raise SolverError(f"{name}: {exc}") from exc
        runtime = time.perf_counter() - t0
        extras = {"graph": {k: v for k, v in out.info.items() if k != "failures"},
                  "failures": out.info["failures"]}
        rows = []
        if solver != "batch":
            uavs = out.causal if swarm else [out.causal[0], *ctx.wingmen]
            rows.append(PipelineResult(name, estimator, h.name, "causal", out.causal[0], uavs,
                                       runtime, h.reads_truth, None, extras))
        if out.smoothed is not None and solver in ("batch", "isam2"):
            uavs = out.smoothed if swarm else [out.smoothed[0]]
            rt = runtime if solver == "batch" else 0.0
            rows.append(PipelineResult(name, estimator, h.name, "smoothed", out.smoothed[0],
                                       uavs, rt, h.reads_truth, None, extras))
        return rows

    return run


def graph_specs() -> list[PipelineSpec]:
    """The graph pipelines, in catalogue order."""
    specs = []
    for est, descr in GRAPH_ESTIMATORS.items():
        for h in HANDLINGS.values():
            if not h.for_graph or (h.batch_only and not est.endswith("batch")):
                continue
            specs.append(PipelineSpec(f"{est}:{h.name}", est, h,
                                      f"{descr}; NLOS: {h.description}", _runner(est, h)))
    return specs
