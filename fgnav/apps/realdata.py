"""Real recorded data (libRSF text files) through fgnav's NLOS methods and robust graphs.

:func:`run_realdata` reads a libRSF input file (:mod:`fgnav.measurements.librsf`), runs the
pipelines that apply to its sensors, scores them against an optional ground-truth file and
writes ``report.json``, ``report.md``, ``positions_<name>_<mode>.csv`` and figures.

Pipelines (``estimator:nlos``; ``none`` = Gaussian):

* GNSS (pseudoranges + 3-D odometry): ``spp:none`` (per-epoch weighted least squares),
  ``batch:<h>`` (smoothed, :func:`fgnav.graph.urban_solve.solve_batch`) and ``window:<h>``
  (causal: fixed-lag smoother :func:`fgnav.graph.urban_solve.solve_causal` for the kernels,
  the re-solved sliding window :func:`fgnav.graph.urban_window.solve_window_mixture` for the
  mixture);
* 2-D ranging + wheel odometry: ``trilat:none|rwgh|irwgh`` (per epoch, the latest range of
  each anchor, :mod:`fgnav.nlos.trilateration2d`), ``batch:<h>`` / ``batchcal:<h>`` (smoothed,
  without / with per-anchor range bias and scale), ``isam2:<h>`` / ``isam2cal:<h>`` (causal),
  ``isam2:detect`` (causal, ranges flagged by the thesis ch. 5 detector
  :class:`fgnav.nlos.detect.NlosDetector` on the innovation against the odometry prediction
  are dropped).

Scoring (truth only scores): an estimate is matched to a truth epoch within half the median
truth spacing; coverage is the share of truth epochs matched. GNSS errors are resolved in the
ENU frame at the first truth point (2-D = east/north, vertical = up).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgnav import geodesy
from fgnav.apps import realdata_plots
from fgnav.atomic import atomic_write
from fgnav.config import NlosConfig
from fgnav.errors import ConfigError, DataError, SolverError
from fgnav.graph import indoor, urban_solve
from fgnav.graph.indoor import indoor_problem, initial_pose
from fgnav.graph.urban import urban_problem
from fgnav.graph.urban_window import solve_window_mixture
from fgnav.measurements.librsf import LibrsfInput, LibrsfTruth, load_librsf, load_librsf_truth
from fgnav.nlos.detect import NlosDetector
from fgnav.nlos.trilateration2d import improved_rwgh_2d, rwgh_2d, trilaterate_2d

__all__ = ["GNSS_PIPELINES", "UWB2D_PIPELINES", "run_realdata", "RealdataRow", "score"]

GNSS_PIPELINES = ("spp:none", "batch:none", "batch:huber", "batch:cauchy", "batch:dcs",
                  "batch:acauchy", "batch:atukey", "batch:gnc", "batch:mixture",
                  "window:none", "window:cauchy", "window:dcs", "window:acauchy",
                  "window:atukey", "window:mixture")
UWB2D_PIPELINES = ("trilat:none", "trilat:rwgh", "trilat:irwgh", "batch:none", "batch:huber",
                   "batch:cauchy", "batch:dcs", "batch:acauchy", "batch:atukey",
                   "batch:mixture", "batchcal:none", "batchcal:cauchy", "batchcal:dcs",
                   "batchcal:acauchy", "batchcal:atukey", "batchcal:mixture", "isam2:none",
                   "isam2:cauchy", "isam2:acauchy", "isam2:detect", "isam2cal:acauchy")

NLOS_LABEL_M = 0.3
"""A range is labelled NLOS for the detector's scores when its error exceeds this [m]."""

DETECTOR_2D = NlosConfig(v_max_mps=0.05, sigma_ins_m=0.05)
"""Detector settings for a wheeled robot: the odometry's speed error bound (5 cm/s, a few
times the file's 7 mm/s wheel-speed sigma) and the short-term error of the predicted range."""


@dataclass
class RealdataRow:
    """One pipeline's output: name, mode (``smoothed``, ``causal``, ``epoch``), times (T,),
    positions (T, D) (ECEF for GNSS, plane for 2-D), per-measurement weights or None."""

    name: str
    mode: str
    t_s: np.ndarray
    pos: np.ndarray
    runtime_s: float
    weight: np.ndarray | None = None
    extra: dict | None = None


def _resolve(spec: str | None, available: tuple[str, ...]) -> list[str]:
    if spec is None or spec == "all":
        return list(available)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n not in available]
    if bad:
        raise ConfigError("pipelines", f"unknown for this dataset: {', '.join(bad)}; "
                          f"available: {', '.join(available)}")
    return names


def _each(names, one, say) -> list:
    """``one(name)`` per pipeline; a :class:`SolverError` becomes a failed row (its message
    kept), so one failing pipeline does not lose the others."""
    rows = []
    for name in names:
        say(f"{name} ...")
        try:
            rows.append(one(name))
        except SolverError as exc:
            rows.append(RealdataRow(name, "failed", np.zeros(0), np.zeros((0, 3)), 0.0,
                                    extra={"error": str(exc)}))
    return rows


def _gnss_rows(inp: LibrsfInput, names, say) -> tuple[list[RealdataRow], dict]:
    if inp.odometry3 is None:
        raise DataError(f"{inp.path}: the GNSS pipelines need odom3 lines")
    pb = urban_problem(inp.pseudoranges, inp.odometry3)

    def one(name):
        est, h = name.split(":")
        t0 = time.perf_counter()
        if est == "spp":
            return RealdataRow(name, "epoch", pb.t_s, pb.spp_ecef_m, time.perf_counter() - t0)
        if est == "batch":
            sol = urban_solve.solve_batch(pb, h)
        elif h == "mixture":
            sol = solve_window_mixture(pb)
        else:
            sol = urban_solve.solve_causal(pb, h)
        return RealdataRow(name, "smoothed" if est == "batch" else "causal", sol.t_s,
                           sol.pos_ecef_m, sol.runtime_s, sol.weight, sol.info)

    rows = _each(names, one, say)
    meas = {"t_s": pb.t_s[pb.epoch], "cn0_dbhz": pb.cn0_dbhz}
    return rows, meas


def _trilat(pb, kind):
    A = pb.anchor_xy_m.shape[0]
    last = np.full(A, np.nan)
    out = np.full((pb.n, 2), np.nan)
    for k in range(pb.n):
        last[pb.anchor[k]] = pb.range_m[k]
        if np.isfinite(last).sum() < 3:
            continue
        try:
            if kind == "none":
                out[k] = trilaterate_2d(pb.anchor_xy_m, last)[0]
            elif kind == "rwgh":
                out[k] = rwgh_2d(pb.anchor_xy_m, last)
            else:
                out[k] = improved_rwgh_2d(pb.anchor_xy_m, last, DETECTOR_2D.rwgh_exponent)
        except ValueError:
            continue
    return out


def _uwb_rows(inp: LibrsfInput, names, say) -> tuple[list[RealdataRow], dict]:
    if inp.odometry2 is None:
        raise DataError(f"{inp.path}: the 2-D graphs need odom2diff lines")
    pb = indoor_problem(inp.ranges2, inp.odometry2)
    fixes = _trilat(pb, "none")
    ok = np.isfinite(fixes[:, 0])
    if not np.any(ok):
        raise DataError(f"{inp.path}: no epoch has ranges to 3 anchors for a first fix")
    start = initial_pose(pb, np.where(ok[:, None], fixes, np.nan))
    def one(name):
        est, h = name.split(":")
        t0 = time.perf_counter()
        if est == "trilat":
            pos = fixes if h == "none" else _trilat(pb, h)
            return RealdataRow(name, "epoch", pb.t_s, pos, time.perf_counter() - t0)
        cal = est.endswith("cal")
        extra = {}
        if est.startswith("batch"):
            sol = indoor.solve_indoor_batch(pb, start, h, calibrate=cal)
        elif h == "detect":
            det = NlosDetector(pb.anchor_xy_m.shape[0], DETECTOR_2D, float(np.median(pb.sigma_m)))
            flags = np.zeros(pb.n, dtype=bool)

            def gate(k, pred_m, sd_m, det=det, flags=flags):
                r = np.full(det.n, np.nan)
                p = np.full(det.n, np.nan)
                s = np.zeros(det.n)
                a = int(pb.anchor[k])
                r[a], p[a], s[a] = pb.range_m[k], pred_m, sd_m
                flags[k] = bool(det.update(float(pb.t_s[k]), r, p, s)[a])
                return not flags[k]

            sol = indoor.solve_indoor_causal(pb, start, "none", calibrate=cal, gate=gate)
            extra["nlos_flags"] = flags
        else:
            sol = indoor.solve_indoor_causal(pb, start, h, calibrate=cal)
        if sol.bias_m is not None:
            extra["bias_m"] = dict(zip(pb.anchor_id.tolist(), sol.bias_m.tolist(), strict=True))
            extra["scale"] = dict(zip(pb.anchor_id.tolist(), sol.scale.tolist(), strict=True))
        extra.update(sol.info)
        return RealdataRow(name, "smoothed" if est.startswith("batch") else "causal",
                           sol.t_s, sol.pos_m, sol.runtime_s, sol.weight, extra)

    rows = _each(names, one, say)
    meas = {"t_s": pb.t_s, "anchor": pb.anchor, "range_m": pb.range_m,
            "anchor_xy_m": pb.anchor_xy_m}
    return rows, meas


def _match(t_est, t_truth):
    """Index into t_est per truth epoch (-1 where none within half the truth spacing)."""
    tol = 0.5 * float(np.median(np.diff(t_truth))) if t_truth.size > 1 else 1e-3
    j = np.clip(np.searchsorted(t_est, t_truth), 0, t_est.size - 1)
    jm = np.clip(j - 1, 0, t_est.size - 1)
    best = np.where(np.abs(t_est[jm] - t_truth) < np.abs(t_est[j] - t_truth), jm, j)
    return np.where(np.abs(t_est[best] - t_truth) <= tol + 1e-9, best, -1)


def score(row: RealdataRow, truth: LibrsfTruth) -> tuple[dict, np.ndarray, np.ndarray]:
    """Metrics of ``row`` against ``truth``, and the per-truth-epoch error vectors (T, D)
    (NaN where not estimated; ENU for GNSS) with the truth times."""
    idx = _match(row.t_s, truth.t_s)
    est = np.full(truth.pos_m.shape, np.nan)
    have = idx >= 0
    est[have] = row.pos[idx[have]]
    d = est - truth.pos_m
    if truth.dim == 3:
        lla = geodesy.ecef_to_lla(truth.pos_m[0])
        d = d @ geodesy.R_en_from_lla(lla)
    ok = np.all(np.isfinite(d), axis=1)
    e2 = np.linalg.norm(d[:, :2], axis=1)
    m = {"coverage": float(ok.mean())}
    if np.any(ok):
        e = e2[ok]
        m.update(rmse_2d_m=float(np.sqrt(np.mean(e**2))), mean_2d_m=float(np.mean(e)),
                 p95_2d_m=float(np.percentile(e, 95)), max_2d_m=float(np.max(e)))
        if truth.dim == 3:
            m["rmse_3d_m"] = float(np.sqrt(np.mean(np.sum(d[ok] ** 2, axis=1))))
            m["rmse_up_m"] = float(np.sqrt(np.mean(d[ok, 2] ** 2)))
    return m, d, truth.t_s


def _detector_scores(flags, meas, truth: LibrsfTruth) -> dict:
    idx = _match(truth.t_s, meas["t_s"])
    have = idx >= 0
    p = truth.pos_m[np.clip(idx, 0, None)]
    err = meas["range_m"] - np.linalg.norm(p - meas["anchor_xy_m"][meas["anchor"]], axis=1)
    label = (err > NLOS_LABEL_M) & have
    f = flags & have
    tp = int(np.sum(f & label))
    return {"label_m": NLOS_LABEL_M, "n_nlos": int(label.sum()), "n_flagged": int(f.sum()),
            "precision": tp / f.sum() if f.sum() else None,
            "recall": tp / label.sum() if label.sum() else None}


def _write_csv(path: Path, row: RealdataRow, gnss: bool) -> None:
    cols = "t,x,y,z" if gnss else "t,x,y"

    def w(fh):
        fh.write(cols + "\n")
        for t, p in zip(row.t_s, row.pos, strict=True):
            if np.all(np.isfinite(p)):
                fh.write(",".join([f"{t:.6f}"] + [f"{v:.4f}" for v in p]) + "\n")

    atomic_write(path, w)


def _markdown(report: dict) -> str:
    gnss = report["kind"] == "gnss"
    head = ["pipeline", "mode", "runtime [s]"]
    if report["truth"]:
        head += ["2-D RMSE [m]", "mean", "p95", "max"] + (["3-D RMSE", "up RMSE"]
                                                         if gnss else []) + ["coverage"]
    lines = [f"# Real-data run: {Path(report['input']).name}", "",
             f"Sensors: {report['kind']}; truth: {report['truth'] or 'none'}", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in report["pipelines"]:
        cells = [r["name"], r["mode"], f"{r['runtime_s']:.1f}"]
        if report["truth"]:
            keys = ["rmse_2d_m", "mean_2d_m", "p95_2d_m", "max_2d_m"] + (
                ["rmse_3d_m", "rmse_up_m"] if gnss else []) + ["coverage"]
            nd = 2 if gnss else 3
            cells += ["-" if r.get(k) is None else f"{r[k]:.{nd}f}" for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    for r in report["pipelines"]:
        if r.get("status") == "failed":
            lines += ["", f"{r['name']} failed: {r['error']}"]
        if "detector" in r:
            d = r["detector"]
            lines += ["", f"Detector ({r['name']}, label: error > {d['label_m']} m): "
                      f"{d['n_flagged']} flagged, {d['n_nlos']} labelled NLOS, precision "
                      f"{d['precision']}, recall {d['recall']}"]
        if "bias_m" in r:
            lines += ["", f"{r['name']}: range bias [m] {r['bias_m']}, scale {r['scale']}"]
    return "\n".join(lines) + "\n"


def run_realdata(input_path: str | Path, truth_path: str | Path | None = None,
                 pipelines: str | None = "all", out: str | Path = "results/realdata",
                 figures: bool = True, say=lambda msg: None) -> dict:
    """Run the pipelines on a libRSF input file and write the run folder (module docstring).

    Parameters
    ----------
    input_path : libRSF sensor file; truth_path : optional libRSF ground-truth file
    pipelines : comma-separated names, or ``"all"`` / None (every applicable pipeline)
    out : run folder; figures : write the PNGs; say : progress callback (one line)

    Returns
    -------
    dict
        The report (also written as ``report.json``), with a ``status``: 0 when every
        pipeline ran, 1 when one failed (its row says why).

    Raises
    ------
    DataError, ConfigError
        Malformed files, unknown pipelines, truth of the wrong dimension.
    """
    inp = load_librsf(input_path)
    truth = load_librsf_truth(truth_path) if truth_path is not None else None
    gnss = inp.kind == "gnss"
    if truth is not None and truth.dim != (3 if gnss else 2):
        raise DataError(f"{truth_path}: {truth.dim}-D truth for a "
                        f"{'3-D GNSS' if gnss else '2-D ranging'} dataset")
    names = _resolve(pipelines, GNSS_PIPELINES if gnss else UWB2D_PIPELINES)
    out = Path(out)
    rows, meas = (_gnss_rows if gnss else _uwb_rows)(inp, names, say)
    ok_rows = [r for r in rows if r.mode != "failed"]
    report = {"input": str(input_path), "truth": str(truth_path) if truth_path else None,
              "kind": inp.kind, "pipelines": [], "status": 0}
    errors = {}
    for row in rows:
        entry = {"name": row.name, "mode": row.mode, "runtime_s": row.runtime_s}
        if row.mode == "failed":
            entry.update(status="failed", error=row.extra["error"])
            report["status"] = 1
            report["pipelines"].append(entry)
            continue
        if truth is not None:
            m, d, _ = score(row, truth)
            entry.update(m)
            errors[row.name] = d
            if row.extra and "nlos_flags" in row.extra:
                entry["detector"] = _detector_scores(row.extra["nlos_flags"], meas, truth)
        for k, v in (row.extra or {}).items():
            if k != "nlos_flags":
                entry[k] = v
        report["pipelines"].append(entry)
        _write_csv(out / f"positions_{row.name.replace(':', '_')}_{row.mode}.csv", row, gnss)
    text = json.dumps(report, indent=2, default=float, allow_nan=False)
    atomic_write(out / "report.json", lambda fh: fh.write(text + "\n"))
    md = _markdown(report)
    atomic_write(out / "report.md", lambda fh: fh.write(md))
    if figures:
        realdata_plots.write_figures(out, ok_rows, truth, errors, meas, gnss)
    return report

