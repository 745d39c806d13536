"""Per-epoch single point positioning and the initial values of the urban GNSS graphs (numpy).

Measurement model of pseudorange ``P`` of satellite ``s`` (position ``r_s`` ECEF at reception,
not rotated for the earth's rotation during signal travel) from a receiver at ``r`` with the
clock offset ``c dt_sys`` [m] of the satellite's system::

    P = |r_s - r| + w_ie / c (x_s y_r - y_s x_r) + c dt_sys + e

(the second term is the Sagnac correction, IS-GPS-200 sec. 20.3.3.4.3.4, written to first
order as in gtsam's ``PseudorangeFactor``). :func:`spp` solves ``r`` and one clock per
system present at the epoch by Gauss-Newton weighted least squares with weights ``1 / var``
(the file's variances), without fault exclusion: it is the baseline that shows what the NLOS
errors do to an unprotected epoch fix.

:func:`align_dead_reckoning` rotates and shifts the odometry's dead-reckoned horizontal track
onto the SPP fixes (a robust 2-D Procrustes fit): the graphs' initial poses and heading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgnav.constants import C_M_PER_S, OMEGA_IE_RAD_PER_S

__all__ = ["SppResult", "spp", "predicted_range_m", "dead_reckon_2d",
           "align_dead_reckoning"]


def predicted_range_m(sat_ecef_m, r_ecef_m):
    """Geometric range with the Sagnac term [m], ``sat_ecef_m`` (..., 3), ``r_ecef_m`` (3,)."""
    sat = np.asarray(sat_ecef_m, dtype=float)
    r = np.asarray(r_ecef_m, dtype=float)
    geo = np.linalg.norm(sat - r, axis=-1)
    return geo + OMEGA_IE_RAD_PER_S / C_M_PER_S * (sat[..., 0] * r[1] - sat[..., 1] * r[0])


@dataclass(frozen=True)
class SppResult:
    """Per-epoch fixes: ``pos_ecef_m`` (E, 3) (NaN where unsolvable), ``clock_m`` (E, n_sys)
    clock offsets c dt [m] per system of ``systems`` (NaN where absent), ``systems`` (n_sys,)
    system codes, ``n_used`` (E,) pseudoranges used."""

    pos_ecef_m: np.ndarray
    clock_m: np.ndarray
    systems: np.ndarray
    n_used: np.ndarray


def spp(epoch_index, n_epochs: int, pr_m, var_m2, sat_ecef_m, system, *, iterations=10,
        tol_m=1e-4) -> SppResult:
    """Weighted least-squares fix per epoch with one clock per system (module docstring).

    Parameters
    ----------
    epoch_index : (N,) int
        Epoch of each pseudorange (0 .. n_epochs - 1).
    n_epochs : int
    pr_m, var_m2 : (N,)
        Pseudoranges [m] and their variances [m^2].
    sat_ecef_m : (N, 3)
        Satellite positions [m] (not rotated for the Sagnac effect).
    system : (N,) int
        System code of each pseudorange.
    iterations, tol_m
        Gauss-Newton limits: at most ``iterations`` steps, stop when the step is < ``tol_m``.

    Returns
    -------
    SppResult
        An epoch with fewer pseudoranges than unknowns (3 + systems present), or whose
        Gauss-Newton does not converge, is NaN (never a silently wrong fix).
    """
    systems = np.unique(system)
    pos = np.full((n_epochs, 3), np.nan)
    clk = np.full((n_epochs, systems.size), np.nan)
    n_used = np.zeros(n_epochs, dtype=np.int64)
    order = np.argsort(epoch_index, kind="stable")
    bounds = np.searchsorted(epoch_index[order], np.arange(n_epochs + 1))
    x = np.zeros(3)
    for e in range(n_epochs):
        rows = order[bounds[e]:bounds[e + 1]]
        if rows.size == 0:
            continue
        sys_e = system[rows]
        present = np.unique(sys_e)
        if rows.size < 3 + present.size:
            continue
        col = np.searchsorted(present, sys_e)
        sat = sat_ecef_m[rows]
        w = 1.0 / np.sqrt(var_m2[rows])
        xe = x.copy() if np.all(np.isfinite(x)) else np.zeros(3)
        c = np.zeros(present.size)
        ok = False
        for _ in range(iterations):
            rho = predicted_range_m(sat, xe)
            u = (xe - sat) / np.linalg.norm(sat - xe, axis=1)[:, None]
            H = np.zeros((rows.size, 3 + present.size))
            H[:, :3] = u
            H[np.arange(rows.size), 3 + col] = 1.0
            dz = pr_m[rows] - rho - c[col]
            sol, *_ = np.linalg.lstsq(H * w[:, None], dz * w, rcond=None)
            xe = xe + sol[:3]
            c = c + sol[3:]
            if np.linalg.norm(sol[:3]) < tol_m:
                ok = True
                break
        if not ok or np.linalg.matrix_rank(H) < H.shape[1]:
            continue
        pos[e] = xe
        clk[e, np.searchsorted(systems, present)] = c
        n_used[e] = rows.size
        x = xe
    return SppResult(pos_ecef_m=pos, clock_m=clk, systems=systems, n_used=n_used)


def dead_reckon_2d(t_s, speed_mps, yaw_rate_radps, yaw0_rad=0.0):
    """Horizontal dead reckoning (midpoint rule): positions (E, 2) [m] and headings (E,) [rad]
    from forward speed and yaw rate sampled at ``t_s`` (E,), starting at the origin."""
    dt = np.diff(t_s)
    yaw = yaw0_rad + np.r_[0.0, np.cumsum(yaw_rate_radps[:-1] * dt)]
    mid = yaw[:-1] + 0.5 * yaw_rate_radps[:-1] * dt
    step = speed_mps[:-1, None] * dt[:, None] * np.column_stack([np.cos(mid), np.sin(mid)])
    return np.vstack([np.zeros(2), np.cumsum(step, axis=0)]), yaw


def align_dead_reckoning(dr_xy_m, fix_xy_m, *, iterations=20, c_m=20.0):
    """Rotation angle and shift putting a dead-reckoned track onto position fixes.

    Minimises ``sum_k rho(|R(a) p_k + s - f_k|)`` over ``a``, ``s`` by iteratively reweighted
    2-D Procrustes (Cauchy weights ``1 / (1 + (d/c_m)^2)``, ``c_m`` about the spread of NLOS
    fixes), over the epochs where ``fix_xy_m`` (E, 2) is finite.

    Returns
    -------
    angle_rad : float
        Rotation of the track (counter-clockwise).
    shift_m : (2,)
    """
    ok = np.all(np.isfinite(fix_xy_m), axis=1)
    p, f = dr_xy_m[ok], fix_xy_m[ok]
    if p.shape[0] < 2:
        return 0.0, (f[0] - p[0]) if p.shape[0] else np.zeros(2)
    w = np.ones(p.shape[0])
    a, s = 0.0, np.zeros(2)
    for _ in range(iterations):
        pm = (w[:, None] * p).sum(0) / w.sum()
        fm = (w[:, None] * f).sum(0) / w.sum()
        P, F = p - pm, f - fm
        cross = np.sum(w * (P[:, 0] * F[:, 1] - P[:, 1] * F[:, 0]))
        dot = np.sum(w * (P[:, 0] * F[:, 0] + P[:, 1] * F[:, 1]))
        a = float(np.arctan2(cross, dot))
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        s = fm - R @ pm
        d = np.linalg.norm(p @ R.T + s - f, axis=1)
        w = 1.0 / (1.0 + (d / c_m) ** 2)
    return a, s
