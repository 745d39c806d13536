"""Validation of a :class:`~fgnav.measurements.dataset.Dataset`: one pass, at construction.

Every rule raises :class:`fgnav.errors.DataError` naming the array (or spec field) and the rule:

* dtype: float64 for every numeric array, bool for the NLOS mask;
* shapes: the symbols of the contract (``U, W, K, E, S, M``) agree across arrays, ``U = W + 1``;
* time: ``t_imu_s`` finite, strictly increasing and uniform (to 1e-6 relative); ``t_gnss_s`` and
  ``t_uwb_s`` finite, strictly increasing, inside the IMU span and on IMU samples (to 1 us);
* finite where required: IMU samples, initial solution, origin; satellite states wherever a
  pseudorange exists; measurements are finite or NaN (never inf);
* physical ranges: UWB ranges > 0, latitudes within +-90 deg, unit attitude quaternions,
  non-negative noise sigmas and positive correlation times / rates.
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from fgnav.errors import DataError
from fgnav.measurements.contract import (
    MEASUREMENT_ARRAYS,
    OPTIONAL_TRUTH_ARRAYS,
    TRUTH_ARRAYS,
    SensorSpec,
    nominal_rate_hz,
)

__all__ = ["check_dataset", "check_shapes", "check_provenance"]

_TIME_TOL_S = 1e-6  # 1 us: sensor epochs are matched to IMU samples by index, never by float


def check_shapes(arrays: dict[str, np.ndarray], spec: dict[str, tuple[str, str]],
                 sizes: dict[str, int] | None = None) -> dict[str, int]:
    """Check ``arrays`` against the shape symbols of ``spec``; returns the symbol sizes."""
    sizes = {} if sizes is None else sizes
    for name, (shape, _) in spec.items():
        if name not in arrays:
            raise DataError(f"dataset is missing array '{name}'")
        a = arrays[name]
        if not isinstance(a, np.ndarray):
            raise DataError(f"array '{name}' is a {type(a).__name__}, expected a numpy array")
        syms = shape.split(",")
        if a.ndim != len(syms):
            raise DataError(f"array '{name}' has {a.ndim} dims, expected ({shape})")
        for sym, n in zip(syms, a.shape, strict=True):
            if sym.isdigit():
                if int(sym) != n:
                    raise DataError(f"array '{name}' has shape {a.shape}, expected ({shape})")
                continue
            if sizes.setdefault(sym, n) != n:
                raise DataError(
                    f"array '{name}' has {sym} = {n}, other arrays have {sym} = {sizes[sym]}"
                )
    if "U" in sizes and "W" in sizes and sizes["U"] != sizes["W"] + 1:
        raise DataError(f"U = {sizes['U']} UAVs but W = {sizes['W']} wingmen (need U = W + 1)")
    return sizes


def _dtype(name: str, a: np.ndarray, want=np.float64) -> None:
    if a.dtype != want:
        raise DataError(f"array '{name}' has dtype {a.dtype}, expected {np.dtype(want).name}")


def _finite(name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise DataError(f"array '{name}' has {int(bad.sum())} non-finite values (first at index"
                        f" {idx})")


def _no_inf(name: str, a: np.ndarray) -> None:
    if np.isinf(a).any():
        raise DataError(f"array '{name}' holds inf (use NaN for a missing measurement)")


def _times(name: str, t: np.ndarray, need: int = 1) -> None:
    _finite(name, t)
    if t.size < need:
        raise DataError(f"array '{name}' needs at least {need} samples, has {t.size}")
    if t.size > 1 and not np.all(np.diff(t) > 0.0):
        k = int(np.argmax(~(np.diff(t) > 0.0)))
        raise DataError(f"array '{name}' is not strictly increasing (sample {k + 1}:"
                        f" {t[k + 1]!r} s after {t[k]!r} s)")


def _on_imu_samples(name: str, t: np.ndarray, t_imu: np.ndarray, dt: float) -> None:
    if t.size == 0:
        return
    if t[0] < t_imu[0] - _TIME_TOL_S or t[-1] > t_imu[-1] + _TIME_TOL_S:
        raise DataError(f"array '{name}' spans {t[0]:g}..{t[-1]:g} s, outside the IMU samples"
                        f" ({t_imu[0]:g}..{t_imu[-1]:g} s)")
    idx = np.rint((t - t_imu[0]) / dt).astype(np.int64)
    off = np.abs(t_imu[np.clip(idx, 0, t_imu.size - 1)] - t)
    if np.any(off > _TIME_TOL_S):
        k = int(np.argmax(off > _TIME_TOL_S))
        raise DataError(f"array '{name}': epoch {k} at {t[k]!r} s is not on an IMU sample"
                        f" (off by {off[k]:.3g} s)")


def _check_spec(spec) -> None:
    for f in fields(spec):
        v = np.asarray(getattr(spec, f.name), dtype=float)
        key = f"spec_{f.name}"
        if f.name == "init_att_sd_rad" and v.shape != (3,):
            raise DataError(f"'{key}' must hold 3 values, has shape {v.shape}")
        if not np.all(np.isfinite(v)) or np.any(v < 0.0):
            raise DataError(f"'{key}' must be finite and >= 0, got {getattr(spec, f.name)!r}")
        if (f.name.endswith("_tau_s") or f.name.endswith("_rate_hz")) and not np.all(v > 0.0):
            raise DataError(f"'{key}' must be > 0, got {getattr(spec, f.name)!r}")


def check_dataset(ds) -> None:
    """Validate a :class:`~fgnav.measurements.dataset.Dataset` (rules: module docstring)."""
    arrays = ds.measurements()
    sizes = check_shapes(arrays, MEASUREMENT_ARRAYS)
    for name, a in arrays.items():
        _dtype(name, a)
    if not isinstance(ds.spec, SensorSpec):
        raise DataError(f"dataset 'spec' must be a SensorSpec, got {type(ds.spec).__name__}")
    _check_spec(ds.spec)

    t_imu = ds.t_imu_s
    _times("t_imu_s", t_imu, need=2)
    steps = np.diff(t_imu)
    dt = float(steps[0])
    if np.any(np.abs(steps - dt) > 1e-6 * dt + 1e-9):
        k = int(np.argmax(np.abs(steps - dt) > 1e-6 * dt + 1e-9))
        raise DataError(f"array 't_imu_s' is not uniformly sampled (step {k}: {steps[k]!r} s,"
                        f" first step {dt!r} s)")
    if abs(1.0 / dt - ds.spec.imu_rate_hz) > 1e-6 * ds.spec.imu_rate_hz:
        raise DataError(f"'spec_imu_rate_hz' = {ds.spec.imu_rate_hz:g} Hz but 't_imu_s' is"
                        f" sampled at {1.0 / dt:g} Hz")
    for name in ("t_gnss_s", "t_uwb_s"):
        _times(name, arrays[name], need=0)
        _on_imu_samples(name, arrays[name], t_imu, dt)

    for name in ("imu_gyro_radps", "imu_accel_mps2", "origin_lla", "init_lla",
                 "init_vel_enu_mps", "init_quat_nb", "init_clock_bias_s",
                 "init_clock_drift_s_per_s"):
        _finite(name, arrays[name])
    for name in ("gnss_pr_m", "gnss_prr_mps", "uwb_range_m", "gnss_sat_ecef_m",
                 "gnss_sat_vel_ecef_mps"):
        _no_inf(name, arrays[name])
    tracked = np.isfinite(ds.gnss_pr_m).any(axis=0)  # (E, S)
    for name in ("gnss_sat_ecef_m", "gnss_sat_vel_ecef_mps"):
        if not np.isfinite(arrays[name][tracked]).all():
            raise DataError(f"array '{name}' is not finite for some tracked satellite")
    r_sat = np.linalg.norm(ds.gnss_sat_ecef_m[tracked], axis=-1)
    if r_sat.size and (r_sat.min() < 6.4e6 or r_sat.max() > 1e8):
        raise DataError(f"array 'gnss_sat_ecef_m': satellite distances from the earth's centre"
                        f" {r_sat.min():.3g}..{r_sat.max():.3g} m are not those of satellites")
    rng = ds.uwb_range_m[np.isfinite(ds.uwb_range_m)]
    if rng.size and rng.min() <= 0.0:
        raise DataError(f"array 'uwb_range_m' holds a range <= 0 ({rng.min():g} m)")
    for name in ("origin_lla", "init_lla"):
        lat = arrays[name][..., 0]
        if np.any(np.abs(lat) > math.pi / 2):
            raise DataError(f"array '{name}': latitude outside +-pi/2 rad (it is in radians)")
    qn = np.linalg.norm(ds.init_quat_nb, axis=-1)
    if np.any(np.abs(qn - 1.0) > 1e-6):
        raise DataError("array 'init_quat_nb' holds a quaternion that is not of unit norm")

    if ds.truth is not None:
        t_arrays = ds.truth.arrays()
        required = {n: v for n, v in TRUTH_ARRAYS.items()
                    if n in t_arrays or n not in OPTIONAL_TRUTH_ARRAYS}
        check_shapes(t_arrays, required, dict(sizes))
        for name, a in t_arrays.items():
            _dtype(name, a, np.bool_ if name == "truth_uwb_nlos" else np.float64)


def check_provenance(ds) -> None:
    """The simulator's scenario stored with a dataset agrees with what its arrays show.

    Refuses (:class:`DataError` naming the scenario key and the array) a scenario whose swarm
    size, IMU / GNSS / UWB rates, duration or visible-satellite counts contradict the arrays:
    reports take these from the scenario (e.g. the thesis table of the host's satellite count).
    """
    s = ds.scenario
    if s is None:
        return

    def differ(a: float, b: float) -> bool:
        return np.isfinite(a) and abs(a - b) > 1e-6 * max(abs(b), 1.0)

    problems = []
    if s.n_uavs != ds.n_uavs:
        problems.append(f"swarm.wingmen = {s.swarm.wingmen} but the arrays hold"
                        f" {ds.n_wingmen} wingmen")
    imu_hz = nominal_rate_hz(ds.t_imu_s)
    if differ(ds.spec.imu_rate_hz, s.imu.rate_hz) or differ(imu_hz, s.imu.rate_hz):
        problems.append(f"imu.rate_hz = {s.imu.rate_hz:g} but 't_imu_s' is sampled at"
                        f" {imu_hz:g} Hz")
    if differ(ds.gnss_rate_hz, s.gnss.rate_hz):
        problems.append(f"gnss.rate_hz = {s.gnss.rate_hz:g} but 't_gnss_s' is at"
                        f" {ds.gnss_rate_hz:g} Hz")
    if differ(ds.uwb_rate_hz, s.uwb.rate_hz):
        problems.append(f"uwb.rate_hz = {s.uwb.rate_hz:g} but 't_uwb_s' is at"
                        f" {ds.uwb_rate_hz:g} Hz")
    span = float(ds.t_imu_s[-1] - ds.t_imu_s[0])
    if abs(span - s.duration_s) > 1.5 / s.imu.rate_hz:
        problems.append(f"duration_s = {s.duration_s:g} but the IMU samples span {span:g} s")
    tracked = np.isfinite(ds.gnss_pr_m).sum(axis=-1)  # (U, E)
    if tracked.size:
        if tracked[0].max() > s.gnss.host_visible:
            problems.append(f"gnss.host_visible = {s.gnss.host_visible} but the host tracks up"
                            f" to {tracked[0].max()} satellites in 'gnss_pr_m'")
        if ds.n_wingmen and tracked[1:].max() > s.gnss.wingman_visible:
            problems.append(f"gnss.wingman_visible = {s.gnss.wingman_visible} but a wingman"
                            f" tracks up to {tracked[1:].max()} satellites in 'gnss_pr_m'")
    if problems:
        raise DataError("the dataset's embedded scenario contradicts its arrays: "
                        + "; ".join(problems))
