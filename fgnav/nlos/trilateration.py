"""Trilateration and residual weighting (RWGH) of the host position from UWB ranges.

The host UAV measures ranges ``d_i`` [m] to ``n`` wingmen ("anchors") whose positions ``P_i`` [m]
are known from their own navigation solutions. Some ranges carry a positive NLOS bias. Residual
weighting (Chen 1999; thesis ch. 6) solves the host position from many subsets of the anchors,
scores each subset solution by how well it fits its own ranges, and combines the solutions with
weights that favour the well-fitting (LOS) ones. The output position gives the "corrected
distances" ``||X - P_i||`` that the thesis feeds to its cooperative filter (thesis sec. 6.4).

Two estimators share one subset solver (see "Implementation and cost" below):

* :func:`rwgh` -- classic RWGH (Chen 1999): every subset of size ``>= min_subset``, weights
  ``1 / R_k``;
* :func:`improved_rwgh` -- the thesis' minimum-residual greedy (sec. 6.3): the best subset of size
  ``min_subset``, grown one anchor at a time by the best extension, weights ``1 / R_i**p``.

Frames and units
----------------
Anchors, prior and results are positions in metres in one common Cartesian frame of the caller's
choice (local ENU ``n``, the graph's tangent frame, or ECEF ``e``: the computations run in a frame
centred at the anchors' centroid, so ECEF-sized coordinates lose no precision). Ranges are metres.
Residuals ``R`` are mean squared range residuals in m^2. Every result is equivariant under a rigid
motion of the frame (rotation + translation of anchors and prior) and invariant under a
permutation of the anchors, to rounding (see "Ordering and ties" below).

Subset solution and residual (thesis sec. 6.1-6.2, corrected as in docs/design.md D6 and D7)
------------------------------------------------------------------------------------
For a subset ``S_k`` the position ``X_k`` minimises ``sum_{i in S_k} (d_i - ||X - P_i||)^2``
(unweighted: every UWB link has the same noise sd).

* ``|S_k| >= 4``: linear start from the centred difference of squares (thesis sec. 6.1, written
  symmetrically in the anchors) ``2 (P_i - P_bar) . X = (|P_i|^2 - mean|P|^2) - (d_i^2 -
  mean d^2)``, then Gauss-Newton. If the subset's anchors are (nearly) coplanar the linear
  form is singular and Gauss-Newton starts from the seed instead (see "Seed and prior"); the
  all-anchor fix, which is the seed when there is no prior, then keeps its linear start (its
  anchors passed the coplanarity check). The greedy growth steps of :func:`improved_rwgh` start
  from the previous set's fix.
* ``|S_k| = 3``: three spheres meet in two points mirrored in the anchors' plane (the thesis'
  linear form leaves 2 equations in 3 unknowns). Both are computed in closed form and the one on
  the seed's side of the plane is kept. If the spheres do not meet, the subset is degenerate.

Gauss-Newton stops when the remaining error, estimated from the contraction of successive steps,
is below 1 nm + 1 % of the subset's RMS range residual (exact ranges converge to ~1e-9 m; a fix
is meaningful only to within its residual anyway). Subset solves stop after 5 iterations: LOS
subsets need 2-4, and a subset still moving then is an NLOS one whose Gauss-Newton converges only
linearly. It keeps its last iterate, whose residual is honest (the residual there, never below
the least-squares one), so its weight can only be smaller than if it had converged; in 300
biased epochs the greedy made the same choices as with 30 iterations in 99 % of them, with the
same RMSE. The all-anchor fix gets 50 iterations and :func:`trilaterate` 500 (a
least-squares fix with biased ranges can converge with a ratio of ~0.97).

The residual is a sum of squares (thesis sec. 6.2 sums signed differences, which can be
negative; docs/design.md D7), normalised by the subset size as in Chen (1999)::

    R_k = sum_{i in S_k} (d_i - ||X_k - P_i||)^2 / |S_k|        [m^2]

Why ``min_subset = 4`` by default (docs/design.md D6)
----------------------------------------------------
In 3D a 3-subset is fitted exactly: ``R_k ~ 0`` whether or not it holds an NLOS range, so the
"minimum residual triple" of thesis sec. 6.3 is arbitrary and its weight ``1/R^p`` is unbounded.
Chen's RWGH was posed in 2D, where 3-subsets are over-determined; the 3D analogue starts at 4.
With ``min_subset = 4`` every subset has a redundant range and its residual measures
consistency. ``min_subset = 3`` is supported for comparison; exact-fit residuals then tie at the
floor ``(1 um)^2`` and are ranked by the deterministic order below, and a triple whose plane
passes between the prior and the host takes the mirror root (give ``prior_sigma`` so that such
triples are refused). ``benchmarks/bench_rwgh.py`` measures 3, 4 and 5. A 4-subset has a
single redundant range, and in a few per cent of epochs (3 of 9 ranges biased by 40-60 m) an NLOS
4-subset still finds a point consistent with its four ranges -- often the mirror image of the
host in the plane of its three LOS anchors, or a point that absorbs two similar biases -- with a
residual below that of every LOS subset; the greedy then starts from it and fails by tens of
metres. ``min_subset = 5`` (two redundant ranges per subset) or the prior gate (below) remove
most of those failures; the default stays 4, the smallest size with meaningful residuals.

Weight exponent: the minimum of ``C(m, s)`` residuals is typically 10-100 times below the next
recorded one, so with ``R`` in m^2 any exponent >= 1 gives the first record nearly all the
weight, and the benchmark finds exponents 1-10 equivalent (unlike thesis Table 6.1, which
weighted signed residual sums).

Counts (``n_solves``), with ``m`` valid ranges and ``s = min_subset``
-----------------------------------------------------------------------
* classic: ``sum_{k=s}^{m} C(m, k)`` -- 466 for m = 9, s = 3; 382 for m = 9, s = 4;
* improved: ``C(m, s) + sum_{i=s+1}^{m} (m - i + 1) = C(m, s) + (m - s)(m - s + 1) / 2`` --
  84 + 21 = 105 for m = 9, s = 3; 126 + 15 = 141 for m = 9, s = 4.

Every attempted subset solve is counted, including subsets found degenerate or gated. The
all-anchor fix used as seed and fallback is the size-``m`` subset itself, so it adds nothing.

Degenerate subsets
------------------
A subset is degenerate (residual ``inf``, weight 0, still counted) when its fix does not exist or
is not trustworthy: collinear 3-subset, three spheres that do not meet, a diverged or non-finite
Gauss-Newton iterate, a geometric dilution of precision ``GDOP = sqrt(trace((H^T H)^-1))`` above
``max_gdop`` at the fix (``H`` = unit line-of-sight vectors; a poorly conditioned subset absorbs
an NLOS bias in its weak direction, and its mirror-type local minima lie close together, so
that noise can pick the wrong one), or --
when ``prior_sigma`` is given -- a mirror ambiguity the prior cannot resolve (the seed lies within
``3 sigma`` of the subset's anchor plane).

Seed and prior
--------------
``prior`` (e.g. the INS-predicted host position) never enters a cost function, so it cannot bias
a well-determined fix. It is used to

* choose between mirror solutions (3-subsets) and start near-coplanar subsets (the seed);
* with ``prior_sigma`` (m, scalar or per axis of the frame; it should cover the prior's error
  plus the metre-level spread of a subset fix): refuse ambiguous mirror choices (above), and
  *gate* fixes: a subset whose fix ``X_k`` has ``sum(((X_k - prior) / sigma)^2) > 21.1``
  (chi-square, 3 dof, 1 - 1e-4) gets no weight and is not chosen by the greedy
  (``subset_gated``). This removes the mirror-point NLOS subsets that otherwise dominate the
  RMSE (benchmark). It rejects, it does not pull: with exact ranges the result stays exact.

Without a prior the seed is the fix from all valid anchors (well defined: the valid anchors are
checked not to be coplanar); the anchors' centroid is not used because it lies in the plane that
separates the two mirror roots of many triples. The prior is not used as a regulariser, because
a regulariser would bias the result towards the prior.

Degenerate input (all raise ``ValueError`` naming the problem)
--------------------------------------------------------------
NaN ranges are missing links and are dropped (the anchor may then be NaN too). Raised on: wrong
shapes; ranges that are negative or infinite; non-finite anchors with a valid range; fewer than 4
valid ranges (3 anchors are always coplanar: mirror-ambiguous and without redundancy); fewer valid
ranges than ``min_subset``; ``min_subset < 3``; valid anchors that are coincident, collinear or
coplanar (singular values of the centred anchor matrix, relative tolerance ``1e-3``); a bad
``prior``, ``prior_sigma`` (also: given without a prior), ``max_gdop`` or ``exponent``; and a
geometry so weak that even the all-anchor fix has ``GDOP > max_gdop`` (then every subset is
degenerate).

``fallback = "least_squares_all"`` flags a result equal to the plain least-squares fix of all
valid anchors because no smaller subset got weight: only one subset exists (``m ==
min_subset``), all smaller ones were degenerate or gated, or every fix including the all-anchor
one was gated (the prior is inconsistent with the ranges). No NLOS rejection took place then. No
result is ever replaced by the prior.

Ordering and ties
-----------------
The valid anchors are processed in an order that depends only on frame-invariant data: distance
from the anchors' centroid, then range (then coordinates, for exact geometric ties). Ties in the
minimum-residual choice go to the first subset in that order. This makes the result permutation
invariant even with ``min_subset = 3``, where all exact-fit residuals tie; the primary key is
geometric, so the order does not secretly favour short (LOS-looking) ranges.

Implementation and cost
-----------------------
Input checks, the canonical order, the weights and the result are numpy; all subset solves of
an epoch run in one call of a numba kernel (:mod:`fgnav.nlos._rwgh_kernels`), one subset after
the other, with the arithmetic of the batched numpy solver it replaced (each size's subsets at
once). That solver is kept in ``tests/test_rwgh.py`` as the kernels' reference: same subsets,
flags and fallbacks, positions to rounding (< 1e-9 m). At n = 9 (``benchmarks/bench_rwgh.py``,
one core of the 2-core development machine) an epoch takes ~175 us with improved RWGH and
~375 us with classic (medians; the kernel itself ~70 / ~200 us, the rest is numpy around it),
against 2.0 / 3.5 ms with the batched numpy solver, whose ~35 batched Gauss-Newton iterations
per epoch cost mostly numpy call overhead. The first call compiles the kernels (~10 s; numba
caches them on disk).

References
----------
Chen, P.-C. (1999). A non-line-of-sight error mitigation algorithm in location estimation.
*IEEE WCNC 1999*, pp. 316-320. Thesis: sections 6.1-6.4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations
from typing import NamedTuple

import numpy as np

from fgnav.nlos import _rwgh_kernels as _k
from fgnav.nlos._rwgh_kernels import _GEOM_REL_TOL

__all__ = [
    "DEFAULT_MAX_GDOP",
    "RwghResult",
    "classic_solve_count",
    "gdop",
    "improved_rwgh",
    "improved_solve_count",
    "rwgh",
    "trilaterate",
]

DEFAULT_MAX_GDOP = 10.0
"""Largest accepted subset GDOP [-]. A subset beyond it turns 0.15 m of UWB noise into > 1.5 m of
position error, and its mirror-type local minima lie within tens of metres of each other (GDOP ~
range / distance of the host from the anchors' best-fit plane). Measured with 9 wingmen at
30-200 m, 3 ranges biased: 5, 10 and 30 give similar medians (0.33-0.36 m,
``benchmarks/bench_rwgh.py``), but with elevations uniform in +-35 deg 5 discards good subsets
(``min_subset = 5``: RMSE 6.0 m against 3.7 m with 10); 10 is the smallest value without that
loss."""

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


# --------------------------------------------------------------------------------------------
# Input checks and the local frame
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Problem:
    """Validated problem in the local frame (origin at the valid anchors' centroid)."""

    anchors: np.ndarray  # (n, 3) m, input frame, as given
    valid: np.ndarray  # (n,) bool
    order: np.ndarray  # (m,) input index of each valid anchor, canonical order
    origin: np.ndarray  # (3,) m, centroid of the valid anchors, input frame
    P: np.ndarray  # (m, 3) m, valid anchors in canonical order, local frame
    d: np.ndarray  # (m,) m, their ranges
    prior: np.ndarray | None  # (3,) m, local frame
    sigma: np.ndarray | None  # (3,) m, per axis


def _as_anchors_ranges(anchors, ranges):
    anchors = np.asarray(anchors, dtype=float)
    ranges = np.asarray(ranges, dtype=float)
    if anchors.ndim != 2 or anchors.shape[1] != 3:
        raise ValueError(f"anchors must have shape (n, 3) [m], got {anchors.shape}")
    if ranges.shape != (anchors.shape[0],):
        raise ValueError(
            f"ranges must have shape (n,) = ({anchors.shape[0]},) to match anchors, "
            f"got {ranges.shape}"
        )
    if np.any(np.isinf(ranges)):
        raise ValueError(
            f"ranges must be finite or NaN (missing); infinite at indices "
            f"{np.flatnonzero(np.isinf(ranges)).tolist()}"
        )
    valid = ~np.isnan(ranges)
    if np.any(ranges[valid] < 0.0):
        raise ValueError(
            f"ranges must be >= 0 m; negative at indices "
            f"{np.flatnonzero(valid & (ranges < 0.0)).tolist()}"
        )
    bad = valid & ~np.all(np.isfinite(anchors), axis=1)
    if np.any(bad):
        raise ValueError(
            f"anchors must be finite where the range is valid; non-finite at indices "
            f"{np.flatnonzero(bad).tolist()}"
        )
    return anchors, ranges, valid


def _as_prior(prior, prior_sigma):
    if prior is None:
        if prior_sigma is not None:
            raise ValueError("prior_sigma was given without a prior")
        return None, None
    prior = np.asarray(prior, dtype=float)
    if prior.shape != (3,) or not np.all(np.isfinite(prior)):
        raise ValueError(f"prior must be a finite (3,) position [m], got {prior!r}")
    if prior_sigma is None:
        return prior, None
    sigma = np.broadcast_to(np.asarray(prior_sigma, dtype=float), (3,)).copy()
    if not np.all(np.isfinite(sigma)) or np.any(sigma <= 0.0):
        raise ValueError(f"prior_sigma must be finite and > 0 m (scalar or (3,)), got {sigma}")
    return prior, sigma


def _geometry_problem(P_c):
    """Classify centred anchors ``P_c`` (m, 3) [m]: ``(kind, message)``, kind None if full rank.

    kind is ``"coincident"``, ``"collinear"`` or ``"coplanar"`` (relative singular-value test).
    """
    sv = np.linalg.svd(P_c, compute_uv=False)
    sv = np.concatenate([sv, np.zeros(3 - sv.size)])
    if sv[0] == 0.0:
        return "coincident", "all valid anchors coincide"
    if sv[1] <= _GEOM_REL_TOL * sv[0]:
        return "collinear", (
            f"valid anchors are collinear (singular values {sv[0]:.3g}, {sv[1]:.3g} m): the host "
            "position is undetermined around their line"
        )
    if sv[2] <= _GEOM_REL_TOL * sv[0]:
        return "coplanar", (
            f"valid anchors are coplanar (out-of-plane singular value {sv[2]:.3g} m <= "
            f"{_GEOM_REL_TOL:g} x {sv[0]:.3g} m): the host is mirror-ambiguous and the linear "
            "trilateration is singular; give the formation vertical spread"
        )
    return None, ""


def _prepare(anchors, ranges, prior, prior_sigma, min_subset, *, need_full_rank=True):
    anchors, ranges, valid = _as_anchors_ranges(anchors, ranges)
    prior, sigma = _as_prior(prior, prior_sigma)
    m = int(valid.sum())
    if need_full_rank:
        if isinstance(min_subset, bool) or not isinstance(min_subset, (int, np.integer)):
            raise ValueError(f"min_subset must be an int >= 3, got {min_subset!r}")
        if min_subset < 3:
            raise ValueError(f"min_subset must be >= 3 (a 3D fix needs 3 ranges), got {min_subset}")
        if m < 4:
            raise ValueError(
                f"need at least 4 valid ranges (NaN ranges are dropped), got {m}: 3 anchors are "
                "always coplanar, so the fix is mirror-ambiguous and has no redundancy to detect "
                "NLOS ranges"
            )
        if m < min_subset:
            raise ValueError(f"only {m} valid ranges, fewer than min_subset = {min_subset}")
    elif m < 3:
        raise ValueError(f"need at least 3 valid ranges (NaN ranges are dropped), got {m}")
    A = anchors[valid]
    origin = A.mean(axis=0)
    P_c = A - origin
    if need_full_rank:
        kind, message = _geometry_problem(P_c)
        if kind is not None:
            raise ValueError(message)
    # Canonical order from frame-invariant data only: distance from the centroid, then range,
    # then coordinates (lexsort: last key is primary).
    dist = np.linalg.norm(P_c, axis=1)
    d_valid = ranges[valid]
    local = np.lexsort((P_c[:, 2], P_c[:, 1], P_c[:, 0], d_valid, dist))
    order = np.flatnonzero(valid)[local]
    return _Problem(
        anchors=anchors,
        valid=valid,
        order=order,
        origin=origin,
        P=P_c[local],
        d=d_valid[local],
        prior=None if prior is None else prior - origin,
        sigma=sigma,
    )


# --------------------------------------------------------------------------------------------
# Subset tables and the result
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# Public estimators
# --------------------------------------------------------------------------------------------
def rwgh(anchors, ranges, prior=None, prior_sigma=None, *, min_subset=4, max_gdop=DEFAULT_MAX_GDOP):
    """Classic residual weighting (Chen 1999; thesis sec. 6.2, corrected: docs/design.md D6).

    Solves every subset of ``>= min_subset`` valid anchors and returns the weighted mean of the
    fixes, ``X = sum_k X_k / R_k / sum_k 1 / R_k`` with ``R_k`` the mean squared range residual
    (weights computed in the log domain). See the module docstring for the subset solver, the
    choice ``min_subset = 4``, degenerate subsets, the prior gate and degenerate input.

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
        On degenerate input (module docstring, "Degenerate input").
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
        On degenerate input (module docstring, "Degenerate input"), or a non-positive exponent.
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


# --------------------------------------------------------------------------------------------
# Lower-level helpers
# --------------------------------------------------------------------------------------------
def trilaterate(anchors, ranges, x0=None, prior=None, prior_sigma=None):
    """Least-squares position fix from ranges to anchors, without residual weighting.

    Minimises ``sum_i (d_i - ||X - P_i||)^2`` over the valid (non-NaN) ranges: linear
    difference-of-squares start then Gauss-Newton for >= 4 non-coplanar anchors; the closed-form
    3-sphere intersection for 3 anchors; Gauss-Newton from the seed for coplanar anchors.

    Parameters
    ----------
    anchors : (n, 3) array_like, m
        Anchor positions.
    ranges : (n,) array_like, m
        Ranges; NaN entries are dropped.
    x0 : (3,) array_like, m, optional
        Start for Gauss-Newton (instead of the linear start) and the seed that picks between
        mirror solutions; defaults to ``prior``.
    prior : (3,) array_like, m, optional
        Seed for 3 or coplanar anchors when ``x0`` is not given.
    prior_sigma : float or (3,) array_like, m, optional
        If given, a seed within 3 sigma of the anchors' plane (3 or coplanar anchors) is refused.

    Returns
    -------
    position : (3,) ndarray, m
        The fix.
    residual : float, m^2
        Mean squared range residual ``sum_i (d_i - ||X - P_i||)^2 / n_valid``.

    Raises
    ------
    ValueError
        Bad shapes or values (as in :func:`rwgh`); fewer than 3 valid ranges; 3 or coplanar
        anchors without a seed; collinear anchors; an ambiguous seed; 3 spheres that do not meet.
    """
    pb = _prepare(anchors, ranges, prior, prior_sigma, 3, need_full_rank=False)
    seed = None
    if x0 is not None:
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (3,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be a finite (3,) position [m], got {x0!r}")
        seed = x0 - pb.origin
    elif pb.prior is not None:
        seed = pb.prior
    kind, message = _geometry_problem(pb.P)
    if kind in ("coincident", "collinear"):
        raise ValueError(message)
    if kind == "coplanar" and seed is None:
        raise ValueError(message + " (give x0 or prior to pick one of the two mirror solutions)")
    use_seed = seed is not None
    seed = seed if use_seed else np.zeros(3)
    use_sigma = pb.sigma is not None
    sigma = pb.sigma if use_sigma else np.ones(3)
    X = np.empty(3)
    status, residual = _k.trilaterate_fix(
        pb.P, pb.d, seed, x0 is not None, seed, use_seed, sigma, use_sigma, X
    )
    if status == _k.THREE_SPHERES_FAILED:
        raise ValueError(
            "the three spheres do not meet, or the seed is too close to the anchors' plane "
            "to pick one of the two mirror solutions"
        )
    if status == _k.SEED_AMBIGUOUS:
        raise ValueError("the seed is too close to the anchors' plane to pick a side")
    if status == _k.NOT_CONVERGED:
        raise ValueError("Gauss-Newton did not converge (inconsistent ranges or a bad x0)")
    assert status == _k.OK, status
    return X + pb.origin, float(residual)


def gdop(anchors, position):
    """Geometric dilution of precision of range measurements at ``position``.

    ``GDOP = sqrt(trace((H^T H)^-1))`` with ``H`` the (n, 3) unit vectors from the anchors to
    ``position``: the position error sd [m] per metre of range noise sd.

    Parameters
    ----------
    anchors : (n, 3) array_like, m
        Anchor positions (rows with NaN are ignored).
    position : (3,) array_like, m
        Where to evaluate the geometry.

    Returns
    -------
    float
        GDOP [-]; ``inf`` if the lines of sight do not span 3D.
    """
    anchors = np.asarray(anchors, dtype=float)
    position = np.asarray(position, dtype=float)
    if anchors.ndim != 2 or anchors.shape[1] != 3 or position.shape != (3,):
        raise ValueError(
            f"need anchors (n, 3) and position (3,), got {anchors.shape} and {position.shape}"
        )
    A = anchors[np.all(np.isfinite(anchors), axis=1)]
    return float(_k.gdop_at(np.ascontiguousarray(A), np.ascontiguousarray(position)))
