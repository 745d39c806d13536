"""Residual weighting (RWGH) of the host position from UWB ranges (Chen 1999; thesis ch. 6).

Residual weighting solves the host position from many subsets of the anchors, scores each subset
fix by how well it fits its own ranges, and combines the fixes with weights that favour the
well-fitting (LOS) ones. The output position gives the "corrected distances" ``||X - P_i||``
that the thesis feeds to its cooperative filter (thesis sec. 6.4). Two estimators share one
subset solver (the numba kernels of :mod:`fgnav.nlos._rwgh_kernels`, all subsets of an epoch in
one call):

* :func:`rwgh` -- classic RWGH (Chen 1999): every subset of size ``>= min_subset``, weights
  ``1 / R_k``;
* :func:`improved_rwgh` -- the thesis' minimum-residual greedy (sec. 6.3): the best subset of size
  ``min_subset``, grown one anchor at a time by the best extension, weights ``1 / R_i**p``.

Frames, units, invariances and input checks are those of :mod:`fgnav.nlos.trilateration`. The
subset residual (thesis sec. 6.2, corrected: docs/design.md D7) is::

    R_k = sum_{i in S_k} (d_i - ||X_k - P_i||)^2 / |S_k|        [m^2]

A subset is degenerate (residual ``inf``, weight 0, still counted in ``n_solves``) when its fix
does not exist or is not trustworthy: collinear 3-subset, three spheres that do not meet, a
diverged or non-finite Gauss-Newton iterate, ``GDOP > max_gdop`` at the fix, or -- with
``prior_sigma`` -- a mirror ambiguity the prior cannot resolve (the seed within ``3 sigma`` of the
subset's anchor plane). With ``prior_sigma`` a subset whose fix has
``sum(((X_k - prior) / sigma)^2) > 21.1`` (chi-square, 3 dof, 1 - 1e-4) is gated: no weight, not
chosen by the greedy. The prior seeds, disambiguates and gates; it never enters a cost function,
so exact ranges give the exact position. Ties in the minimum-residual choice go to the first
subset in the canonical anchor order.

``fallback = "least_squares_all"`` flags a result equal to the plain least-squares fix of all
valid anchors because no smaller subset got weight: only one subset exists (``m ==
min_subset``), all smaller ones were degenerate or gated, or every fix including the all-anchor
one was gated. No NLOS rejection took place then. No result is ever replaced by the prior. A
geometry so weak that even the all-anchor fix has ``GDOP > max_gdop`` raises ``ValueError``.

Solve counts (``n_solves``, every attempted subset solve), ``m`` valid ranges, ``s = min_subset``:
classic ``sum_{k=s}^{m} C(m, k)``; improved ``C(m, s) + (m - s)(m - s + 1) / 2``.

References
----------
Chen, P.-C. (1999). A non-line-of-sight error mitigation algorithm in location estimation.
*IEEE WCNC 1999*, pp. 316-320. Thesis: sections 6.1-6.4. docs/design.md D6, D7.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations
from typing import NamedTuple

import numpy as np

from fgnav.nlos import _rwgh_kernels as _k
from fgnav.nlos.trilateration import _prepare

__all__ = [
    "DEFAULT_MAX_GDOP",
    "RwghResult",
    "classic_solve_count",
    "improved_rwgh",
    "improved_solve_count",
    "rwgh",
]

DEFAULT_MAX_GDOP = 10.0
"""Largest accepted subset GDOP [-]: beyond it 0.15 m of UWB noise becomes > 1.5 m of position
error, and the subset's mirror-type local minima lie close together (GDOP ~ range / distance of
the host from the anchors' best-fit plane). The choice of 10: docs/design.md D6."""

# The solver's tolerances and iteration limits (_GN_*, _LINEAR_INIT_REL_TOL, _AMBIGUITY_SIGMAS,
# _PRIOR_GATE_CHI2, _RESIDUAL_FLOOR_M2, _GEOM_REL_TOL) live beside the kernels that use them, in
# fgnav.nlos._rwgh_kernels, each with its reason.


@dataclass(frozen=True)
class RwghResult:
    """Result of :func:`rwgh` or :func:`improved_rwgh`.

    Attributes
    ----------
    position : (3,) ndarray, m
        Host position estimate, in the anchors' frame.
    n_solves : int
        Number of subset position solves performed (formula in the module docstring).
    corrected_ranges : (n,) ndarray, m
        ``||position - anchor_i||`` for every input anchor, NaN where the input range was NaN;
        the corrected distances for the cooperative filter (thesis sec. 6.4).
    subset_positions : (k, 3) ndarray, m
        Fixes combined into ``position``: all subsets (classic), or the recorded minimum-residual
        set of each size (improved).
    subset_residuals : (k,) ndarray, m^2
        Their residuals ``R`` (mean squared range residual); ``inf`` marks a degenerate subset.
    subset_gdop : (k,) ndarray
        Their GDOP at the fix; ``inf`` where undefined.
    subset_converged : (k,) ndarray of bool
        Whether Gauss-Newton met its tolerance (always True for closed-form 3-subsets). A
        subset that did not keeps its last iterate and the honest residual there.
    subset_gated : (k,) ndarray of bool
        Whether the fix was rejected by the prior gate (only with ``prior_sigma``).
    weights : (k,) ndarray
        Normalised weights (sum 1) of the fixes; 0 for degenerate or gated subsets.
    subsets : tuple of tuple of int
        Input indices (ascending) of the anchors in each subset, aligned with the arrays above.
    valid : (n,) ndarray of bool
        Which input ranges were used (False where NaN).
    fallback : str or None
        None, or ``"least_squares_all"`` when the result is the plain least-squares fix of all
        valid anchors because no smaller subset got weight (module docstring); then no NLOS
        rejection took place.
    """

    position: np.ndarray
    n_solves: int
    corrected_ranges: np.ndarray
    subset_positions: np.ndarray
    subset_residuals: np.ndarray
    subset_gdop: np.ndarray
    subset_converged: np.ndarray
    subset_gated: np.ndarray
    weights: np.ndarray
    subsets: tuple[tuple[int, ...], ...]
    valid: np.ndarray
    fallback: str | None


def classic_solve_count(n_valid: int, min_subset: int = 4) -> int:
    """Number of subset solves of classic RWGH: ``sum_{k=min_subset}^{n_valid} C(n_valid, k)``."""
    return sum(math.comb(n_valid, k) for k in range(min_subset, n_valid + 1))


def improved_solve_count(n_valid: int, min_subset: int = 4) -> int:
    """Number of subset solves of improved RWGH: ``C(m, s) + sum_{i=s+1}^{m} (m - i + 1)``."""
    if n_valid < min_subset:
        return 0
    return math.comb(n_valid, min_subset) + sum(
        n_valid - i + 1 for i in range(min_subset + 1, n_valid + 1)
    )


# ---- subset tables and the result -----------------------------------------------------------
@lru_cache(maxsize=256)
def _combination_index(m: int, k: int) -> np.ndarray:
    """All ``C(m, k)`` k-subsets of ``range(m)`` in lexicographic order, (C(m,k), k) int64.

    Cached and shared: never modified (left writable so that the kernels see one array type).
    """
    return np.array(list(combinations(range(m), k)), dtype=np.int64).reshape(-1, k)


class _ClassicSubsets(NamedTuple):
    """The subsets of classic RWGH: sizes ``s .. m``, lexicographic within a size."""

    idx: np.ndarray  # (B, m) int64, local anchor indices, -1 padded; the all-anchor set last
    sizes: np.ndarray  # (B,) int64
    blocks: tuple[tuple[int, int, int], ...]  # (first row, end row, size) of each size


@lru_cache(maxsize=64)
def _classic_subsets(m: int, s: int) -> _ClassicSubsets:
    """Cached and shared, like :func:`_combination_index`."""
    parts = [_combination_index(m, k) for k in range(s, m + 1)]
    idx = np.full((sum(p.shape[0] for p in parts), m), -1, dtype=np.int64)
    sizes = np.empty(idx.shape[0], dtype=np.int64)
    blocks, r = [], 0
    for p in parts:
        b, k = p.shape
        idx[r : r + b, :k] = p
        sizes[r : r + b] = k
        blocks.append((r, r + b, k))
        r += b
    return _ClassicSubsets(idx, sizes, tuple(blocks))


def _kernel_inputs(pb, max_gdop):
    """Prior and sigma as arrays with flags (the kernels take no None), and the checked
    ``max_gdop``."""
    max_gdop = float(max_gdop)
    if not max_gdop > 0.0:  # (n unit lines of sight give GDOP >= 3 / sqrt(n))
        raise ValueError(f"max_gdop must be > 0, got {max_gdop}")
    use_prior, use_sigma = pb.prior is not None, pb.sigma is not None
    prior = pb.prior if use_prior else np.zeros(3)
    sigma = pb.sigma if use_sigma else np.ones(3)
    return prior, use_prior, sigma, use_sigma, max_gdop


def _rows(B):
    """Empty per-subset outputs of a kernel: X (B, 3), R, gdop (B,), converged, gated (B,)."""
    return (
        np.empty((B, 3)),
        np.empty(B),
        np.empty(B),
        np.empty(B, dtype=bool),
        np.empty(B, dtype=bool),
    )


def _check_status(status, m, gdop_full, max_gdop):
    if status == _k.FULL_FIX_DEGENERATE:
        raise ValueError(
            f"geometry too weak: the fix from all {m} valid anchors has GDOP {gdop_full:.3g} "
            f"(max_gdop = {max_gdop:g}) or diverged, so every subset is degenerate"
        )
    assert status == _k.OK, status


def _log_weights(merit, exponent):
    """Normalised weights ``R^-p / sum R^-p`` (B,) computed in the log domain; None if all zero.

    ``R^-10`` overflows float64 for R < 1e-31 and underflows for R > 1e31, and the ratio of two
    weights is all that matters, so use ``log w = -p log R`` shifted by its maximum. ``merit`` is
    the floored residual, inf for subsets that get no weight.
    """
    finite = np.isfinite(merit)
    if not np.any(finite):
        return None
    logw = np.full(merit.shape, -np.inf)
    logw[finite] = -exponent * np.log(merit[finite])
    w = np.exp(logw - logw.max())
    return w / w.sum()


def _finish(pb, rows, subsets, n_solves, exponent):
    """Weights, position and the read-only result from the kernel's per-subset ``rows``
    (X, R, gdop, converged, gated) and the ``subsets`` (input indices, ascending)."""
    X, R, g, converged, gated = rows
    # Residual used for weighting: inf if degenerate or gated, floored.
    merit = np.where(gated, np.inf, np.maximum(R, _k._RESIDUAL_FLOOR_M2))
    weights = _log_weights(merit, exponent)
    if weights is None or not np.any(weights[:-1] > 0.0):
        # Only the all-anchor fix (last row; it passed the geometry check) is left, or not even
        # that one (every fix gated by the prior): report the plain least-squares fix, flagged.
        weights = np.zeros(merit.shape)
        weights[-1] = 1.0
        fallback = "least_squares_all"
    else:
        fallback = None
    position = weights @ np.where(weights[:, None] > 0.0, X, 0.0) + pb.origin
    # (degenerate rows may hold NaN fixes; 0 * NaN would poison the mean)
    corrected = np.full(pb.anchors.shape[0], np.nan)
    corrected[pb.valid] = np.linalg.norm(pb.anchors[pb.valid] - position, axis=1)
    arrays = [position, corrected, X + pb.origin, R, g, converged, gated, weights, pb.valid.copy()]
    for a in arrays:
        a.setflags(write=False)
    return RwghResult(
        position=arrays[0],
        n_solves=int(n_solves),
        corrected_ranges=arrays[1],
        subset_positions=arrays[2],
        subset_residuals=arrays[3],
        subset_gdop=arrays[4],
        subset_converged=arrays[5],
        subset_gated=arrays[6],
        weights=arrays[7],
        subsets=subsets,
        valid=arrays[8],
        fallback=fallback,
    )


# ---- estimators ------------------------------------------------------------------------------
def rwgh(anchors, ranges, prior=None, prior_sigma=None, *, min_subset=4, max_gdop=DEFAULT_MAX_GDOP):
    """Classic residual weighting (Chen 1999; thesis sec. 6.2, corrected: docs/design.md D6).

    Solves every subset of ``>= min_subset`` valid anchors and returns the weighted mean of the
    fixes, ``X = sum_k X_k / R_k / sum_k 1 / R_k`` with ``R_k`` the mean squared range residual
    (weights computed in the log domain). Degenerate subsets, the prior gate and the fallback:
    module docstring; degenerate input: :mod:`fgnav.nlos.trilateration`; the choice
    ``min_subset = 4``: docs/design.md D6.

    Parameters
    ----------
    anchors : (n, 3) array_like, m
        Wingman positions in one Cartesian frame (NaN allowed where the range is NaN).
    ranges : (n,) array_like, m
        Measured host-wingman ranges; NaN marks a missing link (dropped).
    prior : (3,) array_like, m, optional
        Predicted host position (e.g. INS); resolves mirror ambiguities and seeds near-coplanar
        subsets, never enters a cost function.
    prior_sigma : float or (3,) array_like, m, optional
        Standard deviation of ``prior`` (per axis of the frame), including the few-metre spread of
        a subset fix; enables the mirror-ambiguity test and the prior gate.
    min_subset : int, default 4
        Smallest subset size (>= 3). With 3 in 3D the triples fit exactly (residual ~ 0).
    max_gdop : float, default :data:`DEFAULT_MAX_GDOP`
        Subsets with a larger GDOP at their fix are degenerate (zero weight).

    Returns
    -------
    RwghResult
        ``n_solves = sum_{k=min_subset}^{m} C(m, k)`` for ``m`` valid ranges (382 for m = 9,
        min_subset = 4; 466 for min_subset = 3); one row per subset, the all-anchor fix last.

    Raises
    ------
    ValueError
        On degenerate input (:mod:`fgnav.nlos.trilateration`, "Degenerate input").
    """
    pb = _prepare(anchors, ranges, prior, prior_sigma, min_subset)
    prior_l, use_prior, sigma, use_sigma, max_gdop = _kernel_inputs(pb, max_gdop)
    m = pb.P.shape[0]
    table = _classic_subsets(m, min_subset)
    rows = _rows(table.idx.shape[0])
    status = _k.classic(
        pb.P, pb.d, prior_l, use_prior, sigma, use_sigma, max_gdop, table.idx, table.sizes, *rows
    )
    _check_status(status, m, rows[2][-1], max_gdop)
    subsets = []
    for r0, r1, k in table.blocks:
        subsets.extend(map(tuple, np.sort(pb.order[table.idx[r0:r1, :k]], axis=1).tolist()))
    n_solves = classic_solve_count(m, min_subset)
    assert n_solves == len(subsets)
    return _finish(pb, rows, tuple(subsets), n_solves, 1.0)


def improved_rwgh(
    anchors,
    ranges,
    prior=None,
    prior_sigma=None,
    exponent=10,
    *,
    min_subset=4,
    max_gdop=DEFAULT_MAX_GDOP,
):
    """Improved RWGH by the minimum-residual criterion (thesis sec. 6.3, docs/design.md D6).

    1. Solve all ``C(m, s)`` subsets of size ``s = min_subset``; keep the one with the smallest
       residual as ``B_s`` and record ``X_s, R_s``.
    2. For ``i = s+1 .. m``: solve ``B_{i-1} + {j}`` for every valid anchor ``j`` not in it
       (``m - i + 1`` solves, Gauss-Newton started from ``X_{i-1}``), keep the smallest residual
       as ``B_i``, record ``X_i, R_i``.
    3. ``X = sum_i w_i X_i / sum_i w_i`` with ``w_i = R_i^-exponent``, computed in the log domain
       (``log w_i = -p log R_i``, shifted by the maximum before ``exp``) because ``R ~ 1e-4 m^2``
       to the power 10 is 1e40.

    Degenerate or gated subsets (module docstring) rank last: they are chosen only if every
    candidate of a step is (then the first is grown, with zero weight).

    Parameters
    ----------
    anchors, ranges, prior, prior_sigma, min_subset, max_gdop
        As in :func:`rwgh`.
    exponent : float, default 10
        Weight exponent ``p`` (thesis Table 6.1 uses 10 on residuals in m; here R is in m^2).

    Returns
    -------
    RwghResult
        ``n_solves = C(m, s) + sum_{i=s+1}^{m} (m - i + 1)`` (141 for m = 9, s = 4; 105 for
        s = 3); one row per recorded set ``B_s .. B_m`` (the last is all valid anchors).

    Raises
    ------
    ValueError
        On degenerate input (:mod:`fgnav.nlos.trilateration`, "Degenerate input"), or a
        non-positive exponent.
    """
    exponent = float(exponent)
    if not math.isfinite(exponent) or exponent <= 0.0:
        raise ValueError(f"exponent must be finite and > 0, got {exponent}")
    pb = _prepare(anchors, ranges, prior, prior_sigma, min_subset)
    prior_l, use_prior, sigma, use_sigma, max_gdop = _kernel_inputs(pb, max_gdop)
    m = pb.P.shape[0]
    n_sets = m - min_subset + 1
    rows = _rows(n_sets)
    sets = np.empty((n_sets, m), dtype=np.int64)
    status = _k.improved(
        pb.P,
        pb.d,
        prior_l,
        use_prior,
        sigma,
        use_sigma,
        max_gdop,
        _combination_index(m, min_subset),
        *rows,
        sets,
    )
    _check_status(status, m, rows[2][-1], max_gdop)
    subsets = tuple(
        tuple(sorted(pb.order[sets[i, : min_subset + i]].tolist())) for i in range(n_sets)
    )
    return _finish(pb, rows, subsets, improved_solve_count(m, min_subset), exponent)
