"""UWB range factors and the wingmen's solution-error chains (host-centric graph).

Host-centric graph: at each keyframe, for each wingman with a usable range, a ``Point3``
l(i,k) at the wingman's own causal solution and ``RangeFactor3D`` x(0,k) -> l(i,k); the points
of a wingman form its solution-error chain (:func:`wingman_point`). Swarm graph:
``RangeFactorPose3`` x(0,k) -> x(i,k).

UWB samples between keyframes: every sample j in (t_{k-1}, t_k] of a link becomes a range at
keyframe k, moved to t_k by the predicted change of the distance,
``r_j + (d_hat(t_k) - d_hat(t_j))`` (:func:`link_ranges`), ``d_hat`` from the IMU prediction
of the host and of the wingman (swarm) or the wingman's shared solution along the arc it
followed before its own update at t_k (:func:`wing_arc_end`, host-centric); the sample at t_k
is not moved. With a robust kernel, or an optimizer that weighs each factor, every sample is
its own factor; Gaussian samples of one link at one keyframe are merged into their
inverse-variance mean (:func:`merge_gaussian`), the same cost up to a constant.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.config import RANGE_VAR_FLOOR_M2

__all__ = ["Conditioning", "conditioning", "ChainEnd", "WingmanPoint", "wingman_point",
           "wing_arc_end", "link_ranges", "merge_gaussian", "RangeNoise", "range_factor"]


@dataclass(frozen=True)
class Conditioning:
    """A wingman's shared solution conditioned on the graph's pseudorange corrections.

    The wingman's filter shares, beside its position p and covariance P, its estimates e_hat
    of the correlated errors e of its tracked satellites T and their covariances; then
    p_true = p + A (e - e_hat) + eps with A = P_pe P_ee^-1 and eps ~ N(0, P - A P_ep). The
    graph's correction g(s,k) is -e_s, so in the tangent frame the point satisfies
    l + A_t g_T - m_t = eps_t with m_t the tangent image of p - A e_hat and A_t = R_et^T A.

    Attributes
    ----------
    g_keys : list of int
        g(s, k) of the satellites T.
    A_t : ndarray, shape (3, len(g_keys))
        Tangent-frame gains [m/m].
    m_t : ndarray, shape (3,)
        Conditional mean at g = 0 [m], tangent frame.
    cov_e : ndarray, shape (3, 3)
        Conditional ECEF covariance P - A P_ep [m^2].
    """

    g_keys: list
    A_t: np.ndarray
    m_t: np.ndarray
    cov_e: np.ndarray


def conditioning(p_e, cov_e, error_m, cross_ecef_m2, cov_err_m2, g_keys,
                 frame) -> Conditioning | None:
    """The :class:`Conditioning` of a shared solution on the satellites it tracks.

    ``p_e`` (3,), ``cov_e`` (3, 3): shared ECEF position [m] and covariance [m^2];
    ``error_m`` (n,), ``cross_ecef_m2`` (3, n), ``cov_err_m2`` (n, n): the filter's error
    estimates of its n tracked satellites, their covariance with the position and theirs
    (:class:`fgnav.solution.SharedCorrections`); ``g_keys`` (n): the graph's corrections of
    those satellites; ``frame``: the graph's :class:`.model.TangentFrame`. None when the
    inputs are not finite or the conditional covariance is not positive definite.
    """
    P_ee = 0.5 * (cov_err_m2 + cov_err_m2.T)
    if not (np.all(np.isfinite(P_ee)) and np.all(np.isfinite(cross_ecef_m2))
            and np.all(np.isfinite(error_m))):
        return None
    try:
        A = np.linalg.solve(P_ee, cross_ecef_m2.T).T  # P_pe P_ee^-1
    except np.linalg.LinAlgError:
        return None
    C = cov_e - A @ cross_ecef_m2.T
    C = 0.5 * (C + C.T)
    if not np.all(np.linalg.eigvalsh(C) > 0.0):
        return None
    R_et = frame.R_et
    return Conditioning(list(g_keys), R_et.T @ A, frame.to_t(p_e - A @ error_m), C)


@dataclass(frozen=True)
class ChainEnd:
    """The newest point of a wingman's error chain: keyframe ``k``, its mean ``p_t_m`` (3,)
    [m] (tangent frame; with ``cond``, the conditional mean at g = 0), ``L_inv`` (3, 3), the
    inverse of its covariance square root, and ``cond``, its :class:`Conditioning` or None."""

    k: int
    p_t_m: np.ndarray
    L_inv: np.ndarray
    cond: Conditioning | None = None


@dataclass(frozen=True)
class WingmanPoint:
    """A wingman's position variable at one keyframe (:func:`wingman_point`).

    Attributes
    ----------
    key : int
        l(w, k).
    value : ndarray (3,)
        Initial value: the shared tangent position [m].
    factor, kind : gtsam factor, str
        ``"wingman"``: the prior N(p_w, P_w) that starts a chain; ``"wingman chain"``: the
        link to the chain's previous point.
    end : ChainEnd
        The chain's new end.
    start_prior : gtsam factor or None
        For a link, if asked for: the prior the point would have if its chain started here.
    """

    key: int
    value: np.ndarray
    factor: object
    kind: str
    end: ChainEnd
    start_prior: object | None


def wingman_point(w_uav: int, k: int, p_w_t, cov_e, prev: ChainEnd | None, *,
                  R_et: np.ndarray, kf_dt_s: float, tau_s: float, max_gap_kf: int,
                  with_start_prior: bool = False,
                  cond: Conditioning | None = None) -> WingmanPoint | None:
    """The position variable l(w, k) of wingman ``w_uav`` with its factor.

    ``p_w_t`` (3,): the wingman's shared position in the tangent frame [m]; ``cov_e`` (3, 3):
    its shared ECEF covariance [m^2] (1e-8 m^2 added on the diagonal); ``R_et``: rotation
    tangent -> ECEF; ``prev``: the chain's end so far (None: no chain).

    ``tau_s = 0``: an independent prior N(p_w, P_w) at every keyframe. ``tau_s > 0``: the
    wingman's solution error e_k = l_k - p_w,k follows a first-order Gauss-Markov model in
    normalised coordinates: with P_k = L_k L_k^T (L_k = R_et^T chol(P_k^ECEF), the tangent
    frame square root of the ECEF Cholesky factor), z_k = L_k^-1 e_k satisfies
    z_k = phi z_{k-n} + w, phi = exp(-n dt / tau), w ~ N(0, (1 - phi^2) I), over the n
    keyframes since the chain's previous point (:func:`.model.wingman_error_factor`), so the
    marginal of every point is the shared P_k. A chain starts with the prior N(p_w, P_w) when
    there is no previous point or the gap n exceeds ``max_gap_kf``.

    With ``cond`` (:func:`conditioning`) the error is taken relative to the graph's
    corrections: e_k = l_k + A_t g_T - m_t with ``cond.cov_e`` in place of ``cov_e``, and the
    prior and the links are linear factors on l and the g keys
    (:func:`.model.conditional_wingman_factor`); a chain may mix such points with plain ones.

    Returns None (no point) when ``p_w_t`` or ``cov_e`` is not finite or ``cov_e`` is not
    positive definite.
    """
    lk = K.point_key(w_uav, k)
    if cond is not None:
        cov_e = cond.cov_e
    cov_e = np.asarray(cov_e, dtype=float) + np.eye(3) * 1e-8
    if not (np.all(np.isfinite(p_w_t)) and np.all(np.isfinite(cov_e))):
        return None
    try:
        L_t = R_et.T @ np.linalg.cholesky(0.5 * (cov_e + cov_e.T))
    except np.linalg.LinAlgError:  # not positive definite
        return None
    L_inv = np.linalg.inv(L_t)

    mean_t = p_w_t if cond is None else cond.m_t
    end = ChainEnd(k, mean_t, L_inv, cond)
    here = _chain_term(lk, L_inv, mean_t, cond)

    def prior():
        if cond is None:
            return gtsam.PriorFactorPoint3(lk, p_w_t,
                                           gtsam.noiseModel.Gaussian.Covariance(L_t @ L_t.T))
        return model.conditional_wingman_factor(None, here, 0.0)

    gap = k - prev.k if prev is not None else 0
    if tau_s > 0 and 1 <= gap <= max_gap_kf:
        phi = float(np.exp(-gap * kf_dt_s / tau_s))
        key_prev = K.point_key(w_uav, prev.k)
        if cond is None and prev.cond is None:
            link = model.wingman_error_factor(key_prev, lk, prev.p_t_m, p_w_t, prev.L_inv,
                                              L_inv, phi)
        else:
            before = _chain_term(key_prev, prev.L_inv, prev.p_t_m, prev.cond)
            link = model.conditional_wingman_factor(before, here, phi)
        return WingmanPoint(lk, p_w_t, link, "wingman chain", end,
                            prior() if with_start_prior else None)
    return WingmanPoint(lk, p_w_t, prior(), "wingman", end, None)


def _chain_term(key, L_inv, mean_t, cond: Conditioning | None) -> model.ChainTerm:
    """A chain point in linear form, with its corrections if it is conditioned."""
    if cond is None:
        return model.ChainTerm(key, L_inv, mean_t, [], np.zeros((3, 0)))
    return model.ChainTerm(key, L_inv, mean_t, cond.g_keys, cond.A_t)


def wing_arc_end(wt: np.ndarray, m_k: int, k: int, kf_idx: np.ndarray, uwb_idx: np.ndarray):
    """Where the wingman's shared solution was heading at keyframe ``k`` before its own update
    there: the Lagrange extrapolation to t_k of its last (up to three) samples in
    [t_{k-1}, t_k).

    ``wt`` (M, 3): the shared tangent positions at the UWB epochs; ``m_k``: the UWB epoch at
    keyframe ``k``; ``kf_idx``, ``uwb_idx``: IMU sample indices of the keyframes and UWB epochs.
    Returns ``wt[m_k]`` at k = 0 or with no sample in [t_{k-1}, t_k).
    """
    if k == 0:
        return wt[m_k]
    t0 = kf_idx[k - 1]
    arc = [m for m in (m_k - 1, m_k - 2, m_k - 3) if m >= 0 and uwb_idx[m] >= t0]
    if not arc:
        return wt[m_k]
    t = uwb_idx[arc].astype(float)
    tk = float(uwb_idx[m_k])
    out = np.zeros(3)
    for a, m in enumerate(arc):  # Lagrange extrapolation to t_k
        wgt = 1.0
        for b, _ in enumerate(arc):
            if b != a:
                wgt *= (tk - t[b]) / (t[a] - t[b])
        out += wgt * wt[m]
    return out


def link_ranges(r, epochs, uwb_idx: np.ndarray, ik: int, host_track: dict, p_h_k, p_w_fold,
                wing_pos: Callable[[int], np.ndarray], sigma_m: float, extra_var_link=None):
    """The usable ranges of one link at one keyframe, moved to the keyframe.

    ``r`` (n,): ranges [m] of the UWB epochs ``epochs`` (n,) (NaN: dropped); ``ik``: the
    keyframe's IMU index; ``host_track``: IMU index -> predicted host tangent position (the
    keyframe's prediction ``p_h_k`` where missing); ``p_w_fold``: the wingman position at the
    keyframe the ranges are moved with; ``wing_pos(m)``: the wingman position at epoch m.
    Variance of each: ``sigma_m^2`` plus ``extra_var_link[m]`` [m^2], floored at
    :data:`.config.RANGE_VAR_FLOOR_M2`.

    Returns ``(ranges [m], variances [m^2])`` as lists.
    """
    d_fold = float(np.linalg.norm(p_h_k - p_w_fold))
    r_c, var = [], []
    for jj in np.flatnonzero(np.isfinite(r)):
        m = int(epochs[jj])
        im = int(uwb_idx[m])
        if im == ik:
            r_c.append(float(r[jj]))
        else:
            d_j = float(np.linalg.norm(host_track.get(im, p_h_k) - wing_pos(m)))
            r_c.append(float(r[jj]) + (d_fold - d_j))
        var.append(max(sigma_m**2 + (0.0 if extra_var_link is None
                                     else float(extra_var_link[m])), RANGE_VAR_FLOOR_M2))
    return r_c, var


def merge_gaussian(r_c: list, var: list) -> tuple[list, list]:
    """Gaussian ranges sharing one measurement function as one: their sum of squares is that
    of the inverse-variance mean with variance 1 / sum(1 / var_j), plus a constant."""
    if len(r_c) <= 1:
        return r_c, var
    w = 1.0 / np.asarray(var)
    return [float(np.dot(w, r_c) / w.sum())], [float(1.0 / w.sum())]


class RangeNoise:
    """Range noise models by variance [m^2] (:func:`.model.range_noise` with ``kernel`` and
    ``width``), cached: most ranges share sigma_UWB^2."""

    def __init__(self, kernel: str | None, width: float):
        self.kernel, self.width = kernel, width
        self._cache = {}

    def __call__(self, var: float):
        key = round(var, 12)
        nm = self._cache.get(key)
        if nm is None:
            nm = model.range_noise(np.sqrt(var), self.kernel, self.width)
            if len(self._cache) < 4096:
                self._cache[key] = nm
        return nm


def range_factor(k: int, other_key: int, r_m: float, noise, *, to_point: bool):
    """A range factor from the host pose x(0, k) to ``other_key``: a wingman point
    (``to_point``, ``RangeFactor3D``) or a wingman pose (``RangeFactorPose3``)."""
    if to_point:
        return gtsam.RangeFactor3D(K.pose_key(0, k), other_key, r_m, noise)
    return gtsam.RangeFactorPose3(K.pose_key(0, k), other_key, r_m, noise)
