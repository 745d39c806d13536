"""Sensor noise description the graphs are built with, read from a dataset in one place.

:func:`sensor_settings` is the only function of :mod:`fgnav.graph` that reads where a dataset's
sensor noise comes from; every factor builder takes the :class:`GraphSensorSettings` it returns.
"""

from __future__ import annotations

from dataclasses import dataclass

from fgnav.measurements import Dataset

__all__ = ["GraphSensorSettings", "sensor_settings"]


@dataclass(frozen=True)
class GraphSensorSettings:
    """Noise of the sensors and of the initial solution, SI units.

    Attributes
    ----------
    gyro_arw_rpsd : float
        Gyro white-noise root PSD [rad/s/sqrt(Hz)] (angle random walk in rad/sqrt(s)).
    accel_vrw_rpsd : float
        Accelerometer white-noise root PSD [m/s^2/sqrt(Hz)] (velocity random walk).
    gyro_bias_sd_rad_s : float
        Gyro constant drift, 1-sigma per axis [rad/s].
    gyro_markov_sd_rad_s, gyro_markov_tau_s : float
        Gyro first-order Gauss-Markov drift: steady-state 1-sigma [rad/s], correlation time [s].
    accel_markov_sd_m_s2, accel_markov_tau_s : float
        Accelerometer first-order Gauss-Markov bias: steady-state 1-sigma [m/s^2], correlation
        time [s].
    gnss_rate_hz : float
        GNSS epoch rate [Hz].
    pr_sigma_m : float
        Pseudorange white noise, 1-sigma [m].
    prr_sigma_mps : float
        Pseudorange-rate white noise, 1-sigma [m/s].
    clock_bias_rpsd : float
        Receiver clock-bias random-walk root PSD [s/sqrt(s)] (S_f = h0 / 2).
    clock_drift_rpsd : float
        Receiver clock-drift random-walk root PSD [(s/s)/sqrt(s)] (S_g = 2 pi^2 h_-2).
    clock_bias_init_sd_s : float
        1-sigma of the initial clock bias [s].
    clock_drift_init_sd_s_per_s : float
        1-sigma of the initial clock drift [s/s].
    uwb_rate_hz : float
        UWB ranging rate per link [Hz].
    uwb_sigma_m : float
        LOS UWB range white noise, 1-sigma [m].
    init_pos_sd_m : float
        1-sigma of the initial position per ENU axis [m].
    init_vel_sd_mps : float
        1-sigma of the initial velocity per ENU axis [m/s].
    init_att_sd_rad : tuple of 3 float
        1-sigma of the initial attitude (E, N, U tilt) [rad].
    """

    gyro_arw_rpsd: float
    accel_vrw_rpsd: float
    gyro_bias_sd_rad_s: float
    gyro_markov_sd_rad_s: float
    gyro_markov_tau_s: float
    accel_markov_sd_m_s2: float
    accel_markov_tau_s: float
    gnss_rate_hz: float
    pr_sigma_m: float
    prr_sigma_mps: float
    clock_bias_rpsd: float
    clock_drift_rpsd: float
    clock_bias_init_sd_s: float
    clock_drift_init_sd_s_per_s: float
    uwb_rate_hz: float
    uwb_sigma_m: float
    init_pos_sd_m: float
    init_vel_sd_mps: float
    init_att_sd_rad: tuple[float, float, float]


def sensor_settings(ds: Dataset) -> GraphSensorSettings:
    """The sensor noise of ``ds`` (its :class:`~fgnav.measurements.SensorSpec`) and the
    nominal GNSS / UWB rates of its epochs."""
    spec = ds.spec
    return GraphSensorSettings(
        gyro_arw_rpsd=spec.imu_gyro_arw_rpsd,
        accel_vrw_rpsd=spec.imu_accel_vrw_rpsd,
        gyro_bias_sd_rad_s=spec.imu_gyro_bias_sd_radps,
        gyro_markov_sd_rad_s=spec.imu_gyro_markov_sd_radps,
        gyro_markov_tau_s=spec.imu_gyro_markov_tau_s,
        accel_markov_sd_m_s2=spec.imu_accel_markov_sd_mps2,
        accel_markov_tau_s=spec.imu_accel_markov_tau_s,
        gnss_rate_hz=ds.gnss_rate_hz,
        pr_sigma_m=spec.gnss_pr_sd_m,
        prr_sigma_mps=spec.gnss_prr_sd_mps,
        clock_bias_rpsd=spec.clock_bias_rpsd,
        clock_drift_rpsd=spec.clock_drift_rpsd,
        clock_bias_init_sd_s=spec.init_clock_bias_sd_s,
        clock_drift_init_sd_s_per_s=spec.init_clock_drift_sd_s_per_s,
        uwb_rate_hz=ds.uwb_rate_hz,
        uwb_sigma_m=spec.uwb_range_sd_m,
        init_pos_sd_m=spec.init_pos_sd_m,
        init_vel_sd_mps=spec.init_vel_sd_mps,
        init_att_sd_rad=tuple(spec.init_att_sd_rad),
    )
