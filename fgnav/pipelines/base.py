"""What every pipeline shares: its spec, its result rows, and the run context of one dataset.

A pipeline is ``estimator:nlos``: an estimator (``tc``, ``ekf``, the graph estimators) with an
NLOS handling (:mod:`fgnav.nlos.handlings`). :class:`RunContext` caches what pipelines run on the
same dataset share: the wingmen's own EKF solutions (run once) and the EKF range-processing
records the graphs reuse (``detect``/``rwgh``/``irwgh``/``flag``), so a set of pipelines costs
each shared computation once.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from fgnav.config import EstimatorConfig
from fgnav.ekf import run_cooperative, run_wingmen
from fgnav.errors import DataError
from fgnav.measurements import Dataset
from fgnav.nlos.handlings import NlosHandling, handling
from fgnav.nlos.processors import NlosRecord
from fgnav.solution import Solution

__all__ = ["PipelineSpec", "PipelineResult", "RunContext", "EkfRun"]


@dataclass(frozen=True)
class PipelineResult:
    """One row of the report: a pipeline's host solution (and every UAV's it estimates).

    Attributes
    ----------
    name, estimator, nlos : str
        ``estimator:nlos`` and its parts.
    mode : str
        ``"causal"`` or ``"smoothed"``.
    host : Solution
        The host's solution.
    uavs : list of Solution or None
        Every UAV's solution the row stands for (the host first).
    runtime_s : float
        Wall time of the pipeline's own work [s] (shared work excluded).
    reads_truth : bool
        True only for the labelled bound (``oracle``).
    record : NlosRecord or None
        What the EKF range processor did (``detect``/``rwgh``/``irwgh``).
    extras : dict
        Estimator diagnostics (JSON-serialisable), merged into the report row.
    """

    name: str
    estimator: str
    nlos: str
    mode: str
    host: Solution
    uavs: list[Solution] | None
    runtime_s: float
    reads_truth: bool = False
    record: NlosRecord | None = None
    extras: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PipelineSpec:
    """A catalogue entry. ``run(ctx)`` returns one result per mode it produces."""

    name: str
    estimator: str
    handling: NlosHandling
    description: str
    run: Callable[[RunContext], list[PipelineResult]]

    @property
    def nlos(self) -> str:
        return self.handling.name

    @property
    def reads_truth(self) -> bool:
        return self.handling.reads_truth


@dataclass(frozen=True)
class EkfRun:
    """One cooperative-EKF run with an NLOS handling (cached per dataset)."""

    host: Solution
    record: NlosRecord | None
    runtime_s: float


class RunContext:
    """Caches shared by the pipelines run on one dataset.

    Parameters
    ----------
    ds : Dataset
        Measurements (truth, if any, is read only by the ``oracle`` handling).
    config : EstimatorConfig
        The ``[ekf]``, ``[nlos]``, ``[graph]`` settings every pipeline uses.
    """

    def __init__(self, ds: Dataset, config: EstimatorConfig | None = None):
        self.ds = ds
        self.config = config or EstimatorConfig()
        self._wingmen: list[Solution] | None = None
        self.wingmen_runtime_s = 0.0
        self._ekf_runs: dict[str, EkfRun] = {}

    @property
    def uwb_sigma_m(self) -> float:
        """UWB LOS range 1-sigma the estimators assume [m] (``ekf.uwb_sigma_m`` or the spec)."""
        s = self.config.ekf.uwb_sigma_m
        return float(s) if s > 0.0 else float(self.ds.spec.uwb_range_sd_m)

    @property
    def wingmen(self) -> list[Solution]:
        """The wingmen's own tightly coupled EKF solutions at the UWB epochs (run once)."""
        if self._wingmen is None:
            t0 = time.perf_counter()
            self._wingmen = run_wingmen(self.ds, self.config.ekf)
            self.wingmen_runtime_s = time.perf_counter() - t0
        return self._wingmen

    @property
    def wingmen_ready(self) -> bool:
        return self._wingmen is not None

    def check_handling(self, h: NlosHandling) -> None:
        """Refuse a handling the dataset cannot support (``oracle`` without truth)."""
        if h.reads_truth and self.ds.truth is None:
            raise DataError(f"NLOS handling '{h.name}' reads the true NLOS mask, and this"
                            " dataset has no truth; choose a handling that does not")

    def ekf_run(self, h: NlosHandling) -> EkfRun:
        """The cooperative EKF with handling ``h`` (run once per dataset and handling)."""
        if h.name not in self._ekf_runs:
            self.check_handling(h)
            ds = self.ds
            wingmen = self.wingmen
            t0 = time.perf_counter()
            proc = h.make_processor(ds, self.config.nlos, self.uwb_sigma_m)
            ranges = h.input_ranges(ds)
            host = run_cooperative(ds, wingmen, self.config.ekf, proc,
                                   ranges=None if ranges is ds.uwb_range_m else ranges)
            record = proc.record if proc is not None else None
            self._ekf_runs[h.name] = EkfRun(host, record, time.perf_counter() - t0)
        return self._ekf_runs[h.name]

    def record_of(self, name: str) -> NlosRecord:
        """The range-processing record of the EKF run with handling ``name``."""
        rec = self.ekf_run(handling(name)).record
        if rec is None:
            raise ValueError(f"NLOS handling {name!r} has no range processor")
        return rec
