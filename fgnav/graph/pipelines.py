"""Graph pipelines in the registry: ``isam2:<nlos>``, ``batch:<nlos>``, ``fixedlag:<nlos>``,
``sliding:<nlos>`` (host-centric, thesis-equivalent) and ``swarm-isam2:<nlos>``,
``swarm-fixedlag:<nlos>``, ``swarm-sliding:<nlos>``, ``swarm-batch:<nlos>`` (joint swarm).

NLOS handling in the graph:

* ``none``: raw ranges, Gaussian; ``oracle``: true NLOS samples dropped (a bound; reads truth);
* ``detect`` / ``rwgh`` / ``irwgh``: the ranges the EKF pipeline of the same name fed its
  filter (cleaned by thesis ch. 5 / 6, with their extra variances), so the graph and the EKF
  see the same cleaned data;
* ``flag``: raw ranges with the samples the ch. 5 detector flagged dropped;
* ``huber``, ``cauchy``, ``dcs``, ``tukey``, ``gm``, ``acauchy``, ``atukey``: raw ranges with a
  robust kernel (width ``graph.kernel_width`` sigmas, 0 = the kernel's default);
* ``gnc`` (batch only): raw ranges, ``GncLMOptimizer`` with every non-UWB factor a known inlier.

``isam2`` reports two rows: causal (the estimate of keyframe k read right after the update at k)
and smoothed (the final iSAM2 estimate); ``batch`` reports its LM/GNC optimum (smoothed);
``fixedlag`` and ``sliding`` (iSAM2 over a sliding window re-anchored on marginal priors, bounded
memory) report causal only.
"""

from __future__ import annotations

import time

import numpy as np

from fgnav.graph.model import KERNELS
from fgnav.graph.solver import GraphConfig, GraphFailure, run_graph
from fgnav.pipelines import DEFAULT_PIPELINES, PipelineResult, PipelineSpec, RunContext, register

CLEANED = ("detect", "rwgh", "irwgh")
ROBUST = tuple(KERNELS)
NLOS_GRAPH = ("none", "oracle", *CLEANED, "flag", *ROBUST)


def graph_config(ctx: RunContext, solver: str, nlos: str) -> GraphConfig:
    g = ctx.ds.scenario.graph
    return GraphConfig(
        keyframe_hz=g.keyframe_hz,
        solver=solver,
        batch_optimizer="gnc" if nlos == "gnc" else "lm",
        fixed_lag_s=g.fixed_lag_s,
        window_s=g.window_s,
        factorization=g.factorization,
        relinearize_skip=g.relinearize_skip,
        relinearize_threshold=g.relinearize_threshold,
        kernel=nlos if nlos in ROBUST else None,
        kernel_width=g.kernel_width,
        clock_model=g.clock_model,
        clock_sd_floor_s=g.clock_sd_floor_s,
        imu_bias_model=g.imu_bias_model,
        wingman_error_tau_s=ctx.ekf_cfg.wingman_error_tau_s,
    )


def ranges_for(ctx: RunContext, nlos: str):
    """(ranges (W, M) with NaN = dropped, extra variance (W, M) or None) of an NLOS handling."""
    ds = ctx.ds
    if nlos in ("none", "gnc", *ROBUST):
        return ds.uwb_range, None
    if nlos == "oracle":
        return np.where(ds.uwb_nlos, np.nan, ds.uwb_range), None  # the bound: reads truth
    source = "detect" if nlos == "flag" else nlos
    if source not in ctx.nlos_records:
        from fgnav.pipelines import get

        get(f"ekf:{source}").run(ctx)
    rec = ctx.nlos_records[source]
    if nlos == "flag":
        return np.where(rec.flags, np.nan, ds.uwb_range), None
    return rec.ranges_used, rec.extra_var


def _runner(estimator: str, nlos: str):
    swarm = estimator.startswith("swarm-")
    solver = estimator.removeprefix("swarm-")
    name = f"{estimator}:{nlos}"

    def run(ctx: RunContext) -> list[PipelineResult]:
        ds = ctx.ds
        cfg = graph_config(ctx, solver, nlos)
        ranges, extra = ranges_for(ctx, nlos)
        wingmen = None if swarm else ctx.wingmen
        t0 = time.perf_counter()
        try:
            out = run_graph(ds, cfg, "swarm" if swarm else "host", wingmen=wingmen,
                            ranges=ranges, extra_var=extra)
        except GraphFailure as exc:
            raise RuntimeError(f"{name}: {exc}") from exc
        runtime = time.perf_counter() - t0
        extras = {"graph": {k: v for k, v in out.info.items() if k != "failures"},
                  "failures": out.info["failures"]}
        rows = []
        reads_truth = nlos == "oracle"
        if solver != "batch":
            uavs = out.causal if swarm else [out.causal[0], *ctx.wingmen]
            rows.append(PipelineResult(name, estimator, nlos, "causal", out.causal[0], uavs,
                                       runtime, reads_truth, extras))
        if out.smoothed is not None and (solver == "batch" or solver == "isam2"):
            uavs = out.smoothed if swarm else [out.smoothed[0]]
            rt = runtime if solver == "batch" else 0.0
            rows.append(PipelineResult(name, estimator, nlos, "smoothed", out.smoothed[0], uavs,
                                       rt, reads_truth, extras))
        for r in rows:
            ctx.host_solutions[f"{name}/{r.mode}"] = r.host
        return rows

    return run


_DESCR = {
    "isam2": "host-centric GTSAM graph (wingman Point3 priors + RangeFactor3D), iSAM2",
    "fixedlag": "host-centric GTSAM graph, IncrementalFixedLagSmoother (causal)",
    "sliding": "host-centric GTSAM graph, iSAM2 over a sliding window re-anchored on a "
               "marginal prior (causal)",
    "batch": "host-centric GTSAM graph, Levenberg-Marquardt over the whole run (smoothed)",
    "swarm-isam2": "joint swarm graph (RangeFactorPose3 between UAV poses), iSAM2",
    "swarm-fixedlag": "joint swarm graph, IncrementalFixedLagSmoother (causal)",
    "swarm-sliding": "joint swarm graph, sliding-window iSAM2 (causal)",
    "swarm-batch": "joint swarm graph, Levenberg-Marquardt over the whole run (smoothed)",
}


def _register_all():
    for est, descr in _DESCR.items():
        nlos_set = NLOS_GRAPH + (("gnc",) if est.endswith("batch") else ())
        for nlos in nlos_set:
            extra = {"oracle": " (BOUND: reads the true NLOS mask)"}.get(nlos, "")
            register(PipelineSpec(f"{est}:{nlos}", est, nlos, f"{descr}; NLOS: {nlos}{extra}",
                                  _runner(est, nlos), reads_truth=nlos == "oracle"))


_register_all()
for _name in ("isam2:irwgh", "isam2:flag", "isam2:acauchy", "swarm-sliding:acauchy"):
    if _name not in DEFAULT_PIPELINES:
        DEFAULT_PIPELINES.append(_name)
