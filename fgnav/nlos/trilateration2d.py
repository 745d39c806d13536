"""Planar trilateration and residual weighting (RWGH) for a robot ranging to fixed anchors.

:mod:`fgnav.nlos.trilateration` solves in 3-D; with anchors and robot in one plane its
fixes are mirror-ambiguous across that plane and a positive range bias moves them out of it,
so planar data gets this 2-D variant of the same estimators (Chen 1999 posed RWGH in 2-D):

* :func:`trilaterate_2d`: Gauss-Newton least squares ``min sum_i (d_i - |X - P_i|)^2`` from
  the linear difference-of-squares start (>= 3 non-collinear anchors);
* :func:`rwgh_2d`: classic RWGH: every subset of >= 3 anchors, fixes combined with weights
  ``1 / R_k``, ``R_k`` the subset's mean squared range residual [m^2];
* :func:`improved_rwgh_2d`: the thesis' minimum-residual greedy (sec. 6.3): the best 3-subset,
  grown one anchor at a time by the best extension, weights ``R_i^-p``.

In 2-D a 3-subset is over-determined (3 equations, 2 unknowns), so its residual is meaningful
and the smallest subset is 3 (the 3-D module needs 4).
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

__all__ = ["trilaterate_2d", "rwgh_2d", "improved_rwgh_2d"]


def _check(anchors, ranges):
    P = np.asarray(anchors, dtype=float)
    d = np.asarray(ranges, dtype=float)
    if P.ndim != 2 or P.shape[1] != 2 or d.shape != (P.shape[0],):
        raise ValueError(f"need anchors (n, 2) and ranges (n,), got {P.shape} and {d.shape}")
    ok = np.isfinite(d) & np.all(np.isfinite(P), axis=1)
    if np.any(d[ok] < 0):
        raise ValueError("ranges must be >= 0")
    P, d = P[ok], d[ok]
    if P.shape[0] < 3:
        raise ValueError(f"need >= 3 valid ranges for a planar fix, got {P.shape[0]}")
    return P, d


def trilaterate_2d(anchors, ranges, x0=None, *, iterations: int = 50):
    """Least-squares planar fix.

    Parameters
    ----------
    anchors : (n, 2) array_like, m
    ranges : (n,) array_like, m (NaN: missing, dropped)
    x0 : (2,) array_like, optional
        Gauss-Newton start (default: the linear difference-of-squares solution).

    Returns
    -------
    position : (2,) ndarray, m
    residual : float
        Mean squared range residual [m^2].

    Raises
    ------
    ValueError
        Bad shapes, negative ranges, fewer than 3 valid ranges, collinear anchors.
    """
    P, d = _check(anchors, ranges)
    c = P.mean(axis=0)
    Q = P - c
    A = 2.0 * (Q[1:] - Q[0])
    if np.linalg.matrix_rank(A, tol=1e-9 * max(1.0, np.abs(A).max())) < 2:
        raise ValueError("the anchors are collinear: no unique planar fix")
    if x0 is None:
        rhs = (np.sum(Q[1:] ** 2, axis=1) - np.sum(Q[0] ** 2)) - (d[1:] ** 2 - d[0] ** 2)
        X, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    else:
        X = np.asarray(x0, dtype=float) - c
    for _ in range(iterations):
        v = X - Q
        rho = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
        H = v / rho[:, None]
        step, *_ = np.linalg.lstsq(H, d - rho, rcond=None)
        X = X + step
        if np.linalg.norm(step) < 1e-10:
            break
    res = float(np.mean((d - np.linalg.norm(X - Q, axis=1)) ** 2))
    return X + c, res


def _subset_fix(P, d, idx, x0=None):
    try:
        return trilaterate_2d(P[list(idx)], d[list(idx)], x0)
    except ValueError:
        return None


def _combine(fixes, residuals, exponent):
    R = np.maximum(np.asarray(residuals), 1e-12)
    logw = -exponent * np.log(R)
    w = np.exp(logw - logw.max())
    return (w[:, None] * np.asarray(fixes)).sum(axis=0) / w.sum()


def rwgh_2d(anchors, ranges):
    """Classic planar RWGH (module docstring): weighted mean of all subset fixes, weights
    ``1 / R_k``. Returns the position (2,) [m]. Raises ValueError as
    :func:`trilaterate_2d`."""
    P, d = _check(anchors, ranges)
    fixes, res = [], []
    for k in range(3, P.shape[0] + 1):
        for idx in combinations(range(P.shape[0]), k):
            out = _subset_fix(P, d, idx)
            if out is not None:
                fixes.append(out[0])
                res.append(out[1])
    if not fixes:
        raise ValueError("every subset of anchors is degenerate")
    return _combine(fixes, res, 1.0)


def improved_rwgh_2d(anchors, ranges, exponent: float = 10.0):
    """Improved planar RWGH by minimum residual (module docstring), weights ``R_i^-p`` with
    ``p = exponent`` (thesis Table 6.1: 10). Returns the position (2,) [m]."""
    if not np.isfinite(exponent) or exponent <= 0:
        raise ValueError(f"exponent must be finite and > 0, got {exponent}")
    P, d = _check(anchors, ranges)
    m = P.shape[0]
    best = None
    for idx in combinations(range(m), 3):
        out = _subset_fix(P, d, idx)
        if out is not None and (best is None or out[1] < best[1][1]):
            best = (set(idx), out)
    if best is None:
        raise ValueError("every 3-subset of anchors is degenerate")
    chosen, (x, r) = best
    fixes, res = [x], [r]
    while len(chosen) < m:
        cand = []
        for j in set(range(m)) - chosen:
            out = _subset_fix(P, d, sorted(chosen | {j}), x)
            if out is not None:
                cand.append((out[1], j, out[0]))
        if not cand:
            break
        r, j, x = min(cand, key=lambda c: c[0])
        chosen.add(j)
        fixes.append(x)
        res.append(r)
    return _combine(fixes, res, exponent)
