"""One sweep task and its record: simulate once, run every pipeline, record the result.

:func:`run_task` runs on a Dask worker and returns a record (a JSON-ready dict); the client
writes it with :func:`write_record` into ``<out>/records/<task-id>.json``, atomically, so a
record on disk is always complete. :func:`load_records` reads them back (to resume a sweep, or
to aggregate it); :func:`record_problem` checks a record's contents before they are
aggregated. The record keys are listed in ``docs/sweep.md``.
"""

from __future__ import annotations

import json
import os
import socket
import time
import traceback
from datetime import UTC, datetime
from pathlib import Path

from distributed import get_worker

from fgnav import __version__
from fgnav.experiment import build_report, run_pipelines
from fgnav.jsonio import jsonable, write_json
from fgnav.pipelines import RunContext
from fgnav.scenario import scenario_from_dict
from fgnav.sim import simulate
from fgnav.sweep.grid import Task

__all__ = ["RECORD_FORMAT", "run_task", "record_path", "write_record", "load_records",
           "record_problem", "is_ok", "dask_failure_record"]

RECORD_FORMAT = "fgnav-sweep-record/1"
"""Value of the ``format`` key of every record."""


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _error_entry(exc: BaseException, stage: str, pipeline: str | None,
                 tb: str | None = None) -> dict:
    return {"stage": stage, "pipeline": pipeline, "type": type(exc).__name__,
            "message": str(exc),
            "traceback": tb if tb is not None else "".join(traceback.format_exception(exc))}


def _worker_address() -> str | None:
    try:
        return get_worker().address
    except ValueError:  # not on a Dask worker
        return None


def _new_record(params: dict) -> dict:
    return {
        "format": RECORD_FORMAT,
        "task_id": params["task_id"],
        "status": "failed",
        "point": params["point"],
        "seed": params["seed"],
        "pipelines": list(params["pipelines"]),
        "warmup_s": params["warmup_s"],
        "scenario": params["scenario"],
        "results": [],
        "errors": [],
        "timings_s": {},
    }


def run_task(params: dict) -> dict:
    """Run one task: simulate the scenario, run every pipeline on it, return the record.

    Parameters
    ----------
    params : dict
        :meth:`fgnav.sweep.grid.Task.params`.

    Returns
    -------
    dict
        The record (keys: ``docs/sweep.md``). ``results`` holds one
        :func:`fgnav.experiment.build_report` pipeline row per pipeline and mode.

    Notes
    -----
    Never raises for a failure of the task itself: a scenario that cannot be simulated, a
    pipeline that raises, or metrics that cannot be computed are recorded in ``errors``
    (stage, pipeline, type, message, traceback) and the status is ``failed``; the rows of the
    pipelines that did run are kept. A task that produces no row at all is ``failed`` too.
    """
    t_start = time.perf_counter()
    rec = _new_record(params)
    rec["started_utc"] = _now_utc()
    rec["worker"] = {"host": socket.gethostname(), "pid": os.getpid(),
                     "address": _worker_address()}
    rec["fgnav_version"] = __version__
    try:
        t0 = time.perf_counter()
        scenario = scenario_from_dict(params["scenario"])
        ds = simulate(scenario)
        rec["timings_s"]["simulate"] = time.perf_counter() - t0
    except Exception as exc:  # recorded, never lost: the sweep goes on
        rec["errors"].append(_error_entry(exc, "simulate", None))
    else:
        t0 = time.perf_counter()
        ctx = RunContext(ds, scenario.estimators)
        results, failures = run_pipelines(ctx, list(params["pipelines"]))
        for f in failures:  # one pipeline's failure keeps the others' rows
            rec["errors"].append({"stage": "pipeline", "pipeline": f["name"], "type": f["type"],
                                  "message": f["message"], "traceback": f["traceback"]})
        try:
            rows = build_report(ds, results, ctx, warmup_s=params["warmup_s"])["pipelines"]
            rec["results"] = jsonable(rows)
        except Exception as exc:
            rec["errors"].append(_error_entry(exc, "metrics", None))
        rec["timings_s"]["pipelines"] = time.perf_counter() - t0
        rec["timings_s"]["wingmen_ekf"] = ctx.wingmen_runtime_s
        del ds, ctx, results
    if not rec["errors"] and not rec["results"]:
        rec["errors"].append(_error_entry(RuntimeError("the pipelines returned no result rows"),
                                          "metrics", None, tb=""))
    rec["status"] = "failed" if rec["errors"] else "ok"
    rec["finished_utc"] = _now_utc()
    rec["wall_s"] = time.perf_counter() - t_start
    return rec


def dask_failure_record(task: Task, exc: BaseException, tb_text: str) -> dict:
    """Record of a task that Dask itself failed (worker lost, result not deliverable, ...).

    ``exc`` is what the future raised on the client, ``tb_text`` its remote traceback text
    (may be empty).
    """
    rec = _new_record(task.params())
    rec["errors"].append(_error_entry(exc, "dask", None,
                                      f"{tb_text}{type(exc).__name__}: {exc}\n"))
    rec["finished_utc"] = _now_utc()
    return rec


# ---- the records folder ----------------------------------------------------------------------


def record_path(out_dir: Path, tid: str) -> Path:
    """``out_dir/records/<tid>.json``."""
    return Path(out_dir) / "records" / f"{tid}.json"


def write_record(out_dir: Path, rec: dict) -> Path:
    """Write one record atomically (non-finite numbers as ``null``); returns its path."""
    return write_json(record_path(out_dir, rec["task_id"]), rec)


def load_records(out_dir: Path) -> dict[str, dict]:
    """Every record of ``out_dir/records``, by task id.

    A file that is not valid JSON, not a record of this format, or whose ``task_id`` is not
    its file name is not a record (its task counts as not run). The contents of a record are
    not checked here: see :func:`record_problem`.
    """
    recs = {}
    folder = Path(out_dir) / "records"
    if not folder.is_dir():
        return recs
    for p in sorted(folder.glob("*.json")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if isinstance(rec, dict) and rec.get("format") == RECORD_FORMAT \
                and rec.get("task_id") == p.stem:
            recs[p.stem] = rec
    return recs


def _is_number_or_null(v) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))


def _check_number(obj: dict, key: str, where: str, *, required: bool) -> str | None:
    if key not in obj:
        return f"{where}.{key} is missing" if required else None
    if not _is_number_or_null(obj[key]):
        return f"{where}.{key} is {obj[key]!r}, expected a number or null"
    return None


def _row_problem(row, where: str) -> str | None:
    if not isinstance(row, dict):
        return f"{where} is not an object"
    for key in ("name", "mode"):
        if not isinstance(row.get(key), str):
            return f"{where}.{key} is {'missing' if key not in row else repr(row[key])}," \
                   " expected a string"
    where = f"{where} ({row['name']}, {row['mode']})"
    host = row.get("host")
    if not isinstance(host, dict):
        return f"{where}.host is missing or not an object"
    problem = (_check_number(host, "rmse_3d_m", f"{where}.host", required=True)
               or _check_number(host, "nees_pos_mean", f"{where}.host", required=False)
               or _check_number(row, "runtime_s", where, required=False))
    if problem:
        return problem
    ecef = host.get("rmse_ecef_m")
    if not isinstance(ecef, dict):
        return f"{where}.host.rmse_ecef_m is missing or not an object"
    for axis in ("x", "y", "z"):
        problem = _check_number(ecef, axis, f"{where}.host.rmse_ecef_m", required=True)
        if problem:
            return problem
    return None


def record_problem(rec: dict) -> str | None:
    """Why the contents of a record cannot be aggregated, or None when they can.

    Checked: ``status`` is ``ok`` or ``failed``; ``results`` is a list of rows, each with
    string ``name`` and ``mode``, a ``host`` object holding ``rmse_3d_m`` and
    ``rmse_ecef_m`` ``{x, y, z}`` (numbers or null), and, where present, a number or null
    as ``host.nees_pos_mean`` and ``runtime_s``. The message names the offending key.
    """
    status = rec.get("status")
    if status not in ("ok", "failed"):
        return f"status is {status!r}, expected 'ok' or 'failed'"
    results = rec.get("results")
    if not isinstance(results, list):
        return "results is missing or not a list"
    if not isinstance(rec.get("errors", []), list):
        return "errors is not a list"
    for i, row in enumerate(results):
        problem = _row_problem(row, f"results[{i}]")
        if problem:
            return problem
    return None


def is_ok(rec: dict) -> bool:
    """A record of a task that succeeded: status ``ok``, no errors, at least one result row,
    and contents that :func:`record_problem` accepts."""
    return (rec.get("status") == "ok" and not rec.get("errors")
            and isinstance(rec.get("results"), list) and len(rec["results"]) > 0
            and record_problem(rec) is None)
