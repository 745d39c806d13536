"""The arrays of the swarm dataset contract and the noise description that goes with them.

:data:`MEASUREMENT_ARRAYS` (what sensors measured), :class:`SensorSpec` (their noise) and
:data:`TRUTH_ARRAYS` / :class:`Truth` (what only a simulation or a reference system knows);
:class:`~fgnav.measurements.dataset.Dataset` puts them together.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from fgnav.scenario import Scenario

__all__ = ["MEASUREMENT_ARRAYS", "SPEC_FIELDS", "TRUTH_ARRAYS", "OPTIONAL_TRUTH_ARRAYS",
           "FORMAT_VERSION", "SensorSpec", "Truth", "nominal_rate_hz"]

FORMAT_VERSION = 2
"""Version of the ``.npz`` layout written by :func:`fgnav.measurements.save_dataset`."""

MEASUREMENT_ARRAYS: dict[str, tuple[str, str]] = {
    # name: (shape symbols, description with unit and frame)
    "t_imu_s": ("K", "IMU sample times [s]; sample k covers [t_imu_s[k], t_imu_s[k] + dt]"),
    "imu_gyro_radps": ("U,K,3", "measured mean angular rate w_ib_b over each interval [rad/s],"
                       " body right-forward-up"),
    "imu_accel_mps2": ("U,K,3", "measured mean specific force f_ib_b over each interval"
                       " [m/s^2], body"),
    "t_gnss_s": ("E", "GNSS epoch times [s] (receiver time); each falls on an IMU sample"),
    "gnss_sat_ecef_m": ("E,S,3", "satellite positions [m], ECEF at reception, corrected for"
                        " signal travel time and earth rotation during travel"),
    "gnss_sat_vel_ecef_mps": ("E,S,3", "satellite velocities in the same frame [m/s]"),
    "gnss_pr_m": ("U,E,S", "pseudorange [m], satellite clock removed; NaN where not tracked"),
    "gnss_prr_mps": ("U,E,S", "pseudorange rate [m/s]; NaN where not tracked"),
    "t_uwb_s": ("M", "UWB epoch times [s]; each falls on an IMU sample"),
    "uwb_range_m": ("W,M", "measured host<->wingman range [m]; NaN where no measurement"),
    "origin_lla": ("3", "reference point of the local frames (lat [rad], lon [rad], h [m])"),
    "init_lla": ("U,3", "initial navigation solution: position (lat [rad], lon [rad], h [m])"),
    "init_vel_enu_mps": ("U,3", "initial solution: velocity [m/s], local ENU"),
    "init_quat_nb": ("U,4", "initial solution: attitude body->ENU, unit quaternion (w, x, y, z)"),
    "init_clock_bias_s": ("U", "initial solution: receiver clock bias [s]"),
    "init_clock_drift_s_per_s": ("U", "initial solution: receiver clock drift [s/s]"),
}
"""The measurement arrays of a dataset: name -> (shape symbols, description)."""

SPEC_FIELDS: dict[str, str] = {
    "imu_rate_hz": "nominal IMU sample rate [Hz]",
    "imu_gyro_arw_rpsd": "gyro white-noise root PSD (angle random walk) [rad/s/sqrt(Hz)]",
    "imu_accel_vrw_rpsd": "accelerometer white-noise root PSD (velocity random walk)"
                          " [m/s^2/sqrt(Hz)]",
    "imu_gyro_bias_sd_radps": "gyro constant (turn-on) bias 1-sigma [rad/s]",
    "imu_gyro_markov_sd_radps": "gyro first-order Gauss-Markov bias, steady-state 1-sigma"
                                " [rad/s]",
    "imu_gyro_markov_tau_s": "gyro Gauss-Markov correlation time [s]",
    "imu_accel_markov_sd_mps2": "accelerometer Gauss-Markov bias, steady-state 1-sigma [m/s^2]",
    "imu_accel_markov_tau_s": "accelerometer Gauss-Markov correlation time [s]",
    "gnss_pr_sd_m": "pseudorange error 1-sigma [m] (with correlated errors: their total,"
                    " RMS over the tracked measurements)",
    "gnss_prr_sd_mps": "pseudorange-rate error 1-sigma [m/s] (same convention)",
    "clock_bias_rpsd": "receiver clock-bias random-walk root PSD [s/sqrt(s)]",
    "clock_drift_rpsd": "receiver clock-drift random-walk root PSD [(s/s)/sqrt(s)]",
    "uwb_range_sd_m": "UWB LOS range noise 1-sigma [m]",
    "init_pos_sd_m": "initial position 1-sigma per ENU axis [m]",
    "init_vel_sd_mps": "initial velocity 1-sigma per ENU axis [m/s]",
    "init_att_sd_rad": "initial attitude 1-sigma (E, N, U tilt) [rad], 3 values",
    "init_clock_bias_sd_s": "initial receiver clock bias 1-sigma [s]",
    "init_clock_drift_sd_s_per_s": "initial receiver clock drift 1-sigma [s/s]",
}
"""The fields of :class:`SensorSpec` (stored in the file as ``spec_<field>``): name -> doc."""

TRUTH_ARRAYS: dict[str, tuple[str, str]] = {
    # file name (truth_ + Truth field): (shape symbols, description)
    "truth_gyro_radps": ("U,K,3", "ideal (error-free) angular rate, same convention [rad/s]"),
    "truth_accel_mps2": ("U,K,3", "ideal (error-free) specific force [m/s^2]"),
    "truth_ecef_m": ("U,K,3", "true position at t_imu_s [m], ECEF"),
    "truth_lla": ("U,K,3", "true geodetic position at t_imu_s (lat [rad], lon [rad], h [m])"),
    "truth_vel_enu_mps": ("U,K,3", "true velocity w.r.t. the earth at t_imu_s [m/s], local ENU"),
    "truth_quat_nb": ("U,K,4", "true attitude body->ENU, unit quaternion (w, x, y, z)"),
    "truth_gyro_bias_radps": ("U,K,3", "true total gyro bias (constant + Markov) [rad/s]"),
    "truth_accel_bias_mps2": ("U,K,3", "true accelerometer Markov bias [m/s^2]"),
    "truth_clock_bias_s": ("U,E", "true receiver clock bias [s]"),
    "truth_clock_drift_s_per_s": ("U,E", "true receiver clock drift [s/s]"),
    "truth_range_m": ("W,M", "true host<->wingman distance [m]"),
    "truth_uwb_nlos_error_m": ("W,M", "NLOS part of the range error [m] (0 where LOS)"),
    "truth_uwb_nlos": ("W,M", "true NLOS mask (bool); only the 'oracle' handling reads it"),
    "truth_uwb_clock_drift_ratio": ("W", "true SDS-TWR clock-drift ratio k of each link [-]"),
    "truth_gnss_pr_error_m": ("U,E,S", "pseudorange error [m]: gnss_pr_m minus the true range"
                              " and receiver clock term; NaN where not tracked (optional)"),
}
"""The truth arrays of a dataset (every name starts with ``truth_``): name -> (shape, doc)."""

OPTIONAL_TRUTH_ARRAYS = ("truth_gnss_pr_error_m",)
"""Truth arrays a dataset with truth may lack (files written before they existed)."""


def nominal_rate_hz(t_s) -> float:
    """Nominal rate [Hz] of an epoch series: its median step, rounded to 1 uHz (NaN for fewer
    than two epochs)."""
    t_s = np.asarray(t_s, dtype=float)
    if t_s.size < 2:
        return float("nan")
    return round(1.0 / float(np.median(np.diff(t_s))), 6)


@dataclass(frozen=True)
class SensorSpec:
    """Noise description of the swarm's sensors and of the initial solution (SI units).

    One value per dataset (every UAV carries the same sensor models). Field meanings: see
    :data:`SPEC_FIELDS`. Estimators take their measurement and process noise from here.
    """

    imu_rate_hz: float
    imu_gyro_arw_rpsd: float
    imu_accel_vrw_rpsd: float
    imu_gyro_bias_sd_radps: float
    imu_gyro_markov_sd_radps: float
    imu_gyro_markov_tau_s: float
    imu_accel_markov_sd_mps2: float
    imu_accel_markov_tau_s: float
    gnss_pr_sd_m: float
    gnss_prr_sd_mps: float
    clock_bias_rpsd: float
    clock_drift_rpsd: float
    uwb_range_sd_m: float
    init_pos_sd_m: float
    init_vel_sd_mps: float
    init_att_sd_rad: tuple[float, float, float]
    init_clock_bias_sd_s: float
    init_clock_drift_sd_s_per_s: float

    @classmethod
    def from_scenario(cls, s: Scenario) -> SensorSpec:
        """The sensor description a simulation of scenario ``s`` draws its errors with."""
        imu, gnss, ini = s.imu, s.gnss, s.init
        return cls(
            imu_rate_hz=float(imu.rate_hz),
            imu_gyro_arw_rpsd=imu.gyro_arw_rpsd,
            imu_accel_vrw_rpsd=imu.accel_vrw_rpsd,
            imu_gyro_bias_sd_radps=imu.gyro_bias_sd_rad_s,
            imu_gyro_markov_sd_radps=imu.gyro_markov_sd_rad_s,
            imu_gyro_markov_tau_s=float(imu.gyro_markov_tau_s),
            imu_accel_markov_sd_mps2=imu.accel_markov_sd_m_s2,
            imu_accel_markov_tau_s=float(imu.accel_markov_tau_s),
            gnss_pr_sd_m=float(gnss.pr_sigma_m),
            gnss_prr_sd_mps=float(gnss.prr_sigma_mps),
            clock_bias_rpsd=gnss.clock_bias_rpsd,
            clock_drift_rpsd=gnss.clock_drift_rpsd,
            uwb_range_sd_m=float(s.uwb.sigma_m),
            init_pos_sd_m=float(ini.pos_sd_m),
            init_vel_sd_mps=float(ini.vel_sd_mps),
            init_att_sd_rad=tuple(float(a) for a in ini.att_sd_rad),
            init_clock_bias_sd_s=float(gnss.clock_bias_init_sd_s),
            init_clock_drift_sd_s_per_s=float(gnss.clock_drift_init_sd),
        )

    def as_arrays(self) -> dict[str, np.ndarray]:
        """``{"spec_<field>": array}`` for the ``.npz`` file."""
        return {f"spec_{f.name}": np.asarray(getattr(self, f.name), dtype=float)
                for f in fields(self)}


@dataclass(frozen=True)
class Truth:
    """Ground truth of a dataset (what a real log does not have); see :data:`TRUTH_ARRAYS`.

    Field ``x`` is the file array ``truth_x``.
    """

    gyro_radps: np.ndarray
    accel_mps2: np.ndarray
    ecef_m: np.ndarray
    lla: np.ndarray
    vel_enu_mps: np.ndarray
    quat_nb: np.ndarray
    gyro_bias_radps: np.ndarray
    accel_bias_mps2: np.ndarray
    clock_bias_s: np.ndarray
    clock_drift_s_per_s: np.ndarray
    range_m: np.ndarray
    uwb_nlos_error_m: np.ndarray
    uwb_nlos: np.ndarray
    uwb_clock_drift_ratio: np.ndarray
    gnss_pr_error_m: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        """``{"truth_<field>": array}`` for the ``.npz`` file (optional fields that are None
        left out)."""
        return {f"truth_{f.name}": getattr(self, f.name) for f in fields(self)
                if getattr(self, f.name) is not None}
