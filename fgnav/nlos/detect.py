"""NLOS identification (thesis sec. 5.1, with a hold state) and compensation (sec. 5.2).

Detector, per link, causal, one UWB epoch at a time:

* residual ``r_k = rho_k - rho_hat_k``: the measured range minus the range predicted from the
  host's INS (pre-update) position and the wingman's shared position. The prediction removes the
  formation's motion, so the thesis' distance-change test becomes a test on the change of the
  residual;
* reference level ``ref``: exponentially weighted mean of the residuals of samples judged LOS
  (absorbs the slowly varying prediction error and the SDS-TWR clock-drift bias k r);
* step 1 (thesis' distance-change test): NLOS when ``r_k - ref > Lambda`` with
  ``Lambda = 2 v_max dT + sigma_UWB + sigma_IMU`` (thesis eq. in 5.1), ``dT`` the time since the
  link's last LOS sample and ``v_max`` a bound on the relative-velocity error of the prediction.
  One-sided: NLOS errors are positive;
* step 2 (thesis' standard-deviation test, applied when step 1 does not fire): NLOS when the
  standard deviation of the link's last ``std_window`` residuals since its last state change,
  smoothed by a 3-point moving average, exceeds ``std_factor * sigma_LOS`` with
  ``sigma_LOS = sqrt(sigma_UWB^2 + sd_pred^2)`` (sd_pred: the predicted range's 1-sigma, which
  covers the steps of the prediction at GNSS updates);
* hold: once NLOS, a link stays NLOS for as long as its residual stays above
  the reference (level test alone, every sample), not only at the event's edges; a link held
  longer than ``max_hold_s`` is re-baselined (its offset is taken as the new LOS level).
* the threshold's sigma_IMU is ``max(sigma_ins_m, sd of the predicted range)``.

Compensation, for flagged links: ``D_real = alpha D_INS + (1 - alpha) D_simu`` (thesis eq. in
5.2) with ``alpha`` from Table 5.1 by the host's visible satellite count, linearly interpolated
between the table's rows (8: 0.12, 6: 0.23, 3: 0.47, 1: 0.91) and held constant outside.
"""

from __future__ import annotations

import numpy as np

from fgnav.config import NlosConfig

__all__ = ["NlosDetector", "alpha_for_satellites", "ALPHA_TABLE_5_1",
           "compensate"]

ALPHA_TABLE_5_1 = {8: 0.12, 6: 0.23, 3: 0.47, 1: 0.91}
"""Thesis Table 5.1: compensation weight alpha by the host's number of visible satellites."""


def alpha_for_satellites(n_visible) -> float:
    """Compensation weight alpha for ``n_visible`` host satellites (Table 5.1, interpolated).

    Between the table's rows alpha is interpolated linearly in the satellite count; below 1
    satellite (0) alpha = 0.91 and above 8 alpha = 0.12 (held constant).
    """
    n = np.array(sorted(ALPHA_TABLE_5_1))
    a = np.array([ALPHA_TABLE_5_1[k] for k in n])
    return float(np.interp(n_visible, n, a))


class NlosDetector:
    """Causal per-link NLOS detector; feed one UWB epoch at a time with :meth:`update`."""

    def __init__(self, n_links: int, cfg: NlosConfig, sigma_uwb_m: float):
        """``cfg``: the ``[nlos]`` settings; ``sigma_uwb_m``: UWB LOS range 1-sigma [m]."""
        self.cfg = cfg
        self.sigma_uwb_m = float(sigma_uwb_m)
        self.n = n_links
        self.ref = np.full(n_links, np.nan)
        self.t_los = np.full(n_links, np.nan)
        self.state = np.zeros(n_links, dtype=bool)
        self._hist: list[list[float]] = [[] for _ in range(n_links)]
        self.n_rebaselined = 0

    def update(self, t_s: float, ranges_m, predicted_m, predicted_sd_m=None) -> np.ndarray:
        """Classify the links at one epoch.

        Parameters
        ----------
        t_s : float
            Epoch time [s].
        ranges_m : array_like, shape (W,)
            Measured ranges [m]; NaN = no measurement (state held).
        predicted_m : array_like, shape (W,)
            Ranges predicted from the INS / shared positions [m].
        predicted_sd_m : array_like, shape (W,), optional
            1-sigma of the predicted ranges [m] (host and wingman covariances along the line of
            sight). The threshold's sigma_IMU term is ``max(cfg.sigma_ins_m, predicted_sd_m)``,
            so a converging filter does not read its own corrections as NLOS jumps.

        Returns
        -------
        flags : ndarray of bool, shape (W,)
            True where the link is judged NLOS at this epoch.
        """
        cfg = self.cfg
        r = np.asarray(ranges_m, dtype=float) - np.asarray(predicted_m, dtype=float)
        sd = np.zeros(self.n) if predicted_sd_m is None else np.asarray(predicted_sd_m, float)
        flags = self.state.copy()
        for i in range(self.n):
            if not np.isfinite(r[i]):
                continue
            if not np.isfinite(self.ref[i]):
                # First sample of the link: it sets the reference (no history to test against).
                self.ref[i] = r[i]
                self.t_los[i] = t_s
                self._hist[i] = [r[i]]
                flags[i] = False
                continue
            dT = t_s - self.t_los[i]
            sd_i = float(sd[i]) if np.isfinite(sd[i]) else 0.0
            lam = 2.0 * cfg.v_max_mps * dT + self.sigma_uwb_m + max(cfg.sigma_ins_m, sd_i)
            level = r[i] - self.ref[i]
            nlos = bool(level > lam)
            hist = self._hist[i]
            if self.state[i]:
                # Held through the event by the level test alone (docs/design.md D4); an offset
                # that lasts longer than max_hold_s is taken as a new LOS level.
                if nlos and dT > cfg.max_hold_s:
                    self.ref[i] = r[i]
                    self.n_rebaselined += 1
                    nlos = False
            elif not nlos and len(hist) >= cfg.std_window - 1:
                # Thesis step 2 on LOS history: 3-point moving average, whose std is that of
                # white noise / sqrt(3); rescaled so that the test compares with sigma_UWB.
                window = np.array(hist[-(cfg.std_window - 1):] + [r[i]])
                smooth = np.convolve(window, np.ones(3) / 3.0, mode="valid")
                sd_los = np.hypot(self.sigma_uwb_m, sd_i)
                nlos = bool(np.std(smooth) * np.sqrt(3.0) > cfg.std_factor * sd_los)
            if nlos != self.state[i]:
                hist = []  # the std test looks only at samples since the last state change
            if not nlos:
                hist.append(r[i])
                self.ref[i] += cfg.ref_gain * (r[i] - self.ref[i])
                self.t_los[i] = t_s
            self._hist[i] = hist[-cfg.std_window:]
            self.state[i] = nlos
            flags[i] = nlos
        return flags


def compensate(d_ins_m, d_simu_m, n_visible) -> np.ndarray:
    """Reconstructed distance D_real = alpha D_INS + (1 - alpha) D_simu (thesis sec. 5.2).

    Parameters
    ----------
    d_ins_m, d_simu_m : array_like, shape (W,)
        Distances from the INS outputs at the current time and from the previous cooperative
        posterior predicted to the current time [m].
    n_visible : int
        Host's visible satellites (selects alpha, :func:`alpha_for_satellites`).
    """
    a = alpha_for_satellites(n_visible)
    return a * np.asarray(d_ins_m, dtype=float) + (1.0 - a) * np.asarray(d_simu_m, dtype=float)
