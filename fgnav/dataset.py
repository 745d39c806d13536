"""The dataset contract: one ``.npz`` file holding truth and measurements of a swarm run.

Index conventions: UAV 0 is the host, UAVs 1..W the wingmen (``U = 1 + W``); the UWB arrays are
indexed by wingman (row ``i`` is the link host <-> UAV ``i + 1``). Time is seconds since the
start of the run. ``K`` IMU samples, ``E`` GNSS epochs, ``S`` constellation satellites, ``M`` UWB
epochs. Every array, its shape, unit and frame is listed in :data:`ARRAYS` (and in
``docs/dataset.md``); :func:`load_dataset` checks them all.

Files are written atomically (temporary file in the target folder, then ``os.replace``) and hold
no pickled objects, so ``numpy.load(path, allow_pickle=False)`` reads them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from fgnav.atomic import atomic_write
from fgnav.scenario import Scenario, scenario_from_dict

__all__ = ["Dataset", "ARRAYS", "load_dataset", "save_dataset", "DatasetError"]

ARRAYS: dict[str, tuple[str, str]] = {
    # name: (shape, description with unit and frame)
    "t_imu": ("K", "IMU sample times [s]; sample k covers [t_imu[k], t_imu[k] + dt]"),
    "imu_gyro": ("U,K,3", "measured mean angular rate w_ib_b over each interval [rad/s], body RFU"),
    "imu_accel": ("U,K,3", "measured mean specific force f_ib_b over each interval [m/s^2], body"),
    "truth_gyro": ("U,K,3", "ideal (error-free) angular rate, same convention [rad/s]"),
    "truth_accel": ("U,K,3", "ideal (error-free) specific force [m/s^2]"),
    "truth_ecef": ("U,K,3", "true position at t_imu [m], ECEF"),
    "truth_lla": ("U,K,3", "true geodetic position at t_imu (lat [rad], lon [rad], h [m]), WGS84"),
    "truth_vel_enu": ("U,K,3", "true velocity w.r.t. the earth at t_imu [m/s], local ENU"),
    "truth_quat_nb": ("U,K,4", "true attitude body->ENU as unit quaternion (w, x, y, z)"),
    "truth_gyro_bias": ("U,K,3", "true total gyro bias (constant + Markov) [rad/s]"),
    "truth_accel_bias": ("U,K,3", "true accelerometer Markov bias [m/s^2]"),
    "t_gnss": ("E", "GNSS epoch times [s] (receiver time = true time)"),
    "gnss_sat_ecef": (
        "E,S,3",
        "satellite positions handed to the receiver [m], ECEF at reception; already corrected"
        " for signal travel time and earth rotation during travel",
    ),
    "gnss_sat_vel_ecef": ("E,S,3", "satellite velocities in the same frame [m/s]"),
    "gnss_pr": ("U,E,S", "pseudorange [m]; NaN where the satellite is not tracked"),
    "gnss_prr": ("U,E,S", "pseudorange rate [m/s]; NaN where not tracked"),
    "truth_clock_bias_s": ("U,E", "true receiver clock bias [s]"),
    "truth_clock_drift": ("U,E", "true receiver clock drift [s/s]"),
    "t_uwb": ("M", "UWB epoch times [s]; every link ranges at each epoch"),
    "uwb_range": ("W,M", "measured host<->wingman range [m]"),
    "truth_range": ("W,M", "true host<->wingman distance [m]"),
    "uwb_nlos_error": ("W,M", "NLOS part of the range error [m] (0 where LOS)"),
    "uwb_nlos": ("W,M", "true NLOS mask (bool); only the 'oracle' pipelines read it"),
    "uwb_clock_drift_ratio": ("W", "true SDS-TWR clock-drift ratio k of each link [-]"),
    "origin_lla": ("3", "scenario reference point (lat [rad], lon [rad], h [m])"),
    "init_lla": ("U,3", "initial navigation solution given to estimators: position (lat, lon, h)"),
    "init_vel_enu": ("U,3", "initial solution: ENU velocity [m/s]"),
    "init_quat_nb": ("U,4", "initial solution: attitude body->ENU (w, x, y, z)"),
    "init_clock_bias_s": ("U", "initial solution: receiver clock bias [s]"),
    "init_clock_drift": ("U", "initial solution: receiver clock drift [s/s]"),
}
"""Every array of the dataset: name -> (shape symbols, description)."""

# Arrays no estimator may read (truth). The oracle reads only `uwb_nlos`.
TRUTH_ARRAYS = frozenset(n for n in ARRAYS if n.startswith("truth_")) | {
    "uwb_nlos_error",
    "uwb_nlos",
    "uwb_clock_drift_ratio",
}


class DatasetError(ValueError):
    """A dataset file is missing arrays or has inconsistent shapes."""


@dataclass(frozen=True)
class Dataset:
    """Truth and measurements of one simulated swarm run (see :data:`ARRAYS`)."""

    scenario: Scenario
    t_imu: np.ndarray
    imu_gyro: np.ndarray
    imu_accel: np.ndarray
    truth_gyro: np.ndarray
    truth_accel: np.ndarray
    truth_ecef: np.ndarray
    truth_lla: np.ndarray
    truth_vel_enu: np.ndarray
    truth_quat_nb: np.ndarray
    truth_gyro_bias: np.ndarray
    truth_accel_bias: np.ndarray
    t_gnss: np.ndarray
    gnss_sat_ecef: np.ndarray
    gnss_sat_vel_ecef: np.ndarray
    gnss_pr: np.ndarray
    gnss_prr: np.ndarray
    truth_clock_bias_s: np.ndarray
    truth_clock_drift: np.ndarray
    t_uwb: np.ndarray
    uwb_range: np.ndarray
    truth_range: np.ndarray
    uwb_nlos_error: np.ndarray
    uwb_nlos: np.ndarray
    uwb_clock_drift_ratio: np.ndarray
    origin_lla: np.ndarray
    init_lla: np.ndarray
    init_vel_enu: np.ndarray
    init_quat_nb: np.ndarray
    init_clock_bias_s: np.ndarray
    init_clock_drift: np.ndarray

    def __post_init__(self):
        check_shapes({n: getattr(self, n) for n in ARRAYS})

    # --- sizes and index maps ---------------------------------------------------------------
    @property
    def n_uavs(self) -> int:
        return self.imu_gyro.shape[0]

    @property
    def n_wingmen(self) -> int:
        return self.n_uavs - 1

    @property
    def dt_imu(self) -> float:
        """IMU interval [s]."""
        return float(self.t_imu[1] - self.t_imu[0])

    @property
    def gnss_imu_index(self) -> np.ndarray:
        """IMU sample index of each GNSS epoch, shape (E,) (epochs fall on IMU samples)."""
        return np.rint(self.t_gnss / self.dt_imu).astype(np.int64)

    @property
    def uwb_imu_index(self) -> np.ndarray:
        """IMU sample index of each UWB epoch, shape (M,)."""
        return np.rint(self.t_uwb / self.dt_imu).astype(np.int64)

    @property
    def gnss_visible(self) -> np.ndarray:
        """Tracked-satellite mask (U, E, S): where a pseudorange exists."""
        return np.isfinite(self.gnss_pr)

    def arrays(self) -> dict[str, np.ndarray]:
        return {n: getattr(self, n) for n in ARRAYS}


def check_shapes(arrays: dict[str, np.ndarray]) -> None:
    """Raise :class:`DatasetError` unless every array of :data:`ARRAYS` is present and the
    shape symbols (K, U, W, E, S, M) agree across arrays."""
    sizes: dict[str, int] = {}
    for name, (shape, _) in ARRAYS.items():
        if name not in arrays:
            raise DatasetError(f"dataset is missing array '{name}'")
        a = np.asarray(arrays[name])
        syms = shape.split(",")
        if a.ndim != len(syms):
            raise DatasetError(f"array '{name}' has {a.ndim} dims, expected ({shape})")
        for sym, n in zip(syms, a.shape, strict=True):
            if sym.isdigit():
                if int(sym) != n:
                    raise DatasetError(f"array '{name}' has shape {a.shape}, expected ({shape})")
                continue
            if sizes.setdefault(sym, n) != n:
                raise DatasetError(
                    f"array '{name}' has {sym} = {n}, other arrays have {sym} = {sizes[sym]}"
                )
    if "U" in sizes and "W" in sizes and sizes["U"] != sizes["W"] + 1:
        raise DatasetError(f"U = {sizes['U']} UAVs but W = {sizes['W']} wingmen (need U = W + 1)")


def save_dataset(ds: Dataset, path: str | os.PathLike) -> Path:
    """Write ``ds`` to ``path`` (``.npz``) atomically; returns the final path."""
    from fgnav.scenario import scenario_to_toml

    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
    payload = ds.arrays()
    payload["scenario_toml"] = np.array(scenario_to_toml(ds.scenario))
    return atomic_write(path, lambda fh: np.savez(fh, **payload), binary=True)


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Load a dataset file written by :func:`save_dataset` (or ``fgnav simulate``), checking it.

    Raises
    ------
    DatasetError
        The file is not a dataset, misses arrays or has inconsistent shapes.
    """
    import tomllib

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise DatasetError(f"cannot read dataset '{path}': {exc}") from None
    if "scenario_toml" not in data:
        raise DatasetError(f"'{path}' has no 'scenario_toml': not an fgnav dataset")
    scenario = scenario_from_dict(tomllib.loads(str(data.pop("scenario_toml"))))
    check_shapes(data)
    kw = {f.name: data[f.name] for f in fields(Dataset) if f.name != "scenario"}
    return Dataset(scenario=scenario, **kw)
