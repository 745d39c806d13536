"""Estimator output: the time series of one UAV's navigation solution and its covariance."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Solution", "SharedCorrections"]


@dataclass(frozen=True)
class SharedCorrections:
    """What a UAV's filter knows of its satellites' correlated pseudorange errors, at the GNSS
    epochs that fall on rows of its :class:`Solution` (the state after that epoch's update).

    The filter models satellite ``s``'s pseudorange as ``|r_sat - r_ant| + c dt + e_s + n``
    (``e_s`` the correlated error, ``n`` white). Errors are ``true - estimate`` for position
    and ``e`` alike.

    Attributes
    ----------
    gnss_epoch : ndarray of int, shape (G,)
        Dataset GNSS epoch indices (increasing).
    row : ndarray of int, shape (G,)
        The Solution row at each epoch.
    sats : ndarray of int, shape (S,)
        Dataset satellite column of each error state.
    error_m : ndarray, shape (G, S)
        Estimated correlated errors e [m].
    cross_ecef_m2 : ndarray, shape (G, 3, S)
        Covariance of the ECEF position error with the errors of e [m^2].
    cov_m2 : ndarray, shape (G, S, S)
        Covariance of the errors of e [m^2].
    sd_m, tau_s : float
        The filter's model of each e_s: first-order Gauss-Markov with steady-state 1-sigma
        ``sd_m`` [m] and correlation time ``tau_s`` [s] (inf: a random constant), started at
        N(0, sd_m^2).
    """

    gnss_epoch: np.ndarray
    row: np.ndarray
    sats: np.ndarray
    error_m: np.ndarray
    cross_ecef_m2: np.ndarray
    cov_m2: np.ndarray
    sd_m: float
    tau_s: float

    def __post_init__(self):
        G, S = self.gnss_epoch.shape[0], self.sats.shape[0]
        for name, shape in (("row", (G,)), ("error_m", (G, S)), ("cross_ecef_m2", (G, 3, S)),
                            ("cov_m2", (G, S, S))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"SharedCorrections.{name} has shape"
                                 f" {getattr(self, name).shape}, expected {shape}")

    def at_epoch(self, e: int) -> int | None:
        """Index into these arrays of dataset GNSS epoch ``e`` (None if it is not held)."""
        i = int(np.searchsorted(self.gnss_epoch, e))
        return i if i < self.gnss_epoch.size and self.gnss_epoch[i] == e else None


@dataclass(frozen=True)
class Solution:
    """One UAV's solution from one estimator.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Solution times [s]; each falls on an IMU sample (``rint(t / dt_imu)`` indexes truth).
    ecef : ndarray, shape (N, 3)
        Position [m], ECEF.
    cov_ecef : ndarray, shape (N, 3, 3)
        Position error covariance [m^2], ECEF.
    vel_enu : ndarray, shape (N, 3)
        Velocity [m/s], local ENU at the UAV (NaN where the estimator has none).
    uav : int
        UAV index (0 = host).
    mode : str
        ``"causal"`` (estimate of time k uses data up to k) or ``"smoothed"`` (uses all data).
    info : dict
        Estimator-specific diagnostics (counts, failures, timings); JSON-serialisable values.
    corrections : SharedCorrections or None
        The filter's pseudorange-error estimates and their covariance with the position, for
        a filter with per-satellite error states (else None).
    """

    t: np.ndarray
    ecef: np.ndarray
    cov_ecef: np.ndarray
    vel_enu: np.ndarray
    uav: int = 0
    mode: str = "causal"
    info: dict = field(default_factory=dict)
    corrections: SharedCorrections | None = None

    def __post_init__(self):
        n = self.t.shape[0]
        for name, shape in (("ecef", (n, 3)), ("cov_ecef", (n, 3, 3)), ("vel_enu", (n, 3))):
            a = getattr(self, name)
            if a.shape != shape:
                raise ValueError(f"Solution.{name} has shape {a.shape}, expected {shape}")
        if self.mode not in ("causal", "smoothed"):
            raise ValueError(f"Solution.mode must be 'causal' or 'smoothed', got {self.mode!r}")

    def at(self, t_query) -> np.ndarray:
        """Row indices of the solution at times ``t_query`` (exact match to 1 us, else error)."""
        t_query = np.asarray(t_query, dtype=float)
        idx = np.searchsorted(self.t, t_query - 1e-6)
        idx = np.clip(idx, 0, self.t.size - 1)
        if np.any(np.abs(self.t[idx] - t_query) > 1e-6):
            raise ValueError("solution has no sample at some requested times")
        return idx
