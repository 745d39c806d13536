"""NLOS handlings: one object per way of treating the UWB ranges, for every estimator.

An :class:`NlosHandling` says, in one place, everything a pipeline needs about it:

* its ``name`` (the ``nlos`` part of ``estimator:nlos``), ``description`` and whether it
  ``reads_truth`` (only the labelled bound ``oracle`` does);
* for the cooperative EKF (``for_ekf``): the ranges handed to the filter (:meth:`input_ranges`)
  and the per-epoch range processor (:meth:`make_processor`, ``None``: ranges as given);
* for the graphs (``for_graph``): the ranges and extra variances the range factors get
  (:meth:`graph_ranges`), the robust ``kernel`` applied to them (``None``: Gaussian), the batch
  ``optimizer`` (``"lm"`` or ``"gnc"``) and whether only batch graphs take it (``batch_only``).

A handling that cleans ranges with an EKF range processor (``detect``, ``rwgh``, ``irwgh``) is
shared with the graphs through the processor's :class:`~fgnav.nlos.processors.NlosRecord`:
:meth:`graph_ranges` receives a ``record_of(name)`` callable that returns the record of the EKF
run with handling ``name`` (run once per dataset by the pipeline layer).

:data:`HANDLINGS` lists them all; a new handling is one class here and one line there.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fgnav.config import NlosConfig
from fgnav.errors import DataError
from fgnav.measurements import Dataset
from fgnav.nlos.processors import DetectCompensate, NlosRecord, Rwgh

__all__ = ["NlosHandling", "HANDLINGS", "ROBUST_KERNELS", "handling"]

ROBUST_KERNELS = ("huber", "cauchy", "dcs", "tukey", "gm", "acauchy", "atukey")
"""Robust kernels the graphs apply to raw ranges (``acauchy``/``atukey``: one-sided, they
down-weight ranges measured too long, the direction of NLOS errors)."""

RecordOf = Callable[[str], NlosRecord]


class NlosHandling:
    """Base: raw ranges, Gaussian, for every estimator (the ``none`` handling)."""

    name = "none"
    description = "raw UWB ranges"
    reads_truth = False
    for_ekf = True
    for_graph = True
    batch_only = False
    kernel: str | None = None
    optimizer = "lm"
    needs_record: str | None = None
    """Name of the EKF handling whose :class:`NlosRecord` :meth:`graph_ranges` reads."""

    def input_ranges(self, ds: Dataset) -> np.ndarray:
        """Ranges (W, M) [m] handed to the estimator before any processing (NaN: none)."""
        return ds.uwb_range_m

    def make_processor(self, ds: Dataset, cfg: NlosConfig, sigma_uwb_m: float):
        """The EKF's per-epoch range processor, or ``None`` for the ranges as given."""
        return None

    def graph_ranges(self, ds: Dataset, record_of: RecordOf
                     ) -> tuple[np.ndarray, np.ndarray | None]:
        """(ranges (W, M) [m] with NaN = dropped, extra variance (W, M) [m^2] or None)."""
        return self.input_ranges(ds), None


class Oracle(NlosHandling):
    name = "oracle"
    description = "true NLOS samples dropped (BOUND: reads the true NLOS mask)"
    reads_truth = True

    def input_ranges(self, ds: Dataset) -> np.ndarray:
        if ds.truth is None:
            raise DataError("the 'oracle' NLOS handling reads the true NLOS mask, and this"
                            " dataset has no truth; choose a handling that does not")
        return np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m)


class DetectCompensateHandling(NlosHandling):
    name = "detect"
    description = "NLOS identification and compensation (thesis ch. 5)"

    def make_processor(self, ds, cfg, sigma_uwb_m):
        return DetectCompensate(ds, cfg, sigma_uwb_m)

    @property
    def needs_record(self) -> str:
        return self.name

    def graph_ranges(self, ds, record_of):
        rec = record_of(self.name)
        return rec.ranges_used, rec.extra_var


class RwghHandling(DetectCompensateHandling):
    """The EKF gets RWGH's corrected distances; a graph gets RWGH's identification: the raw
    ranges of the links RWGH neither flags nor drops (a rejected epoch drops them all), no
    extra variance (why: docs/pipelines.md, "NLOS handlings")."""

    name = "rwgh"
    description = ("classic RWGH (thesis sec. 6.2): its corrected distances for the EKF, its"
                   " flags on the raw ranges for a graph")
    improved = False

    def make_processor(self, ds, cfg, sigma_uwb_m):
        return Rwgh(ds, self.improved, cfg, sigma_uwb_m)

    def graph_ranges(self, ds, record_of):
        rec = record_of(self.name)
        keep = np.isfinite(rec.ranges_used) & ~rec.flags
        return np.where(keep, ds.uwb_range_m, np.nan), None


class ImprovedRwghHandling(RwghHandling):
    name = "irwgh"
    description = ("improved minimum-residual RWGH (thesis sec. 6.3): its corrected distances for"
                   " the EKF, its flags on the raw ranges for a graph")
    improved = True


class FlagDetected(NlosHandling):
    name = "flag"
    description = "raw ranges, the samples flagged by the ch. 5 detector dropped"
    for_ekf = False
    needs_record = "detect"

    def graph_ranges(self, ds, record_of):
        return np.where(record_of("detect").flags, np.nan, ds.uwb_range_m), None


class RobustKernel(NlosHandling):
    """Raw ranges under a robust kernel (width: ``graph.kernel_width``)."""

    for_ekf = False

    def __init__(self, kernel: str):
        if kernel not in ROBUST_KERNELS:
            raise ValueError(f"unknown robust kernel {kernel!r}")
        self.name = self.kernel = kernel
        sided = " (one-sided)" if kernel.startswith("a") else ""
        self.description = f"raw ranges, robust kernel {kernel}{sided}"


class Gnc(NlosHandling):
    name = "gnc"
    description = "raw ranges, graduated non-convexity (GncLMOptimizer)"
    for_ekf = False
    batch_only = True
    optimizer = "gnc"


HANDLINGS: dict[str, NlosHandling] = {
    h.name: h
    for h in (
        NlosHandling(),
        Oracle(),
        DetectCompensateHandling(),
        RwghHandling(),
        ImprovedRwghHandling(),
        FlagDetected(),
        *(RobustKernel(k) for k in ROBUST_KERNELS),
        Gnc(),
    )
}
"""Every NLOS handling, by name, in catalogue order."""


def handling(name: str) -> NlosHandling:
    """The handling called ``name`` (``KeyError`` naming the known ones otherwise)."""
    try:
        return HANDLINGS[name]
    except KeyError:
        raise KeyError(f"unknown NLOS handling {name!r} (known: {', '.join(HANDLINGS)})"
                       ) from None
