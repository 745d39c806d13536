"""The ``.npz`` file of a swarm dataset: atomic write, checked load, conversion of old files.

Layout (``format_version`` 2): the arrays of
:data:`~fgnav.measurements.dataset.MEASUREMENT_ARRAYS` under their names, the
:class:`~fgnav.measurements.dataset.SensorSpec` as ``spec_<field>`` scalars, the truth arrays
``truth_*`` when the dataset has truth, ``scenario_toml`` (the simulator's resolved scenario)
when it was simulated, and ``format_version``. Files hold no pickled objects, so
``numpy.load(path, allow_pickle=False)`` reads them. Files written before ``format_version``
existed (version 1: unit-less array names, the sensor description only in the scenario) are
converted on load by :func:`convert_v1`.
"""

from __future__ import annotations

import os
import tomllib
import zipfile
from dataclasses import fields
from pathlib import Path

import numpy as np

from fgnav.atomic import atomic_write
from fgnav.errors import ConfigError, DataError
from fgnav.measurements.contract import (
    FORMAT_VERSION,
    MEASUREMENT_ARRAYS,
    OPTIONAL_TRUTH_ARRAYS,
    TRUTH_ARRAYS,
    SensorSpec,
    Truth,
)
from fgnav.measurements.dataset import Dataset
from fgnav.scenario import Scenario, scenario_from_dict, scenario_to_toml

__all__ = ["save_dataset", "load_dataset", "convert_v1", "V1_NAMES", "npz_path"]

V1_NAMES: dict[str, str] = {
    "t_imu": "t_imu_s",
    "imu_gyro": "imu_gyro_radps",
    "imu_accel": "imu_accel_mps2",
    "truth_gyro": "truth_gyro_radps",
    "truth_accel": "truth_accel_mps2",
    "truth_ecef": "truth_ecef_m",
    "truth_lla": "truth_lla",
    "truth_vel_enu": "truth_vel_enu_mps",
    "truth_quat_nb": "truth_quat_nb",
    "truth_gyro_bias": "truth_gyro_bias_radps",
    "truth_accel_bias": "truth_accel_bias_mps2",
    "t_gnss": "t_gnss_s",
    "gnss_sat_ecef": "gnss_sat_ecef_m",
    "gnss_sat_vel_ecef": "gnss_sat_vel_ecef_mps",
    "gnss_pr": "gnss_pr_m",
    "gnss_prr": "gnss_prr_mps",
    "truth_clock_bias_s": "truth_clock_bias_s",
    "truth_clock_drift": "truth_clock_drift_s_per_s",
    "t_uwb": "t_uwb_s",
    "uwb_range": "uwb_range_m",
    "truth_range": "truth_range_m",
    "uwb_nlos_error": "truth_uwb_nlos_error_m",
    "uwb_nlos": "truth_uwb_nlos",
    "uwb_clock_drift_ratio": "truth_uwb_clock_drift_ratio",
    "origin_lla": "origin_lla",
    "init_lla": "init_lla",
    "init_vel_enu": "init_vel_enu_mps",
    "init_quat_nb": "init_quat_nb",
    "init_clock_bias_s": "init_clock_bias_s",
    "init_clock_drift": "init_clock_drift_s_per_s",
}
"""Version-1 array name -> version-2 name."""


def npz_path(path: str | os.PathLike) -> Path:
    """``path`` with ``.npz`` appended when it has another (or no) suffix."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(path.suffix + ".npz") if path.suffix else path.with_suffix(".npz")
    return path


def save_dataset(ds: Dataset, path: str | os.PathLike) -> Path:
    """Write ``ds`` to ``path`` (``.npz`` appended if missing) atomically; returns the path."""
    path = npz_path(path)
    payload = dict(ds.measurements())
    payload.update(ds.spec.as_arrays())
    if ds.truth is not None:
        payload.update(ds.truth.arrays())
    if ds.scenario is not None:
        payload["scenario_toml"] = np.array(scenario_to_toml(ds.scenario))
    payload["format_version"] = np.array(FORMAT_VERSION)
    return atomic_write(path, lambda fh: np.savez(fh, **payload), binary=True)


def convert_v1(data: dict[str, np.ndarray], scenario: Scenario) -> dict[str, np.ndarray]:
    """Arrays of a version-1 file -> version-2 arrays (renamed; spec from the scenario)."""
    out = {V1_NAMES.get(k, k): v for k, v in data.items()}
    out.update(SensorSpec.from_scenario(scenario).as_arrays())
    return out


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if path.is_dir():
        raise DataError(f"cannot read dataset '{path}': it is a folder, not a .npz file")
    if not path.is_file():
        raise DataError(f"cannot read dataset '{path}': no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise DataError(f"'{path}' is a single .npy array, not an fgnav dataset (.npz)")
            return {k: z[k] for k in z.files}
    except DataError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        # numpy suggests allow_pickle for any file it cannot parse; that is never the fix here.
        reason = "not a .npz archive" if "pickle" in str(exc) else str(exc)
        raise DataError(f"cannot read dataset '{path}': {reason} (truncated or not a dataset"
                        " file?)") from None


def _scenario(path: Path, data: dict) -> Scenario | None:
    if "scenario_toml" not in data:
        return None
    raw = data.pop("scenario_toml")
    if raw.dtype.kind != "U" or raw.ndim != 0:
        raise DataError(f"'{path}': 'scenario_toml' must be a text scalar, got dtype"
                        f" {raw.dtype} shape {raw.shape}")
    try:
        return scenario_from_dict(tomllib.loads(str(raw)))
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"'{path}': 'scenario_toml' is not valid TOML: {exc}") from None
    except ConfigError as exc:
        raise DataError(f"'{path}': embedded scenario is invalid: {exc}") from None


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Load and check a dataset file (any format version).

    Raises
    ------
    DataError
        The file is unreadable, not a dataset, or violates the contract
        (:mod:`fgnav.measurements.checks`); the message names the array.
    """
    path = Path(path)
    data = _read_npz(path)
    scenario = _scenario(path, data)
    if "format_version" in data:
        version = data.pop("format_version")
        if version.shape != () or version.dtype.kind not in "iu" or int(version) != 2:
            raise DataError(f"'{path}': unsupported format_version {version!r} (this fgnav reads"
                            f" version 1 and {FORMAT_VERSION})")
    else:
        if scenario is None:
            raise DataError(f"'{path}' has neither 'format_version' nor 'scenario_toml': not an"
                            " fgnav dataset")
        data = convert_v1(data, scenario)
    spec_kw = {}
    for f in fields(SensorSpec):
        key = f"spec_{f.name}"
        if key not in data:
            raise DataError(f"dataset '{path}' is missing '{key}' (sensor description)")
        a = data.pop(key)
        if a.dtype.kind != "f":
            raise DataError(f"'{key}' has dtype {a.dtype}, expected float64")
        want = (3,) if f.name == "init_att_sd_rad" else ()
        if a.shape != want:
            raise DataError(f"'{key}' has shape {a.shape}, expected {want or 'a scalar ()'}")
        spec_kw[f.name] = tuple(float(x) for x in a) if a.ndim == 1 else float(a)
    missing = [n for n in MEASUREMENT_ARRAYS if n not in data]
    if missing:
        raise DataError(f"dataset '{path}' is missing array '{missing[0]}'")
    meas = {n: data.pop(n) for n in MEASUREMENT_ARRAYS}
    truth = None
    present = [n for n in TRUTH_ARRAYS if n in data]
    if present:
        absent = [n for n in TRUTH_ARRAYS if n not in data and n not in OPTIONAL_TRUTH_ARRAYS]
        if absent:
            raise DataError(f"dataset '{path}' has some truth arrays but not '{absent[0]}'"
                            " (truth is all or nothing)")
        truth = Truth(**{n.removeprefix("truth_"): data.pop(n) for n in present})
    if data:
        raise DataError(f"dataset '{path}' holds unknown array '{sorted(data)[0]}'")
    try:
        spec = SensorSpec(**spec_kw)
    except TypeError as exc:
        raise DataError(f"'{path}': bad sensor description: {exc}") from None
    return Dataset(**meas, spec=spec, truth=truth, scenario=scenario)
