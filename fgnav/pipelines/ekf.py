"""EKF pipelines: ``tc:none`` (host tightly coupled only) and ``ekf:<nlos>`` (the thesis'
cooperative EKF) for every NLOS handling an EKF can take."""

from __future__ import annotations

import time

from fgnav.ekf import run_tc
from fgnav.nlos.handlings import HANDLINGS, NlosHandling
from fgnav.pipelines.base import PipelineResult, PipelineSpec, RunContext

__all__ = ["ekf_specs"]


def _rows(ctx: RunContext, name: str, h: NlosHandling, host, runtime_s: float, record=None,
          *, cooperative: bool = True):
    # a cooperative row stands for the host and the wingmen solutions it used; tc uses none
    uavs = [host, *ctx.wingmen] if cooperative else [host]
    return [PipelineResult(name=name, estimator=name.split(":")[0], nlos=h.name, mode="causal",
                           host=host, uavs=uavs, runtime_s=runtime_s,
                           reads_truth=h.reads_truth, record=record)]


def _run_tc(ctx: RunContext) -> list[PipelineResult]:
    t0 = time.perf_counter()
    host = run_tc(ctx.ds, 0, ctx.config.ekf)
    return _rows(ctx, "tc:none", HANDLINGS["none"], host, time.perf_counter() - t0,
                 cooperative=False)


def _cooperative(h: NlosHandling):
    def run(ctx: RunContext) -> list[PipelineResult]:
        r = ctx.ekf_run(h)
        return _rows(ctx, f"ekf:{h.name}", h, r.host, r.runtime_s, r.record)

    return run


def ekf_specs() -> list[PipelineSpec]:
    """The EKF pipelines, in catalogue order."""
    specs = [PipelineSpec("tc:none", "tc", HANDLINGS["none"],
                          "host tightly coupled GNSS/INS only, no UWB", _run_tc)]
    for h in HANDLINGS.values():
        if h.for_ekf:
            specs.append(PipelineSpec(f"ekf:{h.name}", "ekf", h,
                                      f"cooperative EKF (thesis ch. 4); NLOS: {h.description}",
                                      _cooperative(h)))
    return specs
