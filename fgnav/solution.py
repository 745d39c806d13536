"""Estimator output: the time series of one UAV's navigation solution and its covariance."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Solution"]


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
    """

    t: np.ndarray
    ecef: np.ndarray
    cov_ecef: np.ndarray
    vel_enu: np.ndarray
    uav: int = 0
    mode: str = "causal"
    info: dict = field(default_factory=dict)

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
