"""The pipeline catalogue: every ``estimator:nlos`` pipeline fgnav runs, built in one place.

:func:`catalogue` returns the specs of :mod:`fgnav.pipelines.ekf` and
:mod:`fgnav.pipelines.graph` in a fixed order; :data:`DEFAULT_PIPELINES` is the set ``fgnav
run`` runs without ``--pipelines``; :func:`resolve_names` turns a ``--pipelines`` value into
names. Nothing registers itself at import time.
"""

from __future__ import annotations

from functools import cache

from fgnav.errors import ConfigError
from fgnav.pipelines.base import EkfRun, PipelineResult, PipelineSpec, RunContext
from fgnav.pipelines.ekf import ekf_specs
from fgnav.pipelines.graph import GRAPH_ESTIMATORS, graph_specs

__all__ = ["catalogue", "get", "resolve_names", "DEFAULT_PIPELINES", "PipelineSpec",
           "PipelineResult", "RunContext", "EkfRun", "GRAPH_ESTIMATORS"]

DEFAULT_PIPELINES = ("tc:none", "ekf:none", "ekf:detect", "ekf:irwgh", "ekf:oracle",
                     "isam2:irwgh", "isam2:flag", "isam2:acauchy", "swarm-sliding:acauchy")
"""Pipelines of ``fgnav run`` without ``--pipelines``."""


@cache
def catalogue() -> dict[str, PipelineSpec]:
    """Every pipeline, by name, in catalogue order (EKF first, then the graphs)."""
    return {s.name: s for s in (*ekf_specs(), *graph_specs())}


def get(name: str) -> PipelineSpec:
    """The spec called ``name``; :class:`~fgnav.errors.ConfigError` naming the known ones."""
    cat = catalogue()
    if name not in cat:
        raise ConfigError("pipelines", f"unknown pipeline {name!r} (see --pipelines list;"
                          f" known: {', '.join(cat)})")
    return cat[name]


def resolve_names(arg: str | None, *, truth: bool = True) -> list[str]:
    """``--pipelines`` value -> list of names.

    ``None``: the default set; ``"all"``: every pipeline. Without truth (``truth=False``) the
    default and ``all`` sets leave out the pipelines that read it, and naming one is refused.
    """
    cat = catalogue()
    if arg is None:
        names = list(DEFAULT_PIPELINES)
    elif arg.strip() == "all":
        names = list(cat)
    else:
        names = list(dict.fromkeys(n.strip() for n in arg.split(",") if n.strip()))
        if not names:
            raise ConfigError("pipelines", "empty pipeline list")
        for n in names:
            spec = get(n)
            if spec.reads_truth and not truth:
                raise ConfigError("pipelines", f"{n!r} reads the true NLOS mask (a bound),"
                                  " and the dataset has no truth")
        return names
    return [n for n in names if truth or not cat[n].reads_truth]
