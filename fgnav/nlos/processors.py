"""Range processors of the cooperative EKF: per-epoch NLOS processing of the UWB ranges.

A processor is called by :func:`fgnav.ekf.run_cooperative` once per UWB epoch, in time order,
with the epoch's view (the host's INS prediction and covariance, the wingmen's shared
positions, the ranges); it returns the ranges to use (NaN: drop the link) and the variances
added to each link's R, and keeps an :class:`NlosRecord` of what it did.

* :class:`DetectCompensate` -- thesis ch. 5 identification and compensation;
* :class:`Rwgh` -- thesis ch. 6 classic / improved residual weighting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgnav import geodesy
from fgnav.config import NlosConfig
from fgnav.measurements import Dataset
from fgnav.nlos.detect import NlosDetector, compensate
from fgnav.nlos.residual_weighting import improved_rwgh, rwgh

__all__ = ["NlosRecord", "DetectCompensate", "Rwgh"]


@dataclass
class NlosRecord:
    """What a range processor did at every UWB epoch.

    Attributes
    ----------
    ranges_used : ndarray, shape (W, M)
        Ranges handed to the filter [m], NaN where dropped.
    extra_var : ndarray, shape (W, M)
        Variance added to each range's R [m^2].
    flags : ndarray of bool, shape (W, M)
        Link judged NLOS.
    solves : ndarray of int, shape (M,), optional
        RWGH subset solves per epoch (RWGH only).
    rejected : ndarray of bool, shape (M,), optional
        Epochs whose ranges were all dropped because no trustworthy fix existed (RWGH only).
    """

    ranges_used: np.ndarray
    extra_var: np.ndarray
    flags: np.ndarray
    solves: np.ndarray | None = None
    rejected: np.ndarray | None = None


class _Processor:
    """Base: records, per epoch, the ranges handed to the filter and the NLOS flags."""

    def __init__(self, ds: Dataset):
        W, M = ds.n_wingmen, ds.t_uwb_s.size
        self.record = NlosRecord(
            ranges_used=np.full((W, M), np.nan),
            extra_var=np.zeros((W, M)),
            flags=np.zeros((W, M), dtype=bool),
        )
        self.__name__ = type(self).__name__

    def _store(self, m, use, extra, flags):
        self.record.ranges_used[:, m] = use
        self.record.extra_var[:, m] = extra
        self.record.flags[:, m] = flags
        return use, extra


class DetectCompensate(_Processor):
    """Thesis ch. 5: identify NLOS links, replace their ranges by D_real (sec. 5.2).

    D_INS is the distance between the host's INS prediction and the wingman's shared position
    at t; D_simu the distance from the host's previous cooperative posterior, moved to t with
    its velocity (constant-velocity prediction), to the wingman's shared position. The
    reconstructed range is a function of the host's own prediction, so it is given the
    prediction's variance along the line of sight (``e^T P_host e``) on top of R: otherwise the
    filter would count its own prediction as a new measurement.
    """

    def __init__(self, ds: Dataset, cfg: NlosConfig, sigma_uwb_m: float):
        super().__init__(ds)
        self.det = NlosDetector(ds.n_wingmen, cfg, sigma_uwb_m)

    def __call__(self, ctx):
        d = ctx.host_ecef_pred_m[None, :] - ctx.wing_ecef_m
        d_ins = np.linalg.norm(d, axis=-1)
        e = d / d_ins[:, None]
        var_pred = np.einsum("wi,ij,wj->w", e, ctx.host_cov_ecef_pred_m2, e)
        var_wing = np.einsum("wi,wij,wj->w", e, ctx.wing_cov_ecef_m2, e)
        flags = self.det.update(ctx.t_s, ctx.ranges_m, d_ins, np.sqrt(var_pred + var_wing))
        use = np.array(ctx.ranges_m, dtype=float)
        extra = np.zeros(use.shape)
        if flags.any():
            if np.isfinite(ctx.host_prev_t_s):
                dt = ctx.t_s - ctx.host_prev_t_s
                lla_prev = geodesy.ecef_to_lla(ctx.host_prev_ecef_m)
                v_e = geodesy.R_en_from_lla(lla_prev) @ ctx.host_prev_vel_enu_mps
                host_simu = ctx.host_prev_ecef_m + v_e * dt
            else:
                host_simu = ctx.host_ecef_pred_m
            d_simu = np.linalg.norm(host_simu[None, :] - ctx.wing_ecef_m, axis=-1)
            d_real = compensate(d_ins, d_simu, ctx.n_sats)
            use[flags] = d_real[flags]
            extra[flags] = var_pred[flags]
        return self._store(ctx.m, use, extra, flags)


class Rwgh(_Processor):
    """Thesis ch. 6: (improved) residual weighting over wingman subsets; the corrected
    distances ``||X_hat - P_i||`` replace the measured ranges (sec. 6.4).

    The RWGH fix is seeded by the host's INS prediction (prior, only to pick the right root and
    seed Gauss-Newton). A link is flagged NLOS when its measured range exceeds the corrected
    one by more than 4 sigma_UWB + 1 m (for the detection scores; the filter gets the corrected
    distance of every link, as in the thesis), with the variance of :meth:`fix_variance`.
    """

    def __init__(self, ds: Dataset, improved: bool, cfg: NlosConfig, sigma_uwb_m: float):
        super().__init__(ds)
        self.improved = improved
        self.exponent = cfg.rwgh_exponent
        self.min_subset = cfg.rwgh_min_subset
        self.record.solves = np.zeros(ds.t_uwb_s.size, dtype=np.int64)
        self.record.rejected = np.zeros(ds.t_uwb_s.size, dtype=bool)
        self.sigma = float(sigma_uwb_m)

    @property
    def n_rejected(self) -> int:
        """Epochs whose ranges were all dropped (no trustworthy fix, or too few ranges)."""
        return int(self.record.rejected.sum())

    def _reject(self, m: int, ranges: np.ndarray):
        self.record.rejected[m] = True
        nan = np.full(ranges.shape, np.nan)
        return self._store(m, nan, np.zeros(ranges.shape), np.zeros(ranges.shape, dtype=bool))

    def __call__(self, ctx):
        ranges = np.asarray(ctx.ranges_m, dtype=float)
        if np.isfinite(ranges).sum() < max(self.min_subset, 4):
            # Too few ranges for a residual-weighted fix: nothing can tell their NLOS ranges
            # apart, so the epoch's ranges are dropped (counted), never passed through raw.
            return self._reject(ctx.m, ranges)
        # The prior (host INS prediction) seeds the subset solves and gates subsets whose fix
        # lies far from it; its sigma gets a 1 m floor because the cooperative filter's own
        # covariance is optimistic with time-correlated wingman errors (docs/design.md D10).
        prior_sd = max(float(np.sqrt(np.trace(ctx.host_cov_ecef_pred_m2) / 3.0)), 1.0)
        try:
            if self.improved:
                res = improved_rwgh(ctx.wing_ecef_m, ranges, prior=ctx.host_ecef_pred_m,
                                    prior_sigma=prior_sd, exponent=self.exponent,
                                    min_subset=self.min_subset)
            else:
                res = rwgh(ctx.wing_ecef_m, ranges, prior=ctx.host_ecef_pred_m,
                           prior_sigma=prior_sd, min_subset=self.min_subset)
        except ValueError:
            res = None
        if res is None or res.fallback is not None:
            # Degenerate geometry, or no subset consistent with the prediction (e.g. 7 of 9
            # links NLOS): no trustworthy fix, so this epoch's ranges are all dropped.
            if res is not None:
                self.record.solves[ctx.m] = res.n_solves
            self._reject(ctx.m, ranges)
            self.record.flags[:, ctx.m] = np.isfinite(ranges)
            return self.record.ranges_used[:, ctx.m], self.record.extra_var[:, ctx.m]
        self.record.solves[ctx.m] = res.n_solves
        corrected = np.asarray(res.corrected_ranges, dtype=float)
        flags = np.isfinite(ranges) & (ranges - corrected > 4.0 * self.sigma + 1.0)
        return self._store(ctx.m, corrected, np.full(ranges.shape, self.fix_variance(res)),
                           flags)

    def fix_variance(self, res) -> float:
        """Variance [m^2] given to each corrected distance (a departure from the thesis,
        ``docs/design.md``).

        The n corrected distances are n views of one fix X_hat, so they share its error: each
        gets n (R_bar + (sigma_UWB GDOP)^2), with R_bar and GDOP the weight-averaged subset
        residual [m^2] and GDOP.
        """
        w, R, g = res.weights, res.subset_residuals, res.subset_gdop
        ok = np.isfinite(R) & np.isfinite(g) & (w > 0)
        if not ok.any():
            return 0.0
        r_bar = float(np.sum(w[ok] * R[ok]) / np.sum(w[ok]))
        gdop = float(np.sum(w[ok] * g[ok]) / np.sum(w[ok]))
        n = int(np.count_nonzero(res.valid))
        return n * (r_bar + (self.sigma * gdop) ** 2)


