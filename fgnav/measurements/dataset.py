"""The swarm dataset contract: measurements with their noise description, and optional truth.

A :class:`Dataset` is what a receiver log of the swarm would hold: IMU samples, GNSS pseudoranges
and rates with the satellite states, UWB ranges, the initial navigation solution and the
:class:`SensorSpec` (noise description of each sensor, from a datasheet or the simulator). Its
:attr:`Dataset.truth` (a :class:`Truth`) holds every array a real log would not have; it is
``None`` for a log without ground truth, and only scoring (and the labelled ``oracle`` NLOS
handling) reads it. :attr:`Dataset.scenario` is the simulator's configuration when the data was
simulated (provenance for reports), else ``None``; estimators never read it.

Index conventions: UAV 0 is the host, UAVs 1..W the wingmen (``U = 1 + W``); the UWB arrays are
indexed by wingman (row ``i`` is the link host <-> UAV ``i + 1``). Time is seconds since the
start of the run. ``K`` IMU samples, ``E`` GNSS epochs, ``S`` satellites, ``M`` UWB epochs.
Every array, its shape, unit and frame is listed in :data:`MEASUREMENT_ARRAYS`,
:data:`SPEC_FIELDS` and :data:`TRUTH_ARRAYS` (and in ``docs/dataset.md``).

Construction validates everything (:func:`fgnav.measurements.checks.check_dataset`): dtypes,
shapes, strictly increasing finite times, epochs on IMU samples, finite values where required,
physical ranges. A violation raises :class:`fgnav.errors.DataError` naming the array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgnav.errors import DataError
from fgnav.measurements.checks import check_dataset, check_provenance
from fgnav.measurements.contract import (
    FORMAT_VERSION,
    MEASUREMENT_ARRAYS,
    SPEC_FIELDS,
    TRUTH_ARRAYS,
    SensorSpec,
    Truth,
    nominal_rate_hz,
)
from fgnav.scenario import Scenario

__all__ = [
    "Dataset",
    "SensorSpec",
    "Truth",
    "MEASUREMENT_ARRAYS",
    "SPEC_FIELDS",
    "TRUTH_ARRAYS",
    "FORMAT_VERSION",
]

@dataclass(frozen=True)
class Dataset:
    """Measurements of one swarm run, their :class:`SensorSpec`, optional :class:`Truth`.

    Attributes: the arrays of :data:`MEASUREMENT_ARRAYS` (same names), ``spec``, ``truth``
    (``None`` without ground truth) and ``scenario`` (the simulator's configuration, or
    ``None``; provenance only).
    """

    t_imu_s: np.ndarray
    imu_gyro_radps: np.ndarray
    imu_accel_mps2: np.ndarray
    t_gnss_s: np.ndarray
    gnss_sat_ecef_m: np.ndarray
    gnss_sat_vel_ecef_mps: np.ndarray
    gnss_pr_m: np.ndarray
    gnss_prr_mps: np.ndarray
    t_uwb_s: np.ndarray
    uwb_range_m: np.ndarray
    origin_lla: np.ndarray
    init_lla: np.ndarray
    init_vel_enu_mps: np.ndarray
    init_quat_nb: np.ndarray
    init_clock_bias_s: np.ndarray
    init_clock_drift_s_per_s: np.ndarray
    spec: SensorSpec
    truth: Truth | None = None
    scenario: Scenario | None = None

    def __post_init__(self):
        check_dataset(self)
        check_provenance(self)

    # --- sizes and index maps ---------------------------------------------------------------
    @property
    def n_uavs(self) -> int:
        return self.imu_gyro_radps.shape[0]

    @property
    def n_wingmen(self) -> int:
        return self.n_uavs - 1

    @property
    def dt_imu(self) -> float:
        """IMU interval [s]."""
        return float(self.t_imu_s[1] - self.t_imu_s[0])

    @property
    def gnss_imu_index(self) -> np.ndarray:
        """IMU sample index of each GNSS epoch, shape (E,) (epochs fall on IMU samples)."""
        return np.rint((self.t_gnss_s - self.t_imu_s[0]) / self.dt_imu).astype(np.int64)

    @property
    def uwb_imu_index(self) -> np.ndarray:
        """IMU sample index of each UWB epoch, shape (M,)."""
        return np.rint((self.t_uwb_s - self.t_imu_s[0]) / self.dt_imu).astype(np.int64)

    @property
    def gnss_rate_hz(self) -> float:
        """Nominal GNSS epoch rate [Hz] (:func:`~fgnav.measurements.contract.nominal_rate_hz`)."""
        return nominal_rate_hz(self.t_gnss_s)

    @property
    def uwb_rate_hz(self) -> float:
        """Nominal UWB epoch rate [Hz]."""
        return nominal_rate_hz(self.t_uwb_s)

    @property
    def gnss_visible(self) -> np.ndarray:
        """Tracked-satellite mask (U, E, S): where a pseudorange exists."""
        return np.isfinite(self.gnss_pr_m)

    @property
    def has_truth(self) -> bool:
        return self.truth is not None

    def measurements(self) -> dict[str, np.ndarray]:
        """The measurement arrays, ``{name: array}`` (:data:`MEASUREMENT_ARRAYS`)."""
        return {n: getattr(self, n) for n in MEASUREMENT_ARRAYS}

    def without_truth(self) -> Dataset:
        """The same measurements with no truth and no simulator provenance (a real log's view)."""
        return Dataset(**self.measurements(), spec=self.spec)

    def require_truth(self, what: str) -> Truth:
        """The truth, or a :class:`~fgnav.errors.DataError` saying ``what`` needs it."""
        if self.truth is None:
            raise DataError(f"{what} needs ground truth, and this dataset has none")
        return self.truth
