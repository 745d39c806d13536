"""Health checks that need no truth: stuck sensors in a dataset, and solutions that disagree
with the measurements they were made from.

* :func:`dataset_warnings` -- frozen values: a pseudorange repeated exactly over
  :data:`FROZEN_PR_EPOCHS` consecutive epochs (a tracked satellite's range changes by hundreds
  of metres per second), a UWB range repeated exactly over :data:`FROZEN_UWB_S` seconds.
* :func:`solution_health` -- the pseudorange residuals of a UAV's solution (satellite distance
  from the solved position, one common clock removed per epoch) as a chi-square per degree of
  freedom against the dataset's pseudorange sigma, and the UWB range residuals per link against
  the solved host and wingman positions.

A warning is a line of text; the report lists them (``warnings`` in report.json and report.md)
and the run goes on: the numbers of a flagged row are kept, and the flag says why not to trust
them.
"""

from __future__ import annotations

import numpy as np

from fgnav.measurements import Dataset
from fgnav.solution import Solution

__all__ = ["dataset_warnings", "solution_health", "FROZEN_PR_EPOCHS", "FROZEN_UWB_S",
           "CHI2_DOF_LIMIT", "UWB_RESIDUAL_LIMIT_M"]

FROZEN_PR_EPOCHS = 5
"""Consecutive epochs with an identical pseudorange that mark a satellite's track as frozen."""

FROZEN_UWB_S = 2.0
"""Seconds of identical consecutive UWB ranges that mark a link as frozen."""

CHI2_DOF_LIMIT = 9.0
"""Median pseudorange chi-square per degree of freedom above which a solution is flagged (its
residuals are 3x the pseudorange sigma: the solution or the pseudoranges are wrong)."""

UWB_RESIDUAL_LIMIT_M = 5.0
"""Median |UWB range - solved distance| [m] above which a link is flagged (NLOS episodes affect a
minority of samples; a median this large means the link or the solution is wrong)."""


def _longest_repeat(x: np.ndarray) -> int:
    """Length of the longest run of exactly equal consecutive finite values in ``x``."""
    same = np.isfinite(x[1:]) & (x[1:] == x[:-1])
    if not same.any():
        return 1 if np.isfinite(x).any() else 0
    edges = np.diff(np.concatenate([[0], same.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int((ends - starts).max()) + 1


def dataset_warnings(ds: Dataset) -> list[str]:
    """Warnings about stuck sensors in ``ds`` (rules: module docstring)."""
    out = []
    for u in range(ds.n_uavs):
        frozen = [s for s in range(ds.gnss_pr_m.shape[2])
                  if _longest_repeat(ds.gnss_pr_m[u, :, s]) >= FROZEN_PR_EPOCHS]
        if frozen:
            out.append(f"UAV {u}: pseudoranges frozen (the same value over >= {FROZEN_PR_EPOCHS}"
                       f" epochs) on {len(frozen)} satellite(s): {frozen[:8]}")
    n_uwb = max(int(round(FROZEN_UWB_S * ds.uwb_rate_hz)), 2) if ds.t_uwb_s.size > 1 else 0
    if n_uwb:
        for w in range(ds.n_wingmen):
            run = _longest_repeat(ds.uwb_range_m[w])
            if run >= n_uwb:
                out.append(f"UWB link to wingman {w + 1}: range frozen ({run} identical"
                           f" consecutive samples)")
    return out


def _gnss_chi2_dof(ds: Dataset, sol: Solution) -> float | None:
    """Median over the GNSS epochs of the clock-free pseudorange chi-square per dof."""
    t = ds.t_gnss_s
    rows = np.searchsorted(sol.t, t - 1e-6)
    ok_t = (rows < sol.t.size)
    rows = np.clip(rows, 0, sol.t.size - 1)
    ok_t &= np.abs(sol.t[rows] - t) <= 1e-6
    sd = max(ds.spec.gnss_pr_sd_m, 0.1)  # a noise-free dataset still has mm-level model error
    vals = []
    for e in np.flatnonzero(ok_t):
        pr = ds.gnss_pr_m[sol.uav, e]
        vis = np.isfinite(pr)
        if vis.sum() < 2 or not np.all(np.isfinite(sol.ecef[rows[e]])):
            continue
        rho = np.linalg.norm(ds.gnss_sat_ecef_m[e, vis] - sol.ecef[rows[e]], axis=-1)
        r = pr[vis] - rho
        r -= r.mean()  # the receiver clock, common to the epoch's pseudoranges
        vals.append(float(np.sum(r**2)) / sd**2 / (vis.sum() - 1))
    return float(np.median(vals)) if vals else None


def _uwb_residuals_m(ds: Dataset, uavs: list[Solution]) -> dict[int, float]:
    """Median |range - solved distance| per wingman whose solution is among ``uavs``."""
    by = {s.uav: s for s in uavs}
    host = by.get(0)
    out = {}
    if host is None:
        return out
    for w in range(ds.n_wingmen):
        wing = by.get(w + 1)
        if wing is None:
            continue
        t = np.intersect1d(np.intersect1d(ds.t_uwb_s, host.t), wing.t)
        if t.size == 0:
            continue
        m = np.searchsorted(ds.t_uwb_s, t)
        d = np.linalg.norm(host.ecef[host.at(t)] - wing.ecef[wing.at(t)], axis=-1)
        res = np.abs(ds.uwb_range_m[w, m] - d)
        res = res[np.isfinite(res)]
        if res.size:
            out[w + 1] = float(np.median(res))
    return out


def solution_health(ds: Dataset, host: Solution, uavs: list[Solution] | None) -> dict:
    """``{"gnss_chi2_dof_median", "uwb_residual_median_m": {wingman: m}, "warnings"}`` of one
    report row (rules: module docstring)."""
    chi2 = _gnss_chi2_dof(ds, host)
    uwb = _uwb_residuals_m(ds, uavs or [host])
    warnings = []
    if chi2 is not None and chi2 > CHI2_DOF_LIMIT:
        warnings.append(f"host solution disagrees with its pseudoranges (median chi2/dof"
                        f" {chi2:.3g} > {CHI2_DOF_LIMIT:g})")
    bad = {w: r for w, r in uwb.items() if r > UWB_RESIDUAL_LIMIT_M}
    if bad:
        worst = max(bad, key=bad.get)
        warnings.append(f"UWB ranges disagree with the solutions on {len(bad)} link(s) (median"
                        f" |residual| up to {bad[worst]:.3g} m, wingman {worst})")
    return {"gnss_chi2_dof_median": chi2,
            "uwb_residual_median_m": {str(w): r for w, r in uwb.items()},
            "warnings": warnings}
