"""Sweep aggregation: records -> one row per grid point x pipeline x mode, statistics over seeds.

:func:`aggregate` turns the records of a sweep's tasks into rows (mean and sample standard
deviation over seeds of the host's RMSE and of the improvement factors against the reference
pipeline) and a tally of the tasks; :func:`write_aggregates` writes them as ``aggregate.csv``
(full precision) and ``aggregate.md`` (mean +/- std). The statistics are defined in
``docs/sweep.md``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgnav.atomic import write_text
from fgnav.sweep.grid import SweepSpec, Task
from fgnav.sweep.tasks import is_ok, record_problem

__all__ = ["METRICS", "Aggregate", "aggregate", "write_aggregates", "csv_cell"]

METRICS = (("rmse_3d_m", "3d"), ("rmse_x_m", "x"), ("rmse_y_m", "y"), ("rmse_z_m", "z"))
"""(column prefix, short name) of the aggregated host RMSEs: 3D and ECEF x, y, z [m]."""


@dataclass(frozen=True)
class Aggregate:
    """The aggregate of a sweep: its rows and a tally of its tasks.

    Attributes
    ----------
    rows : list of dict
        See :func:`aggregate`.
    n_tasks : int
        Tasks of the grid.
    n_ok, n_failed, n_not_run : int
        Tasks whose record is ok, whose record is failed (an error, or no result row at all),
        and tasks without a record.
    skipped : dict
        Task id -> why its record was left out (its contents cannot be aggregated).
    """

    rows: list[dict]
    n_tasks: int
    n_ok: int
    n_failed: int
    n_not_run: int
    skipped: dict[str, str]

    @property
    def n_unsuccessful(self) -> int:
        """Tasks that did not succeed: failed, not run, or with a skipped record."""
        return self.n_failed + self.n_not_run + len(self.skipped)


def _number(v) -> float:
    return float("nan") if v is None else float(v)


def _host_values(row: dict) -> dict[str, float]:
    """A result row's host 3D / x / y / z RMSE, NEES and runtime; null -> NaN."""
    h = row["host"]
    e = h["rmse_ecef_m"]
    return {"3d": _number(h["rmse_3d_m"]), "x": _number(e["x"]), "y": _number(e["y"]),
            "z": _number(e["z"]), "nees": _number(h.get("nees_pos_mean")),
            "runtime": _number(row.get("runtime_s"))}


def _finite_rmse(v: dict[str, float]) -> bool:
    return all(math.isfinite(v[m]) for _, m in METRICS)


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    """Mean and sample std (ddof = 1) of the finite values; None without any (std: < 2)."""
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return None, None
    return float(np.mean(a)), (float(np.std(a, ddof=1)) if a.size > 1 else None)


def _row_keys(spec: SweepSpec, tables: list[dict]) -> list[tuple[str, str]]:
    """(pipeline, mode) of the aggregate rows: every pair seen anywhere, in pipeline order,
    causal first; a pipeline that never produced a row anywhere gets its causal row."""
    order = {n: i for i, n in enumerate(spec.pipelines)}
    seen = {k for tab in tables for k in tab}
    seen |= {(n, "causal") for n in spec.pipelines if not any(k[0] == n for k in seen)}
    return sorted(seen, key=lambda k: (order.get(k[0], len(order)), k[0], k[1] != "causal",
                                       k[1]))


def _stat_row(spec: SweepSpec, tables: list[dict], name: str, mode: str) -> dict:
    vals: dict[str, list[float]] = {m: [] for _, m in METRICS}
    factors: dict[str, list[float]] = {m: [] for _, m in METRICS}
    nees, runtime = [], []
    n_rows = 0
    for tab in tables:
        row = tab.get((name, mode))
        if row is None:
            continue
        n_rows += 1
        v = _host_values(row)
        nees.append(v["nees"])
        runtime.append(v["runtime"])
        if not _finite_rmse(v):
            continue
        for _, m in METRICS:
            vals[m].append(v[m])
        ref = tab.get((spec.reference, mode)) or tab.get((spec.reference, "causal"))
        if ref is not None:
            rv = _host_values(ref)
            for _, m in METRICS:
                if v[m] > 0.0:
                    factors[m].append(rv[m] / v[m])  # a null reference gives NaN: left out
    n_finite = len(vals["3d"])
    out = {"n_seeds": n_finite, "n_nonfinite": n_rows - n_finite}
    for col, m in METRICS:
        out[f"{col}_mean"], out[f"{col}_std"] = _mean_std(vals[m])
    for _, m in METRICS:
        out[f"factor_{m}_mean"], out[f"factor_{m}_std"] = _mean_std(factors[m])
    out["nees_pos_mean_mean"] = _mean_std(nees)[0]
    out["runtime_s_mean"] = _mean_std(runtime)[0]
    return out


def aggregate(spec: SweepSpec, tasks: list[Task], records: dict[str, dict]) -> Aggregate:
    """Aggregate the records of ``tasks``: grid point x pipeline x mode, statistics over seeds.

    Parameters
    ----------
    spec : SweepSpec
    tasks : list of Task
        :func:`fgnav.sweep.grid.expand_tasks` of ``spec``.
    records : dict
        Task id -> record (:func:`fgnav.sweep.tasks.load_records`); records of other tasks
        are ignored, records that :func:`fgnav.sweep.tasks.record_problem` rejects are
        left out and listed in ``skipped``.

    Returns
    -------
    Aggregate
        ``rows``: dicts with the grid keys, ``pipeline``, ``mode``, then

        - ``n_seeds``: seeds whose row has finite host RMSEs (3D, x, y, z); the statistics
          below are over these seeds;
        - ``n_nonfinite``: seeds whose row has a null (non-finite) host RMSE;
        - ``n_missing``: seeds without a row (task failed before it, not run, or record
          skipped);
        - ``<metric>_mean`` / ``<metric>_std`` for ``rmse_3d_m``, ``rmse_x_m``, ``rmse_y_m``,
          ``rmse_z_m`` [m];
        - ``factor_<m>_mean`` / ``factor_<m>_std`` for m in 3d, x, y, z: per seed
          RMSE(reference) / RMSE(pipeline) on the same dataset (the reference's row of the
          same mode, else its causal row), over the seeds where both are finite and positive;
        - ``nees_pos_mean_mean``, ``runtime_s_mean``: means over the finite values.

        A statistic without values is None; a std of fewer than 2 values is None. Every grid
        point has the same (pipeline, mode) rows, in pipeline order, causal first.
    """
    good: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    n_ok = n_failed = n_not_run = 0
    for t in tasks:
        rec = records.get(t.task_id)
        if rec is None:
            n_not_run += 1
            continue
        problem = record_problem(rec)
        if problem is not None:
            skipped[t.task_id] = problem
            continue
        good[t.task_id] = rec
        if is_ok(rec):
            n_ok += 1
        else:
            n_failed += 1
    by_point: dict[str, list[Task]] = {}
    for t in tasks:
        by_point.setdefault(json.dumps(t.point, sort_keys=True), []).append(t)
    per_point = []
    for point in spec.points():
        ts = by_point.get(json.dumps(point, sort_keys=True), [])
        tables = [{(r["name"], r["mode"]): r for r in good[t.task_id]["results"]}
                  for t in ts if t.task_id in good]
        per_point.append((point, len(ts), tables))
    keys = _row_keys(spec, [tab for _, _, tables in per_point for tab in tables])
    rows = []
    for point, n_point_tasks, tables in per_point:
        for name, mode in keys:
            out = dict(point)
            out.update(pipeline=name, mode=mode)
            stats = _stat_row(spec, tables, name, mode)
            n_missing = n_point_tasks - stats["n_seeds"] - stats["n_nonfinite"]
            out.update(n_seeds=stats.pop("n_seeds"), n_missing=n_missing,
                       n_nonfinite=stats.pop("n_nonfinite"), **stats)
            rows.append(out)
    return Aggregate(rows, len(tasks), n_ok, n_failed, n_not_run, skipped)


# ---- files -----------------------------------------------------------------------------------


def csv_cell(v) -> str:
    """A table cell: None and non-finite -> empty, floats by ``repr`` (full precision)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, (list, tuple, bool)):
        return json.dumps(v)
    return repr(v) if isinstance(v, float) else str(v)


def _pm(mean, std, nd: int) -> str:
    if mean is None or not math.isfinite(mean):
        return "-"
    return f"{mean:.{nd}f}" + ("" if std is None or not math.isfinite(std) else f" ± {std:.{nd}f}")


def _write_text(path: Path, text: str) -> Path:
    return write_text(path, text)


def _csv_columns(spec: SweepSpec) -> list[str]:
    cols = spec.grid_keys + ["pipeline", "mode", "n_seeds", "n_missing", "n_nonfinite"]
    for col, _ in METRICS:
        cols += [f"{col}_mean", f"{col}_std"]
    for _, m in METRICS:
        cols += [f"factor_{m}_mean", f"factor_{m}_std"]
    return cols + ["nees_pos_mean_mean", "runtime_s_mean"]


def _count_cell(r: dict) -> str:
    notes = [f"{r['n_missing']} missing"] if r["n_missing"] else []
    notes += [f"{r['n_nonfinite']} non-finite"] if r["n_nonfinite"] else []
    return str(r["n_seeds"]) + (f" ({', '.join(notes)})" if notes else "")


def _markdown(spec: SweepSpec, agg: Aggregate) -> str:
    ref = spec.reference
    lines = [
        f"# fgnav sweep: {spec.name}", "",
        f"Base scenario `{spec.base}`, seeds {list(spec.seeds)}; host position RMSE (m) at the"
        f" GNSS epochs after a {spec.warmup_s:g} s warm-up, ECEF x/y/z axes; mean ± sample std"
        f" over seeds. Improvement factor = RMSE({ref}) / RMSE(pipeline), per seed on the same"
        " dataset (> 1: better than the reference).", "",
        f"Tasks: {agg.n_tasks} ({agg.n_ok} ok, {agg.n_failed} failed, {agg.n_not_run} not run);"
        f" skipped records: {len(agg.skipped)}.", "",
    ]
    if agg.skipped:
        lines += [f"- `records/{tid}.json`: {problem}" for tid, problem in agg.skipped.items()]
        lines.append("")
    head = [*spec.grid_keys, "pipeline", "n", "3D (m)", "x (m)", "y (m)", "z (m)",
            f"factor 3D vs {ref}", "factor x", "factor y", "factor z"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in agg.rows:
        name = r["pipeline"] + ("" if r["mode"] == "causal" else f" ({r['mode']})")
        cells = [csv_cell(r[k]) for k in spec.grid_keys] + [name, _count_cell(r)]
        cells += [_pm(r[f"{c}_mean"], r[f"{c}_std"], 3) for c, _ in METRICS]
        cells += [_pm(r[f"factor_{m}_mean"], r[f"factor_{m}_std"], 2) for _, m in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_aggregates(out_dir: Path, spec: SweepSpec, agg: Aggregate) -> list[Path]:
    """Write ``aggregate.csv`` (full precision) and ``aggregate.md`` into ``out_dir``,
    atomically; returns their paths."""
    out_dir = Path(out_dir)
    cols = _csv_columns(spec)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in agg.rows:
        w.writerow([csv_cell(r.get(c)) for c in cols])
    return [_write_text(out_dir / "aggregate.csv", buf.getvalue()),
            _write_text(out_dir / "aggregate.md", _markdown(spec, agg))]
