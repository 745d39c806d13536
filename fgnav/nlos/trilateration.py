"""Trilateration and residual weighting (RWGH) of the host position from UWB ranges.

The host UAV measures ranges ``d_i`` [m] to ``n`` wingmen ("anchors") whose positions ``P_i`` [m]
are known from their own navigation solutions. Some ranges carry a positive NLOS bias. Residual
weighting (Chen 1999; thesis ch. 6) solves the host position from many subsets of the anchors,
scores each subset solution by how well it fits its own ranges, and combines the solutions with
weights that favour the well-fitting (LOS) ones. The output position gives the "corrected
distances" ``||X - P_i||`` that the thesis feeds to its cooperative filter (thesis sec. 6.4).

Two estimators share one batched subset solver:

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

Subset solution and residual (thesis sec. 6.1-6.2, corrected per DESIGN.md items 6-7)
------------------------------------------------------------------------------------
For a subset ``S_k`` the position ``X_k`` minimises ``sum_{i in S_k} (d_i - ||X - P_i||)^2``
(unweighted: every UWB link has the same noise sd).

* ``|S_k| >= 4``: linear start from the centred difference of squares (thesis sec. 6.1, written
  symmetrically in the anchors) ``2 (P_i - P_bar) . X = (|P_i|^2 - mean|P|^2) - (d_i^2 -
  mean d^2)``, then batched Gauss-Newton (all subsets of one size at once). If the subset's
  anchors are (nearly) coplanar the linear form is singular and Gauss-Newton starts from the
  seed instead (see "Seed and prior"). The greedy growth steps of :func:`improved_rwgh` start
  from the previous set's fix.
* ``|S_k| = 3``: three spheres meet in two points mirrored in the anchors' plane (the thesis'
  linear form leaves 2 equations in 3 unknowns). Both are computed in closed form and the one on
  the seed's side of the plane is kept. If the spheres do not meet, the subset is degenerate.

Gauss-Newton stops when the remaining error, estimated from the contraction of successive steps,
is below 1 nm + 1 % of the subset's RMS range residual (exact ranges converge to ~1e-9 m; a fix
is meaningful only to within its residual anyway). Batched solves stop after 5 iterations: LOS
subsets need 2-4, and a subset still moving then is an NLOS one whose Gauss-Newton converges only
linearly. It keeps its last iterate, whose residual is honest (the residual there, never below
the least-squares one), so its weight can only be smaller than if it had converged; in 300
biased epochs the greedy made the same choices as with 30 iterations in 99 % of them, with the
same RMSE. The all-anchor fix gets 50 iterations and :func:`trilaterate` 500 (a
least-squares fix with biased ranges can converge with a ratio of ~0.97).

The residual is a sum of squares (thesis sec. 6.2 sums signed differences, which can be
negative; DESIGN.md item 7), normalised by the subset size as in Chen (1999)::

    R_k = sum_{i in S_k} (d_i - ||X_k - P_i||)^2 / |S_k|        [m^2]

Why ``min_subset = 4`` by default (DESIGN.md item 6)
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

References
----------
Chen, P.-C. (1999). A non-line-of-sight error mitigation algorithm in location estimation.
*IEEE WCNC 1999*, pp. 316-320. Thesis: ``seed/000_b5d353c0c52e93ef.txt``, sections 6.1-6.4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations
from typing import NamedTuple

import numpy as np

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

_RESIDUAL_FLOOR_M2 = 1e-12
# (1 um)^2: exact-fit residuals (3-subsets, exact ranges) are rounding noise far below any UWB
# noise; flooring them makes them tie instead of being ranked, and keeps log(R) finite.
_GEOM_REL_TOL = 1e-3
# Singular-value ratio of centred anchor coordinates below which anchors count as collinear /
# coplanar (e.g. 0.2 m out of plane across a 200 m formation), and the sine of the smallest
# angle below which a triple counts as collinear.
_LINEAR_INIT_REL_TOL = 1e-6
# det(S) / (trace(S)/3)^3 of a subset's anchor scatter S below which the linear initialisation is
# singular (out-of-plane spread below ~5e-4 of the in-plane spread): seed Gauss-Newton instead.
_GN_MAX_ITER = 5
_GN_MAX_ITER_SINGLE = 50
_GN_MAX_ITER_TRILATERATE = 500
_GN_STEP_TOL_M = 1e-9
_GN_STEP_TOL_REL = 1e-2
# Gauss-Newton stops when its remaining error, estimated as step * c / (1 - c) from the
# contraction c of successive steps, is below 1 nm (+) 1e-2 of the subset's RMS range residual:
# c ~ residual / range, ~1e-3 for LOS subsets (exact ranges reach ~1e-9 m, 0.15 m noise
# ~1e-6 m), ~0.1-0.5 for NLOS subsets (linear; cm-level on a fix whose residual is metres). The
# iteration limits are discussed in the module docstring.
_GN_DIVERGED_FACTOR = 10.0
_GN_DAMPING_REL = 1e-12
# Relative diagonal loading of H^T H: keeps the batched solve from raising on an exactly singular
# subset (flagged later by its GDOP) and does not move a converged fix (the gradient is zero).
_AMBIGUITY_SIGMAS = 3.0
# A seed closer than 3 sigma to a subset's anchor plane cannot say which mirror root is right.
_PRIOR_GATE_CHI2 = 21.107513
# Chi-square quantile, 3 dof, 1 - 1e-4 (scipy.stats.chi2.ppf(0.9999, 3)): a subset fix whose
# normalised distance from the prior exceeds it is a mirror-type solution, not noise.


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
# Batched subset solver
# --------------------------------------------------------------------------------------------
@lru_cache(maxsize=256)
def _combination_index(m: int, k: int) -> np.ndarray:
    """All ``C(m, k)`` k-subsets of ``range(m)`` in lexicographic order, (C(m,k), k) int."""
    idx = np.array(list(combinations(range(m), k)), dtype=np.intp).reshape(-1, k)
    idx.setflags(write=False)
    return idx


def _normal_matrix(U):
    """``H^T H`` of unit line-of-sight rows ``U`` (B, k, 3) -> (B, 3, 3)."""
    return np.matmul(np.swapaxes(U, 1, 2), U)


def _sym3_adjugate(N):
    """Adjugate entries (c00, c01, c02, c11, c12, c22) and determinant of symmetric (B, 3, 3).

    Closed form, giving the determinant and the trace of the inverse at once (GDOP, linear start);
    only used on matrices whose conditioning is then checked.
    """
    a00, a01, a02 = N[:, 0, 0], N[:, 0, 1], N[:, 0, 2]
    a11, a12, a22 = N[:, 1, 1], N[:, 1, 2], N[:, 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    return (c00, c01, c02, c11, c12, c22), det


def _sym3_solve(N, b):
    """Solve symmetric ``N x = b`` for stacks N (B, 3, 3), b (B, 3); returns x (B, 3), det (B,)."""
    (c00, c01, c02, c11, c12, c22), det = _sym3_adjugate(N)
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    x = np.empty(b.shape)
    x[:, 0] = c00 * b0 + c01 * b1 + c02 * b2
    x[:, 1] = c01 * b0 + c11 * b1 + c12 * b2
    x[:, 2] = c02 * b0 + c12 * b1 + c22 * b2
    with np.errstate(divide="ignore", invalid="ignore"):
        return x / det[:, None], det


def _gdop_of_normal(N):
    """``sqrt(trace(N^-1))`` of symmetric 3x3 stacks (B, 3, 3) via the adjugate; inf if singular."""
    (c00, _, _, c11, _, c22), det = _sym3_adjugate(N)
    tr_adj = c00 + c11 + c22
    with np.errstate(divide="ignore", invalid="ignore"):
        g2 = tr_adj / det
    # det <= tiny means rank-deficient H (all lines of sight in one plane): GDOP is infinite.
    ok = np.isfinite(g2) & (det > 1e-15 * np.maximum(tr_adj, 1e-300) ** 1.5) & (g2 > 0.0)
    return np.where(ok, np.sqrt(np.where(ok, g2, 1.0)), np.inf)


def _los(X, Ps):
    """Ranges (B, k) [m] and unit vectors (B, k, 3) from anchors Ps (B, k, 3) to fixes X (B, 3)."""
    diff = X[:, None, :] - Ps
    rho = np.sqrt(np.einsum("bki,bki->bk", diff, diff))
    # A fix on an anchor (zero range) has no direction; a zero row only drops that range's
    # Jacobian, instead of a NaN that would poison the whole batch.
    U = diff / np.maximum(rho, 1e-12)[..., None]
    return rho, U


def _linear_init(Ps, ds):
    """Difference-of-squares linear fix of (B, k >= 4) subsets; returns X (B, 3), ok (B,)."""
    P_bar = Ps.mean(axis=1)
    Pc = Ps - P_bar[:, None, :]
    sq = np.einsum("bki,bki->bk", Ps, Ps)
    d2 = ds * ds
    # Centred (symmetric in the anchors) form of thesis sec. 6.1:
    # 2 (P_i - P_bar) . X = (|P_i|^2 - mean |P|^2) - (d_i^2 - mean d^2)
    rhs_k = (sq - sq.mean(axis=1, keepdims=True)) - (d2 - d2.mean(axis=1, keepdims=True))
    S = np.matmul(np.swapaxes(Pc, 1, 2), Pc)
    rhs = 0.5 * np.einsum("bki,bk->bi", Pc, rhs_k)
    X, det = _sym3_solve(S, rhs)
    scale = (np.trace(S, axis1=1, axis2=2) / 3.0) ** 3
    ok = det > _LINEAR_INIT_REL_TOL * scale
    # Exactly singular scatter (coplanar subset): a zero start instead of inf/NaN; those rows are
    # replaced by the seeded start (or flagged by their GDOP after Gauss-Newton).
    X[~(det > 1e-14 * scale)] = 0.0
    return X, ok


def _gauss_newton(Ps, ds, X, max_iter=None):
    """Batched Gauss-Newton on ``sum_i (d_i - ||X - P_i||)^2``.

    Each subset stops when its remaining error, estimated from the contraction of successive
    steps as ``step * c / (1 - c)`` with ``c = step_k / step_{k-1}``, is below
    ``_GN_STEP_TOL_M + _GN_STEP_TOL_REL * RMS residual`` (or its step is below
    ``_GN_STEP_TOL_M``). Residual and normal matrix are evaluated at the returned fix.

    Parameters
    ----------
    Ps : (B, k, 3) ndarray, m
        Anchors of each subset.
    ds : (B, k) ndarray, m
        Their ranges.
    X : (B, 3) ndarray, m
        Starting fixes.
    max_iter : int, optional
        Iteration limit, default ``_GN_MAX_ITER``.

    Returns
    -------
    X : (B, 3) ndarray, m
        Fixes after at most ``max_iter`` steps.
    rss : (B,) ndarray, m^2
        Sum of squared range residuals at X.
    N : (B, 3, 3) ndarray
        ``H^T H`` at X (unit line-of-sight rows).
    converged : (B,) ndarray of bool
        Whether the tolerance was met.
    diverged : (B,) ndarray of bool
        Whether the iterate left the region of the spheres (a fix an order of magnitude beyond
        every sphere: typical of an NLOS subset started far off by the linear form) or became
        non-finite; such a fix is meaningless.
    """
    max_iter = _GN_MAX_ITER if max_iter is None else max_iter
    B, k = ds.shape
    X_out = np.array(X, dtype=float)
    rss_out = np.full(B, np.inf)
    N_out = np.zeros((B, 3, 3))
    converged = np.zeros(B, dtype=bool)
    diverged = np.zeros(B, dtype=bool)
    # Diverged: RMS range residual beyond 10 x (largest range + largest anchor distance from the
    # local origin), i.e. an iterate an order of magnitude beyond every sphere. Written on the
    # sum of squares so that one comparison also catches NaN.
    reach = ds.max() + math.sqrt(np.einsum("bki,bki->bk", Ps, Ps).max())
    lim = k * (_GN_DIVERGED_FACTOR * reach) ** 2
    load = _GN_DAMPING_REL * k * np.eye(3)
    tol_abs2 = _GN_STEP_TOL_M**2
    tol_rel2 = _GN_STEP_TOL_REL**2 / k
    active = np.arange(B)
    Pa, da, Xa = Ps, ds, X_out  # Xa is only ever rebound, never modified in place
    step2 = prev2 = None
    for it in range(max_iter + 1):
        # Evaluate at the current iterate; a subset leaves with the values of its last iterate.
        rho, U = _los(Xa, Pa)
        e = da - rho
        ee = np.einsum("bk,bk->b", e, e)
        N = _normal_matrix(U)
        lost = ~(ee <= lim)
        if it == 0:
            leave = done = lost & False
        else:
            # Remaining error ~ step * c / (1 - c), c = step_k / step_{k-1} (c = 1/2 after the
            # first step); tolerance^2 = (1 nm)^2 + (1e-2 RMS residual)^2. Active subsets have
            # step_{k-1} > 1 nm, so the ratio is finite.
            tol2 = tol_abs2 + tol_rel2 * ee
            if prev2 is None:
                done = step2 <= tol2
            else:
                c2 = step2 / prev2
                r = 1.0 - np.sqrt(c2)
                done = (step2 <= tol_abs2) | ((r > 0.0) & (step2 * c2 <= tol2 * (r * r)))
            done &= ~lost
            leave = done | lost
        if it == max_iter:
            leave = lost | True
        if leave.any():
            ids = active[leave]
            X_out[ids] = Xa[leave]
            rss_out[ids] = ee[leave]
            N_out[ids] = N[leave]
            converged[ids] = done[leave]
            diverged[ids] = lost[leave]
            keep = ~leave
            if not keep.any():
                break
            active = active[keep]
            Pa, da, Xa = Pa[keep], da[keep], Xa[keep]
            U, e, N = U[keep], e[keep], N[keep]
            if step2 is not None:
                step2 = step2[keep]
        g = np.einsum("bki,bk->bi", U, e)
        dX = np.linalg.solve(N + load, g[..., None])[..., 0]
        Xa = Xa + dX
        prev2 = step2
        step2 = np.einsum("bi,bi->b", dX, dX)
    return X_out, rss_out, N_out, converged, diverged


def _plane_side_ok(normals, offsets_m, sigma):
    """Whether a seed at signed distance ``offsets_m`` (B,) from planes with unit ``normals``
    (B, 3) is > 3 sigma from the plane, so it resolves the mirror ambiguity; sigma (3,) or None."""
    if sigma is None:
        return np.ones(offsets_m.shape, dtype=bool)
    sigma_n = np.sqrt(np.einsum("bi,bi->b", normals * sigma, normals * sigma))
    return np.abs(offsets_m) >= _AMBIGUITY_SIGMAS * sigma_n


def _solve_three(Ps, ds, seed, sigma):
    """Closed-form 3-sphere intersection nearest ``seed`` (3,); returns X (B, 3), ok (B,)."""
    P1 = Ps[:, 0]
    e1 = Ps[:, 1] - P1
    e2 = Ps[:, 2] - P1
    g11 = np.einsum("bi,bi->b", e1, e1)
    g22 = np.einsum("bi,bi->b", e2, e2)
    g12 = np.einsum("bi,bi->b", e1, e2)
    nrm = np.cross(e1, e2)
    nn = np.sqrt(np.einsum("bi,bi->b", nrm, nrm))
    ok = nn > _GEOM_REL_TOL * np.sqrt(g11 * g22)  # sine of the angle at P1
    nn_safe = np.where(ok, nn, 1.0)
    normal = nrm / nn_safe[:, None]
    d1, d2, d3 = ds[:, 0], ds[:, 1], ds[:, 2]
    # In-plane foot q = a e1 + b e2 of the two roots: q . e1 = c1, q . e2 = c2 (differences of
    # the sphere equations), Gram determinant = |e1 x e2|^2.
    c1 = 0.5 * (g11 + d1 * d1 - d2 * d2)
    c2 = 0.5 * (g22 + d1 * d1 - d3 * d3)
    gram = nn_safe * nn_safe
    a = (g22 * c1 - g12 * c2) / gram
    b = (g11 * c2 - g12 * c1) / gram
    q = a[:, None] * e1 + b[:, None] * e2
    h2 = d1 * d1 - np.einsum("bi,bi->b", q, q)
    ok &= h2 >= 0.0  # h2 < 0: the spheres have no common point
    h = np.sqrt(np.maximum(h2, 0.0))
    foot = P1 + q
    offset = np.einsum("bi,bi->b", normal, seed - foot)
    side = np.where(offset >= 0.0, 1.0, -1.0)
    X = foot + (side * h)[:, None] * normal
    ok &= _plane_side_ok(normal, offset, sigma)
    return X, ok


def _seeded_start(Ps, seed, sigma):
    """Gauss-Newton start for near-coplanar subsets: the seed, with the ambiguity test."""
    Pc = Ps - Ps.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.matmul(np.swapaxes(Pc, 1, 2), Pc))
    normal = vecs[:, :, 0]  # eigenvector of the smallest eigenvalue: the plane normal
    offset = np.einsum("bi,bi->b", normal, seed - Ps.mean(axis=1))
    X = np.broadcast_to(seed, (Ps.shape[0], 3)).copy()
    return X, _plane_side_ok(normal, offset, sigma)


class _Fixes(NamedTuple):
    """Subset fixes in the local frame, one row per subset."""

    X: np.ndarray  # (B, 3) m
    R: np.ndarray  # (B,) m^2, inf if degenerate
    gdop: np.ndarray  # (B,)
    converged: np.ndarray  # (B,) bool
    gated: np.ndarray  # (B,) bool, fix inconsistent with the prior

    def row(self, i):
        return _Fixes(*(a[i : i + 1] for a in self))

    @staticmethod
    def concat(parts):
        return _Fixes(*(np.concatenate(arrays) for arrays in zip(*parts, strict=True)))

    def merit(self):
        """Residual used for ranking and weighting: inf if degenerate or gated, floored."""
        return np.where(self.gated, np.inf, np.maximum(self.R, _RESIDUAL_FLOOR_M2))


@dataclass(frozen=True)
class _Context:
    """What every subset solve of one problem shares (local frame)."""

    P: np.ndarray  # (m, 3) m
    d: np.ndarray  # (m,) m
    prior: np.ndarray | None  # (3,) m
    sigma: np.ndarray | None  # (3,) m
    max_gdop: float
    seed: object  # (3,) m array or a callable returning it (mirror choices)

    def seed_value(self):
        return self.seed() if callable(self.seed) else self.seed


def _solve_subsets(ctx, idx, x_start=None):
    """Solve the subsets ``idx`` (B, k) of ``ctx``'s anchors; returns :class:`_Fixes`.

    Degenerate subsets (module docstring) get ``R = inf``; fixes farther from the prior than the
    gate (when ``prior_sigma`` is given) are flagged ``gated``. ``x_start`` (3,) [m], if given
    and finite, starts Gauss-Newton for every subset (k >= 4) instead of the linear form.
    """
    Ps = ctx.P[idx]
    ds = ctx.d[idx]
    B, k = idx.shape
    if k == 3:
        X, ok = _solve_three(Ps, ds, ctx.seed_value(), ctx.sigma)
        conv = np.ones(B, dtype=bool)  # closed form
        rho, U = _los(X, Ps)
        rss = np.einsum("bk,bk->b", ds - rho, ds - rho)
        N = _normal_matrix(U)
    else:
        ok = np.ones(B, dtype=bool)
        if x_start is not None and np.all(np.isfinite(x_start)):
            X = np.broadcast_to(x_start, (B, 3))
        else:
            X, lin_ok = _linear_init(Ps, ds)
            if ctx.seed is not None and not np.all(lin_ok):
                bad = ~lin_ok
                X[bad], ok[bad] = _seeded_start(Ps[bad], ctx.seed_value(), ctx.sigma)
            # Without a seed (only the all-anchor fix, whose anchors passed the coplanarity
            # check) the linear start is kept; it is well-conditioned enough for Gauss-Newton.
        X, rss, N, conv, lost = _gauss_newton(
            Ps, ds, X, _GN_MAX_ITER_SINGLE if B == 1 else _GN_MAX_ITER
        )
        ok &= ~lost
    R = rss / k
    g = _gdop_of_normal(N)
    ok &= np.isfinite(R) & (g <= ctx.max_gdop)  # a non-finite fix has a non-finite residual
    if ctx.prior is not None and ctx.sigma is not None:
        z = (X - ctx.prior) / ctx.sigma
        gated = np.einsum("bi,bi->b", z, z) > _PRIOR_GATE_CHI2
    else:
        gated = np.zeros(B, dtype=bool)
    return _Fixes(X, np.where(ok, R, np.inf), g, conv, gated)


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


# --------------------------------------------------------------------------------------------
# Public estimators
# --------------------------------------------------------------------------------------------
def _full_fix(ctx, x_start=None):
    """Fix of all valid anchors (the size-m subset), used as seed and fallback."""
    m = ctx.P.shape[0]
    full = _solve_subsets(ctx, np.arange(m)[None, :], x_start)
    if not np.isfinite(full.R[0]):
        raise ValueError(
            f"geometry too weak: the fix from all {m} valid anchors has GDOP {full.gdop[0]:.3g} "
            f"(max_gdop = {ctx.max_gdop:g}) or diverged, so every subset is degenerate"
        )
    return full


class _LazySeed:
    """Seed for mirror choices: the prior, else the all-anchor fix, solved only when first asked
    for (improved RWGH with ``min_subset >= 4`` rarely needs it)."""

    def __init__(self):
        self.ctx, self.full = None, None

    def __call__(self):
        if self.ctx.prior is not None:
            return self.ctx.prior
        if self.full is None:
            self.full = _full_fix(self.ctx)
        return self.full.X[0]


def _context(pb, max_gdop, seed):
    max_gdop = float(max_gdop)
    if not max_gdop > 0.0:  # (n unit lines of sight give GDOP >= 3 / sqrt(n))
        raise ValueError(f"max_gdop must be > 0, got {max_gdop}")
    return _Context(P=pb.P, d=pb.d, prior=pb.prior, sigma=pb.sigma, max_gdop=max_gdop, seed=seed)


def _finish(pb, fixes, subsets_local, n_solves, exponent):
    merit = fixes.merit()
    weights = _log_weights(merit, exponent)
    if weights is None or not np.any(weights[:-1] > 0.0):
        # Only the all-anchor fix (last row; it passed the geometry check) is left, or not even
        # that one (every fix gated by the prior): report the plain least-squares fix, flagged.
        weights = np.zeros(merit.shape)
        weights[-1] = 1.0
        fallback = "least_squares_all"
    else:
        fallback = None
    position = weights @ np.where(weights[:, None] > 0.0, fixes.X, 0.0) + pb.origin
    # (degenerate rows may hold NaN fixes; 0 * NaN would poison the mean)
    corrected = np.full(pb.anchors.shape[0], np.nan)
    corrected[pb.valid] = np.linalg.norm(pb.anchors[pb.valid] - position, axis=1)
    subsets = tuple(tuple(sorted(int(pb.order[j]) for j in s)) for s in subsets_local)
    arrays = [
        position,
        corrected,
        fixes.X + pb.origin,
        fixes.R,
        fixes.gdop,
        fixes.converged,
        fixes.gated,
        weights,
        pb.valid.copy(),
    ]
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


def rwgh(anchors, ranges, prior=None, prior_sigma=None, *, min_subset=4, max_gdop=DEFAULT_MAX_GDOP):
    """Classic residual weighting (Chen 1999; thesis sec. 6.2, corrected per DESIGN.md 6-7).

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
    m = pb.P.shape[0]
    ctx = _context(pb, max_gdop, pb.prior)
    full = _full_fix(ctx)
    if pb.prior is None:
        ctx = _context(pb, max_gdop, full.X[0])
    parts, subsets = [], []
    for k in range(min_subset, m):
        idx = _combination_index(m, k)
        parts.append(_solve_subsets(ctx, idx))
        subsets.extend(map(tuple, idx.tolist()))
    parts.append(full)
    subsets.append(tuple(range(m)))
    n_solves = classic_solve_count(m, min_subset)
    assert n_solves == len(subsets)
    return _finish(pb, _Fixes.concat(parts), subsets, n_solves, 1.0)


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
    """Improved RWGH by the minimum-residual criterion (thesis sec. 6.3, per DESIGN.md 6-7).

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
    m = pb.P.shape[0]
    seed = _LazySeed()
    ctx = seed.ctx = _context(pb, max_gdop, seed)
    records, rec_sets = [], []
    n_solves = 0
    current = None
    for size in range(min_subset, m + 1):
        if size == m:
            # The only size-m candidate: all valid anchors (reused if already solved as seed).
            cand = np.arange(m)[None, :]
            if seed.full is not None:
                fixes = seed.full
            else:
                fixes = _full_fix(ctx, records[-1].X[0] if records else None)
        elif current is None:
            cand = _combination_index(m, size)
            fixes = _solve_subsets(ctx, cand)
        else:
            members = current.tolist()
            cand = np.array(
                [sorted(members + [j]) for j in range(m) if j not in members], dtype=np.intp
            )
            # Growth candidates B + {j} start from the fix of B: LOS candidates are then one or
            # two Gauss-Newton steps from their solution, and the linear form (which amplifies
            # an NLOS bias into hundreds of metres) is not needed.
            fixes = _solve_subsets(ctx, cand, records[-1].X[0])
        n_solves += cand.shape[0]
        best = int(np.argmin(fixes.merit()))  # first minimum: ties go to the canonical order
        current = cand[best]
        records.append(fixes.row(best))
        rec_sets.append(tuple(current.tolist()))
    assert n_solves == improved_solve_count(m, min_subset)
    return _finish(pb, _Fixes.concat(records), rec_sets, n_solves, exponent)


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
    m = pb.P.shape[0]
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
    Ps, ds = pb.P[None], pb.d[None]
    if m == 3:
        X, ok = _solve_three(Ps, ds, seed, pb.sigma)
        if not ok[0]:
            raise ValueError(
                "the three spheres do not meet, or the seed is too close to the anchors' plane "
                "to pick one of the two mirror solutions"
            )
    else:
        if x0 is not None:
            X = seed[None].copy()
        else:
            X, ok = _linear_init(Ps, ds)
            if not ok[0] and seed is not None:
                X, ok = _seeded_start(Ps, seed, pb.sigma)
                if not ok[0]:
                    raise ValueError("the seed is too close to the anchors' plane to pick a side")
        # Large-residual fixes (biased ranges) converge linearly, in rare epochs with a ratio
        # ~0.97 (hundreds of iterations); a single fix can afford them.
        X, _, _, conv, _ = _gauss_newton(Ps, ds, X, _GN_MAX_ITER_TRILATERATE)
        if not conv[0]:
            raise ValueError("Gauss-Newton did not converge (inconsistent ranges or a bad x0)")
    rho, _ = _los(X, Ps)
    residual = float(np.sum((ds - rho) ** 2) / m)
    return X[0] + pb.origin, residual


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
    _, U = _los(position[None], A[None])
    return float(_gdop_of_normal(_normal_matrix(U))[0])
