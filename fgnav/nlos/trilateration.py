"""Single least-squares fix from UWB ranges, and the input checks RWGH shares.

The host UAV measures ranges ``d_i`` [m] to ``n`` wingmen ("anchors") whose positions ``P_i`` [m]
are known from their own navigation solutions. :func:`trilaterate` minimises
``sum_i (d_i - ||X - P_i||)^2`` over the valid ranges; :func:`gdop` scores the geometry. The
residual-weighting estimators built on the same preparation are in
:mod:`fgnav.nlos.residual_weighting`; the solver itself is the numba kernels of
:mod:`fgnav.nlos._rwgh_kernels`. The algorithm (linear start, Gauss-Newton, three-sphere
intersection, tolerances) and the reasons behind it: ``docs/design.md``, "Trilateration and
residual weighting".

Frames and units
----------------
Anchors, prior and results are positions in metres in one common Cartesian frame of the caller's
choice (local ENU ``n``, the graph's tangent frame, or ECEF ``e``: the computations run in a frame
centred at the anchors' centroid, so ECEF-sized coordinates lose no precision). Ranges are metres.
Residuals ``R`` are mean squared range residuals in m^2. Every result is equivariant under a rigid
motion of the frame (rotation + translation of anchors and prior) and invariant under a
permutation of the anchors, to rounding: the valid anchors are processed in an order that depends
only on frame-invariant data (distance from the anchors' centroid, then range, then coordinates).

Degenerate input (all raise ``ValueError`` naming the problem)
--------------------------------------------------------------
NaN ranges are missing links and are dropped (the anchor may then be NaN too). Raised on: wrong
shapes; ranges that are negative or infinite; non-finite anchors with a valid range; a bad
``prior`` or ``prior_sigma`` (also: given without a prior); and, for RWGH, fewer than 4 valid
ranges (3 anchors are always coplanar: mirror-ambiguous and without redundancy), fewer valid ranges
than ``min_subset``, ``min_subset < 3``, and valid anchors that are coincident, collinear or
coplanar (singular values of the centred anchor matrix, relative tolerance ``1e-3``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgnav.nlos import _rwgh_kernels as _k
from fgnav.nlos._rwgh_kernels import _GEOM_REL_TOL

__all__ = ["gdop", "trilaterate"]


# ---- input checks and the local frame (shared with fgnav.nlos.residual_weighting) ------------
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


# ---- single fix and geometry -----------------------------------------------------------------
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
