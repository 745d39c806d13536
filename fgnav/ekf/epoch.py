"""What the EKF hands out and what a range processor sees: FilterTrace, UwbEpoch, RangeProcessor."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fgnav import geodesy
from fgnav.solution import SharedCorrections, Solution

__all__ = ["FilterTrace", "UwbEpoch", "RangeProcessor", "raw_ranges"]


@dataclass(frozen=True)
class FilterTrace:
    """Full filter output at the UWB epochs (for diagnostics; pipelines return a Solution).

    Attributes
    ----------
    t : ndarray, shape (M,)
        Epoch times [s] (``ds.t_uwb_s``).
    lla : ndarray, shape (M, 3)
        Position (lat [rad], lon [rad], h [m]).
    vel_enu : ndarray, shape (M, 3)
        ENU velocity [m/s].
    C_nb : ndarray, shape (M, 3, 3)
        Attitude body -> ENU.
    gyro_bias_const_rad_s, gyro_bias_markov_rad_s : ndarray, shape (M, 3)
        Gyro constant and first-order Markov drift estimates [rad/s], body axes.
    accel_bias_markov_m_s2 : ndarray, shape (M, 3)
        Accelerometer Markov bias estimate [m/s^2], body axes.
    clock_bias_m : ndarray, shape (M,)
        Receiver clock bias estimate c*dt [m].
    clock_drift_mps : ndarray, shape (M,)
        Receiver clock drift estimate c*d(dt)/dt [m/s].
    gnss_error_m : ndarray, shape (M, S_e)
        Estimated correlated pseudorange error [m] of the satellite columns
        ``gnss_error_sats`` (with ``EkfConfig.gnss_error_states``: every column the UAV
        tracks; else none).
    gnss_error_sats : ndarray of int, shape (S_e,)
        Dataset satellite column of each column of ``gnss_error_m``.
    P_pos : ndarray, shape (M, 3, 3)
        Covariance of the (lat, lon, h) error [rad^2, rad*m, m^2].
    P_diag : ndarray, shape (M, 20 + S_e)
        Diagonal of the error covariance (layout: :mod:`fgnav.ekf.model`).
    uav : int
    info : dict
        Counters and timings (JSON-serialisable).
    corrections : SharedCorrections or None
        The error states and their covariance with the position at the GNSS epochs on output
        rows (the tightly coupled filter with error states; else None).
    """

    t: np.ndarray
    lla: np.ndarray
    vel_enu: np.ndarray
    C_nb: np.ndarray
    gyro_bias_const_rad_s: np.ndarray
    gyro_bias_markov_rad_s: np.ndarray
    accel_bias_markov_m_s2: np.ndarray
    clock_bias_m: np.ndarray
    clock_drift_mps: np.ndarray
    gnss_error_m: np.ndarray
    gnss_error_sats: np.ndarray
    P_pos: np.ndarray
    P_diag: np.ndarray
    uav: int
    info: dict = field(default_factory=dict)
    corrections: SharedCorrections | None = None

    @property
    def ecef(self) -> np.ndarray:
        """Position [m], ECEF, shape (M, 3)."""
        return geodesy.lla_to_ecef(self.lla)

    @property
    def cov_ecef(self) -> np.ndarray:
        """Position covariance [m^2], ECEF, shape (M, 3, 3): ``J P_pos J^T``."""
        J = geodesy.jacobian_ecef_wrt_lla(self.lla)
        return J @ self.P_pos @ np.swapaxes(J, -1, -2)

    def solution(self) -> Solution:
        """The :class:`~fgnav.solution.Solution` view of this trace (causal)."""
        return Solution(
            t=self.t,
            ecef=self.ecef,
            cov_ecef=self.cov_ecef,
            vel_enu=self.vel_enu.copy(),
            uav=self.uav,
            mode="causal",
            info=dict(self.info),
            corrections=self.corrections,
        )


@dataclass(frozen=True)
class UwbEpoch:
    """What a range processor sees at one UWB epoch (arrays are read-only).

    Attributes
    ----------
    m : int
        UWB epoch index (into ``ds.t_uwb_s``).
    t_s : float
        Epoch time [s].
    ranges_m : ndarray, shape (W,)
        Raw (or overridden, see :func:`run_cooperative`) ranges host <-> wingman i+1 [m]; NaN
        where none.
    wing_ecef_m : ndarray, shape (W, 3)
        Wingmen positions from their own filters at t_s [m], ECEF.
    wing_cov_ecef_m2 : ndarray, shape (W, 3, 3)
        Their position covariances [m^2], ECEF.
    wing_vel_enu_mps : ndarray, shape (W, 3)
        Their velocities [m/s], local ENU.
    host_ecef_pred_m : ndarray, shape (3,)
        Host position before the UWB update [m], ECEF (INS prediction; after the GNSS update
        when a GNSS epoch coincides).
    host_vel_enu_pred_mps : ndarray, shape (3,)
        Host velocity before the UWB update [m/s], ENU.
    host_cov_ecef_pred_m2 : ndarray, shape (3, 3)
        Host position covariance before the UWB update [m^2], ECEF.
    host_prev_ecef_m : ndarray, shape (3,)
        Host cooperative posterior position at the previous UWB epoch [m], ECEF (NaN at m = 0).
    host_prev_vel_enu_mps : ndarray, shape (3,)
        Its velocity [m/s], ENU (NaN at m = 0).
    host_prev_t_s : float
        Its time [s] (NaN at m = 0).
    n_sats : int
        Satellites the host tracked at the latest GNSS epoch.
    uwb_sigma_m : float
        The filter's LOS range sigma [m].
    """

    m: int
    t_s: float
    ranges_m: np.ndarray
    wing_ecef_m: np.ndarray
    wing_cov_ecef_m2: np.ndarray
    wing_vel_enu_mps: np.ndarray
    host_ecef_pred_m: np.ndarray
    host_vel_enu_pred_mps: np.ndarray
    host_cov_ecef_pred_m2: np.ndarray
    host_prev_ecef_m: np.ndarray
    host_prev_vel_enu_mps: np.ndarray
    host_prev_t_s: float
    n_sats: int
    uwb_sigma_m: float


RangeProcessor = Callable[[UwbEpoch], tuple[np.ndarray, np.ndarray]]
"""``processor(ctx) -> (ranges_m (W,), extra_var_m2 (W,))``: the ranges to use (NaN: skip the
link) and variances [m^2] added to each link's R. May keep state between epochs (a closure or an
object with ``__call__``); it is called once per UWB epoch, in time order."""


def raw_ranges(ctx: UwbEpoch) -> tuple[np.ndarray, np.ndarray]:
    """The default range processor: every range as measured, no extra variance."""
    return ctx.ranges_m, np.zeros(ctx.ranges_m.shape)
