"""Accuracy and consistency metrics: RMSE per axis (ECEF x/y/z and local E/N/U), 3D RMSE,
position NEES, NLOS detection scores and the accuracy of the ranges an NLOS processing fed.

All position metrics are evaluated on the GNSS epoch grid (1 Hz by default) after a warm-up
(default the first 60 s), the same samples for every pipeline, so tables compare like with like.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from fgnav import geodesy
from fgnav.measurements import Dataset
from fgnav.solution import Solution

__all__ = [
    "DEFAULT_WARMUP_S",
    "PositionMetrics",
    "position_metrics",
    "nlos_scores",
    "relative_metrics",
    "DetectionScores",
    "detection_scores",
    "evaluation_times",
    "position_errors",
]

DEFAULT_WARMUP_S = 60.0
"""Seconds excluded at the start of every run (filter convergence)."""

NEES_BOUNDS_95_3DOF = (float(chi2.ppf(0.025, 3)), float(chi2.ppf(0.975, 3)))
"""Two-sided 95% chi-square interval of a single 3-DoF NEES sample: (0.216, 9.35)."""


def evaluation_times(ds: Dataset, warmup_s: float = DEFAULT_WARMUP_S) -> np.ndarray:
    """The metric grid: GNSS epoch times at or after ``warmup_s``."""
    t = ds.t_gnss_s[ds.t_gnss_s - ds.t_imu_s[0] >= warmup_s - 1e-9]
    if t.size == 0:
        raise ValueError(f"no evaluation epochs: the run is shorter than the warm-up {warmup_s} s")
    return t


@dataclass(frozen=True)
class PositionMetrics:
    """Position accuracy of one UAV's solution (metres)."""

    rmse_ecef_m: dict
    rmse_enu_m: dict
    rmse_3d_m: float
    max_3d_m: float
    nees_pos_mean: float
    nees_pos_in_95: float
    n_epochs: int
    warmup_s: float

    def as_dict(self) -> dict:
        return {
            "rmse_ecef_m": self.rmse_ecef_m,
            "rmse_enu_m": self.rmse_enu_m,
            "rmse_3d_m": self.rmse_3d_m,
            "max_3d_m": self.max_3d_m,
            "nees_pos_mean": self.nees_pos_mean,
            "nees_pos_in_95": self.nees_pos_in_95,
            "n_epochs": self.n_epochs,
            "warmup_s": self.warmup_s,
        }


def position_errors(sol: Solution, ds: Dataset, t_eval) -> tuple[np.ndarray, np.ndarray]:
    """Position error (estimate - truth) in ECEF (N, 3) and the solution's covariance (N, 3, 3)."""
    rows = sol.at(t_eval)
    k = np.rint((np.asarray(t_eval) - ds.t_imu_s[0]) / ds.dt_imu).astype(np.int64)
    err = sol.ecef[rows] - ds.require_truth("scoring").ecef_m[sol.uav, k]
    return err, sol.cov_ecef[rows]


def position_metrics(sol: Solution, ds: Dataset, warmup_s: float = DEFAULT_WARMUP_S
                     ) -> PositionMetrics:
    """RMSE per ECEF and ENU axis, 3D RMSE and position NEES of ``sol`` against truth.

    The ENU axes are those of the local level at the scenario origin (the swarm stays within a
    few km of it, so this differs from the vehicle's own ENU by < 0.05 deg).
    NEES_k = e_k^T P_k^-1 e_k with the solution's ECEF position covariance (3 DoF; a consistent
    estimator has mean 3 and 95% of samples inside :data:`NEES_BOUNDS_95_3DOF`).
    """
    t_eval = evaluation_times(ds, warmup_s)
    err, cov = position_errors(sol, ds, t_eval)
    enu = err @ geodesy.R_en_from_lla(ds.origin_lla)
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    finite_cov = np.all(np.isfinite(cov), axis=(1, 2))
    if finite_cov.any():
        # Solve instead of inverting: covariances of a well-aided solution reach 1e-2 m^2 and
        # better, and the explicit inverse loses digits there.
        sol_e = np.linalg.solve(cov[finite_cov], err[finite_cov][..., None])[..., 0]
        nees = np.einsum("ni,ni->n", err[finite_cov], sol_e)
        lo, hi = NEES_BOUNDS_95_3DOF
        nees_mean = float(np.mean(nees))
        in95 = float(np.mean((nees >= lo) & (nees <= hi)))
    else:
        nees_mean = in95 = float("nan")
    d3 = np.linalg.norm(err, axis=-1)
    return PositionMetrics(
        rmse_ecef_m={"x": rms(err[:, 0]), "y": rms(err[:, 1]), "z": rms(err[:, 2])},
        rmse_enu_m={"e": rms(enu[:, 0]), "n": rms(enu[:, 1]), "u": rms(enu[:, 2])},
        rmse_3d_m=rms(d3),
        max_3d_m=float(d3.max()),
        nees_pos_mean=nees_mean,
        nees_pos_in_95=in95,
        n_epochs=int(t_eval.size),
        warmup_s=float(warmup_s),
    )


@dataclass(frozen=True)
class DetectionScores:
    """Per-sample NLOS detection scores against the true mask."""

    precision: float
    recall: float
    mean_delay_s: float
    missed_events: int
    n_events: int
    false_alarm_rate: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def detection_scores(flags, truth_mask, t_s) -> DetectionScores:
    """Precision, recall (per sample), mean detection delay (per event) of NLOS flags.

    Parameters
    ----------
    flags, truth_mask : array_like of bool, shape (W, M)
        Detected and true NLOS state per link and UWB epoch.
    t_s : array_like, shape (M,)
        UWB epoch times [s].

    Notes
    -----
    An event is a maximal run of true NLOS samples on one link; its delay is the time from its
    first sample to the first flagged sample inside it (events never flagged count as missed and
    are left out of the mean delay). ``false_alarm_rate`` is the fraction of LOS samples flagged.
    """
    f = np.asarray(flags, dtype=bool)
    m = np.asarray(truth_mask, dtype=bool)
    t = np.asarray(t_s, dtype=float)
    tp = np.sum(f & m)
    fp = np.sum(f & ~m)
    fn = np.sum(~f & m)
    precision = float(tp / (tp + fp)) if tp + fp else float("nan")
    recall = float(tp / (tp + fn)) if tp + fn else float("nan")
    delays, missed, n_events = [], 0, 0
    for w in range(m.shape[0]):
        edges = np.diff(np.concatenate([[0], m[w].astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            n_events += 1
            hit = np.flatnonzero(f[w, a:b])
            if hit.size:
                delays.append(t[a + hit[0]] - t[a])
            else:
                missed += 1
    n_los = np.sum(~m)
    return DetectionScores(
        precision=precision,
        recall=recall,
        mean_delay_s=float(np.mean(delays)) if delays else float("nan"),
        missed_events=int(missed),
        n_events=int(n_events),
        false_alarm_rate=float(fp / n_los) if n_los else float("nan"),
    )


def _rms(x) -> float | None:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x**2))) if x.size else None


def nlos_scores(ds: Dataset, record) -> dict:
    """Report keys of one NLOS processing (needs truth).

    ``nlos_detection``: :func:`detection_scores` of the record's flags against the true mask;
    ``distance_rmse_m``: RMSE of the ranges fed to the filter against the TRUE distance (per
    wingman, all samples and NLOS samples only, and the raw ranges' NLOS samples for scale);
    ``rwgh_solves_per_epoch``: subset solves (RWGH only); ``rwgh_epochs_rejected``: epochs whose
    ranges were all dropped (RWGH only).
    """
    truth = ds.require_truth("NLOS scoring")
    mask = truth.uwb_nlos
    out: dict = {"nlos_detection": detection_scores(record.flags, mask, ds.t_uwb_s).as_dict()}
    err = record.ranges_used - truth.range_m
    ok = np.isfinite(err)
    per = {str(w + 1): {"all": _rms(err[w, ok[w]]), "nlos_samples": _rms(err[w, ok[w] & mask[w]])}
           for w in range(ds.n_wingmen)}
    out["distance_rmse_m"] = {
        "reference": "true distance",
        "per_wingman": per,
        "thesis_wingmen_1_5_9": {k: per[k]["all"] for k in ("1", "5", "9") if k in per},
        "all": _rms(err[ok]),
        "nlos_samples": _rms(err[ok & mask]),
        "raw_nlos_samples": _rms((ds.uwb_range_m - truth.range_m)[mask]),
    }
    if record.solves is not None:
        s = record.solves[record.solves > 0]
        out["rwgh_solves_per_epoch"] = {
            "mean": float(np.mean(s)) if s.size else 0.0,
            "max": int(np.max(s)) if s.size else 0,
            "epochs": int(s.size),
        }
    if record.rejected is not None:
        out["rwgh_epochs_rejected"] = int(record.rejected.sum())
    return out


def relative_metrics(host: Solution, wingmen: list[Solution], ds: Dataset,
                     warmup_s: float = DEFAULT_WARMUP_S) -> dict:
    """Error of the host-to-wingman baseline vectors (needs truth).

    For each wingman ``i`` the estimated baseline ``r_i - r_0`` (ECEF) is compared with the
    true one at the metric epochs (:func:`evaluation_times`); errors common to host and wingman
    (a shared GNSS error, for instance) cancel in it. Formation keeping asks for this number,
    geo-referencing for the absolute ones.

    Returns
    -------
    dict
        ``{"relative_rmse_m": {"1": m, ...}, "relative_rmse_mean_m": m}`` (3D RMSE per wingman
        and their mean) over the wingmen in ``wingmen``.
    """
    truth = ds.require_truth("the relative-navigation metric")
    t_eval = evaluation_times(ds, warmup_s)
    k = np.rint((t_eval - ds.t_imu_s[0]) / ds.dt_imu).astype(np.int64)
    r0 = host.ecef[host.at(t_eval)]
    per = {}
    for w in wingmen:
        est = w.ecef[w.at(t_eval)] - r0
        true = truth.ecef_m[w.uav, k] - truth.ecef_m[host.uav, k]
        per[str(w.uav)] = float(np.sqrt(np.mean(np.sum((est - true) ** 2, axis=-1))))
    return {"relative_rmse_m": per,
            "relative_rmse_mean_m": float(np.mean(list(per.values()))) if per else None}
