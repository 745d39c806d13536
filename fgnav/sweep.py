"""Monte Carlo sweeps on Dask: ``fgnav sweep GRID.toml`` (grid points x seeds x pipelines).

A sweep runs every combination of the grid's scenario values ("grid point") for every seed as
one independent *task*: simulate the dataset once, run every pipeline on it (the wingmen's
filters are shared, :class:`fgnav.pipelines.RunContext`), keep each pipeline's metrics from
:func:`fgnav.experiment.build_report`. Tasks run on Dask distributed: a local cluster
(``distributed.LocalCluster(n_workers=N, threads_per_worker=1, processes=True)``) by default,
or an existing scheduler (``--scheduler tcp://host:8786``; its workers need fgnav installed).
Tasks take a small parameter dict (the resolved scenario, a few kB) and return a small record;
the datasets live only inside the worker that simulates them (a 3600 s thesis dataset holds
~1 GB, so give each worker that much memory). From Python, ``run_sweep(load_grid(path), out)``
does what the command does; a script that calls it must guard its entry point with
``if __name__ == "__main__":``, because the local cluster starts its worker processes by
``spawn``.

GRID.toml
---------
::

    name = "thesis"               # optional; default output folder results/sweep-<name>
    description = "..."           # optional, free text
    base = "thesis_8sats"         # required: scenario file (relative to this file, or to the
                                  #   working directory) or the name of a shipped scenario
    duration_s = 3600.0           # optional: override the scenario's duration [s]
    seeds = [1, 2, 3]             # required: list of seeds >= 0, or N meaning 1..N
    pipelines = ["tc:none", "ekf:none", "ekf:detect", "ekf:irwgh", "ekf:oracle"]
                                  # required: list of pipeline names, or "all" / "default"
    reference = "ekf:none"        # optional: improvement factors are RMSE(reference) /
                                  #   RMSE(pipeline); default ekf:none if run, else the first
    warmup_s = 60.0               # optional: seconds left out of the metrics (default 60)

    [grid]                        # optional: scenario keys (dotted) -> list of values
    "gnss.host_visible" = [8, 6, 3, 1]
    "uwb.nlos_links" = [2, 3, 4, 5, 6, 7]   # each value one setting: 2 = always 2 links;
                                            #   a range value is written [[2, 3], [4, 7]]
    [set]                         # optional: fixed overrides, scenario key -> value
    "uwb.nlos_error_per" = "event"

Keys in ``[grid]`` and ``[set]`` may be quoted dotted keys (as above) or nested tables
(``[grid.gnss] host_visible = [8, 6]``); they are the keys of ``fgnav/scenario.py`` (``seed`` is
not allowed there: use ``seeds``). Grid points are the Cartesian product of the grid's value lists,
in file order, the last key varying fastest. The whole grid is validated before any task runs:
every grid point x seed is loaded with :func:`fgnav.scenario.load_scenario` and every pipeline
name resolved, so an unknown key, a wrong type or an impossible value stops the sweep with a
:class:`GridError` naming the key (``fgnav sweep`` exits with status 2).

Output folder (``--out DIR``)
-----------------------------
``sweep.json``
    The resolved sweep: the grid file's text, the task list (task id, grid point, seed).
``records/<task-id>.json``
    One record per finished task, written (atomically: temporary file + ``os.replace``) by the
    client as the task completes. The task id is a stable hash of what determines the result:
    the resolved scenario (every key but ``description``; the seed included), the pipeline list
    and the warm-up. Rerunning the same command resumes: a task with a record is not run again,
    so an interrupted sweep loses nothing and repeats nothing. Failed tasks keep their record
    (status ``failed``) and are retried only with ``--retry-failed``. Record keys:
    ``format`` (``fgnav-sweep-record/1``), ``task_id``, ``status`` (``ok`` | ``failed``),
    ``point`` (grid key -> value), ``seed``, ``pipelines``, ``warmup_s``, ``scenario`` (resolved),
    ``results`` (one :func:`~fgnav.experiment.build_report` pipeline row per pipeline and mode,
    including rows of the pipelines that ran when another failed), ``errors`` (list of
    ``{stage, pipeline, type, message, traceback}``; empty when ``ok``), ``timings_s``
    (``simulate``, ``pipelines``, ``wingmen_ekf``), ``wall_s``, ``started_utc``,
    ``finished_utc``, ``worker`` (host, pid, Dask address), ``fgnav_version``, ``sweep_run_id``
    (the invocation of ``fgnav sweep`` that ran it) and ``attempt`` (1, 2, ... with
    ``--retry-failed``).
``aggregate.csv``, ``aggregate.md``
    One row per grid point x pipeline x mode: the seeds aggregated, mean and sample standard
    deviation (ddof = 1; empty for a single seed) over seeds of the host's 3D RMSE, its ECEF
    x/y/z RMSE and the improvement factors against the reference pipeline (per seed, on the
    same dataset: RMSE(reference) / RMSE(pipeline), then mean and std of those), the mean
    position NEES and runtime. The rows of the pipelines that ran in a failed task count; the
    missing ones show in ``n_missing``. Records of tasks not in the current grid are ignored.
``rmse_vs_<key>.png``, ``improvement_vs_<key>.png``
    Host 3D RMSE and improvement factor (mean +/- std over seeds, log scale) against every
    numeric grid key, one panel per combination of the other grid keys (above 12 panels, one
    panel of the mean over the other keys, without error bars).

Command line
------------
``fgnav sweep GRID.toml [--workers N | --scheduler ADDRESS] [--out DIR] [--retry-failed]
[--no-figures] [-q]``: a tqdm bar on a terminal, quiet otherwise; prints ``aggregate.md`` at
the end. Exit status 0 when every task succeeded, 1 when some failed (records and aggregates
are still written), 2 on a bad grid file (nothing runs), 130 when interrupted (Ctrl-C or
SIGTERM: finished records are kept, running tasks cancelled; run the same command to resume).
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import hashlib
import io
import itertools
import json
import math
import os
import signal
import socket
import sys
import time
import tomllib
import traceback
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from fgnav.report import write_atomic
from fgnav.scenario import ScenarioError

__all__ = [
    "GridError",
    "SweepSpec",
    "Task",
    "SweepOutcome",
    "load_grid",
    "expand_tasks",
    "task_id",
    "run_task",
    "run_sweep",
    "load_records",
    "aggregate",
    "write_aggregates",
    "plot_aggregates",
    "main_sweep",
    "jsonable",
    "RECORD_FORMAT",
]

RECORD_FORMAT = "fgnav-sweep-record/1"
"""Value of the ``format`` key of every record written by this module."""

_TOP_KEYS = ("name", "description", "base", "duration_s", "seeds", "pipelines", "reference",
             "warmup_s", "grid", "set")
_METRICS = (("rmse_3d_m", "3d"), ("rmse_x_m", "x"), ("rmse_y_m", "y"), ("rmse_z_m", "z"))


class GridError(ScenarioError):
    """A key of a sweep grid file is unknown, missing or has an impossible value.

    A :class:`~fgnav.scenario.ScenarioError`, so the CLI exits with status 2; ``key`` names the
    grid file's key (``grid.uwb.nlos_links``, ``seeds``, ...).
    """

    def __init__(self, path, key: str, reason: str):
        super().__init__(key, reason)
        self.path = str(path)
        self.args = (f"{path}: key '{key}': {reason}",)


# ---- the grid file ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepSpec:
    """A parsed and checked grid file (see the module docstring for the format).

    ``grid`` holds (scenario key, values) pairs in file order; ``fixed`` the ``[set]`` pairs.
    """

    path: Path
    name: str
    description: str
    base: str
    base_path: Path
    duration_s: float | None
    seeds: tuple[int, ...]
    pipelines: tuple[str, ...]
    reference: str
    warmup_s: float
    grid: tuple[tuple[str, tuple], ...]
    fixed: tuple[tuple[str, object], ...]
    text: str

    @property
    def grid_keys(self) -> list[str]:
        return [k for k, _ in self.grid]

    def points(self) -> list[dict]:
        """Grid points (key -> value), Cartesian product in file order (last key fastest)."""
        keys = self.grid_keys
        return [dict(zip(keys, combo, strict=True))
                for combo in itertools.product(*(vals for _, vals in self.grid))]


def _flatten(table: dict, prefix: str) -> dict:
    """``{"gnss": {"host_visible": v}}`` and ``{"gnss.host_visible": v}`` -> the latter."""
    out: dict = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        items = _flatten(v, key + ".") if isinstance(v, dict) else {key: v}
        for kk, vv in items.items():
            if kk in out:
                raise ValueError(kk)
            out[kk] = vv
    return out


def _toml_value(value) -> str:
    """A Python value as TOML value text, for a ``KEY=VALUE`` scenario override."""
    import tomli_w

    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def _resolve_base(path: Path, base) -> Path:
    from fgnav.scenario import resolve_scenario_path

    if not isinstance(base, str) or not base:
        raise GridError(path, "base", f"expected a scenario name or file, got {base!r}")
    local = path.parent / base
    if local.is_file():
        return local.resolve()
    try:
        return resolve_scenario_path(base).resolve()
    except ScenarioError as exc:
        raise GridError(path, "base", exc.reason) from None


def _number(path, key, value, *, lo=0.0, lo_open=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise GridError(path, key, f"expected a finite number, got {value!r}")
    if value < lo or (lo_open and value == lo):
        raise GridError(path, key, f"must be {'>' if lo_open else '>='} {lo:g}, got {value!r}")
    return float(value)


def _seeds(path, value) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise GridError(path, "seeds", f"a seed count must be >= 1, got {value}")
        return tuple(range(1, value + 1))
    if not isinstance(value, list) or not value:
        raise GridError(path, "seeds", f"expected a non-empty list of integers or a count N"
                        f" (seeds 1..N), got {value!r}")
    for s in value:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise GridError(path, "seeds", f"seeds must be integers >= 0, got {s!r}")
    if len(set(value)) != len(value):
        raise GridError(path, "seeds", f"repeated seed in {value}")
    return tuple(value)


def _pipelines(path, value) -> tuple[str, ...]:
    from fgnav.pipelines import resolve_names

    if isinstance(value, str):
        arg = None if value.strip() == "default" else value
    elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        if len(set(value)) != len(value):
            raise GridError(path, "pipelines", f"repeated pipeline in {value}")
        arg = ",".join(value)
    else:
        raise GridError(path, "pipelines", "expected a non-empty list of pipeline names or"
                        f" 'all' / 'default', got {value!r}")
    try:
        return tuple(resolve_names(arg))
    except ScenarioError as exc:
        raise GridError(path, "pipelines", exc.reason) from None


def _scenario_keys() -> set[str]:
    """Every dotted key a scenario accepts (``gnss.host_visible``, ``duration_s``, ...)."""
    import dataclasses

    from fgnav.scenario import Scenario

    keys = set()
    for f in dataclasses.fields(Scenario):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            keys |= {f"{f.name}.{g.name}" for g in dataclasses.fields(default)}
        else:
            keys.add(f.name)
    return keys


def _check_scenario_key(path, label: str, key: str, known: set[str]) -> None:
    if key == "seed":
        raise GridError(path, label, "the seed is set by the top-level 'seeds' list")
    if key not in known:
        section = key.split(".")[0]
        near = sorted(k for k in known if k.startswith(section + "."))
        hint = f" (known in {section}: {', '.join(near)})" if near else ""
        raise GridError(path, label, f"unknown scenario key '{key}'{hint}")


def load_grid(path: str | Path) -> SweepSpec:
    """Read and check a grid file (format: module docstring). Raises :class:`GridError`.

    ``path`` is a file, or the name of a grid shipped in ``fgnav/scenarios`` (``sweep_quick``).

    Only the file's structure, the pipeline names and the key names are checked here; the
    scenario values of every grid point are checked by :func:`expand_tasks`.
    """
    from fgnav.metrics import DEFAULT_WARMUP_S

    path = Path(path)
    if not path.is_file():
        from fgnav.scenario import SCENARIO_DIR

        for cand in (SCENARIO_DIR / path.name, SCENARIO_DIR / f"{path.name}.toml"):
            if path.parent == Path(".") and cand.is_file():
                path = cand
                break
    try:
        text = path.read_text()
    except OSError as exc:
        raise GridError(path, "grid file", f"cannot read it: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GridError(path, "grid file", f"malformed TOML: {exc}") from None
    for key in data:
        if key not in _TOP_KEYS:
            raise GridError(path, key, f"unknown key (known: {', '.join(_TOP_KEYS)})")
    for key in ("base", "seeds", "pipelines"):
        if key not in data:
            raise GridError(path, key, "missing (required: base, seeds, pipelines)")
    for key in ("name", "description"):
        if not isinstance(data.get(key, ""), str):
            raise GridError(path, key, f"expected a string, got {data[key]!r}")
    name = data.get("name") or path.stem
    base_path = _resolve_base(path, data["base"])
    duration = data.get("duration_s")
    if duration is not None:
        duration = _number(path, "duration_s", duration, lo_open=True)
    seeds = _seeds(path, data["seeds"])
    pipelines = _pipelines(path, data["pipelines"])
    reference = data.get("reference")
    if reference is None:
        reference = "ekf:none" if "ekf:none" in pipelines else pipelines[0]
    elif reference not in pipelines:
        raise GridError(path, "reference", f"{reference!r} is not among the pipelines"
                        f" {list(pipelines)}")
    warmup = _number(path, "warmup_s", data.get("warmup_s", DEFAULT_WARMUP_S))

    known = _scenario_keys()
    tables = {}
    for section in ("grid", "set"):
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise GridError(path, section, f"expected a table, got {table!r}")
        try:
            tables[section] = _flatten(table, "")
        except ValueError as exc:
            raise GridError(path, f"{section}.{exc.args[0]}", "given twice") from None
        for key in tables[section]:
            _check_scenario_key(path, f"{section}.{key}", key, known)
    grid = []
    for key, values in tables["grid"].items():
        label = f"grid.{key}"
        if not isinstance(values, list) or not values:
            raise GridError(path, label, f"expected a non-empty list of values, got {values!r}")
        if any(isinstance(v, dict) for v in values):
            raise GridError(path, label, "values must be numbers, strings, booleans or lists")
        if len({_toml_value(v) for v in values}) != len(values):
            raise GridError(path, label, f"repeated value in {values}")
        if key in tables["set"]:
            raise GridError(path, label, "also given in [set]")
        grid.append((key, tuple(values)))
    if duration is not None and ("duration_s" in tables["grid"] or "duration_s" in tables["set"]):
        raise GridError(path, "duration_s", "given both at the top level and in [grid]/[set]")
    return SweepSpec(path=path, name=name, description=data.get("description", ""),
                     base=data["base"], base_path=base_path, duration_s=duration, seeds=seeds,
                     pipelines=pipelines, reference=reference, warmup_s=warmup,
                     grid=tuple(grid), fixed=tuple(tables["set"].items()), text=text)


# ---- tasks -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """One grid point x seed: the resolved scenario and what to run on it."""

    task_id: str
    point: dict
    seed: int
    scenario: dict
    pipelines: tuple[str, ...]
    warmup_s: float

    def params(self) -> dict:
        """The small, picklable argument of :func:`run_task`."""
        return {"task_id": self.task_id, "point": dict(self.point), "seed": self.seed,
                "scenario": self.scenario, "pipelines": list(self.pipelines),
                "warmup_s": self.warmup_s}


def task_id(scenario: dict, pipelines, warmup_s: float) -> str:
    """Stable id of a task: SHA-256 (first 16 hex digits) of its resolved parameters.

    Parameters
    ----------
    scenario : dict
        :func:`fgnav.scenario.scenario_to_dict` of the validated scenario (types normalised
        by validation, so ``2`` and ``2.0`` give one id); ``description`` is left out.
    pipelines : sequence of str
    warmup_s : float
    """
    canon = {"scenario": {k: v for k, v in scenario.items() if k != "description"},
             "pipelines": list(pipelines), "warmup_s": float(warmup_s)}
    blob = json.dumps(canon, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def expand_tasks(spec: SweepSpec) -> list[Task]:
    """Every grid point x seed as a :class:`Task`, each scenario validated.

    Raises
    ------
    GridError
        A grid point's scenario is invalid (names the grid key when the scenario error is about
        one), or shorter than the warm-up.
    """
    from fgnav.scenario import load_scenario, scenario_to_dict

    fixed = [f"{k}={_toml_value(v)}" for k, v in spec.fixed]
    tasks = []
    for point in spec.points():
        overrides = fixed + [f"{k}={_toml_value(v)}" for k, v in point.items()]
        for seed in spec.seeds:
            try:
                scn = load_scenario(spec.base_path, overrides, seed=seed,
                                    duration_s=spec.duration_s)
            except ScenarioError as exc:
                raise _point_error(spec, point, exc) from None
            if scn.duration_s <= spec.warmup_s:
                raise GridError(spec.path, "warmup_s", f"warm-up {spec.warmup_s:g} s leaves no"
                                f" evaluation epochs in a {scn.duration_s:g} s run")
            d = scenario_to_dict(scn)
            tasks.append(Task(task_id(d, spec.pipelines, spec.warmup_s), dict(point), seed, d,
                              spec.pipelines, spec.warmup_s))
    ids = [t.task_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise GridError(spec.path, "grid", "two grid points resolve to the same scenario")
    return tasks


def _point_error(spec: SweepSpec, point: dict, exc: ScenarioError) -> GridError:
    if exc.key in point:
        return GridError(spec.path, f"grid.{exc.key}", f"value {point[exc.key]!r}: {exc.reason}")
    if exc.key in dict(spec.fixed):
        return GridError(spec.path, f"set.{exc.key}", exc.reason)
    if exc.key == "duration_s" and spec.duration_s is not None:
        return GridError(spec.path, "duration_s", exc.reason)
    where = f" at grid point {point}" if point else ""
    return GridError(spec.path, exc.key, f"{exc.reason}{where}")


# ---- the worker side -------------------------------------------------------------------------


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def jsonable(obj):
    """Plain JSON types: numpy scalars/arrays to Python, tuples to lists, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _error_entry(exc: BaseException, stage: str, pipeline: str | None, tb: str | None = None
                 ) -> dict:
    return {"stage": stage, "pipeline": pipeline, "type": type(exc).__name__,
            "message": str(exc),
            "traceback": tb if tb is not None else "".join(traceback.format_exception(exc))}


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


def run_task(params: dict) -> dict:
    """Run one task (on a Dask worker): simulate, run every pipeline, return the record.

    Never raises for a failure of the task itself: a scenario that cannot be simulated, or a
    pipeline that raises, is recorded in ``errors`` (stage, pipeline, type, message, traceback)
    and the record's status is ``failed``; the rows of the pipelines that did run are kept.
    """
    from fgnav import __version__
    from fgnav.experiment import build_report
    from fgnav.pipelines import RunContext, get
    from fgnav.scenario import scenario_from_dict
    from fgnav.sim import simulate

    t_start = time.perf_counter()
    rec = {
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
        "started_utc": _now_utc(),
        "worker": {"host": socket.gethostname(), "pid": os.getpid(),
                   "address": _worker_address()},
        "fgnav_version": __version__,
    }
    try:
        t0 = time.perf_counter()
        ds = simulate(scenario_from_dict(params["scenario"]))
        rec["timings_s"]["simulate"] = time.perf_counter() - t0
    except Exception as exc:  # recorded, never lost: the sweep goes on
        rec["errors"].append(_error_entry(exc, "simulate", None))
    else:
        t0 = time.perf_counter()
        ctx = RunContext(ds, params["warmup_s"])
        results = []
        for name in params["pipelines"]:
            try:
                results.extend(get(name).run(ctx))
            except Exception as exc:  # one pipeline's failure keeps the others' rows
                rec["errors"].append(_error_entry(exc, "pipeline", name))
        try:
            rows = build_report(ds, results, ctx)["pipelines"]
            rec["results"] = jsonable(rows)
        except Exception as exc:
            rec["errors"].append(_error_entry(exc, "metrics", None))
        rec["timings_s"]["pipelines"] = time.perf_counter() - t0
        rec["timings_s"]["wingmen_ekf"] = ctx.wingmen_runtime_s
        del ds, ctx, results
    rec["status"] = "failed" if rec["errors"] else "ok"
    rec["finished_utc"] = _now_utc()
    rec["wall_s"] = time.perf_counter() - t_start
    return rec


# ---- records ---------------------------------------------------------------------------------


def record_path(out_dir: Path, tid: str) -> Path:
    return Path(out_dir) / "records" / f"{tid}.json"


def write_record(out_dir: Path, rec: dict) -> Path:
    """Write one record atomically (temporary file in ``records/`` + ``os.replace``)."""
    p = record_path(out_dir, rec["task_id"])
    write_atomic(p, json.dumps(jsonable(rec), indent=1, allow_nan=False) + "\n")
    return p


def load_records(out_dir: Path) -> dict[str, dict]:
    """Every readable record in ``out_dir/records`` by task id (temporary files skipped)."""
    recs = {}
    folder = Path(out_dir) / "records"
    if not folder.is_dir():
        return recs
    for p in sorted(folder.glob("*.json")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue  # not one of ours (ours are written atomically): rerun that task
        if isinstance(rec, dict) and rec.get("format") == RECORD_FORMAT \
                and rec.get("task_id") == p.stem:
            recs[p.stem] = rec
    return recs


def _dask_failure(task: Task, fut, exc: BaseException) -> dict:
    """Record of a task that Dask itself failed (worker killed, result lost, ...): ``exc`` is
    what ``fut.result()`` raised."""
    try:
        tb = fut.traceback()
    except (Exception, asyncio.CancelledError):  # cancelled: no traceback to fetch
        tb = None
    tb_text = "".join(traceback.format_tb(tb)) if tb is not None else ""
    return {
        "format": RECORD_FORMAT, "task_id": task.task_id, "status": "failed",
        "point": dict(task.point), "seed": task.seed, "pipelines": list(task.pipelines),
        "warmup_s": task.warmup_s, "scenario": task.scenario, "results": [],
        "errors": [_error_entry(exc, "dask", None, f"{tb_text}{type(exc).__name__}: {exc}\n")],
        "timings_s": {}, "finished_utc": _now_utc(),
    }


# ---- running ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepOutcome:
    """What :func:`run_sweep` did: task counts and the files it wrote."""

    out_dir: Path
    n_tasks: int
    n_skipped: int
    n_run: int
    n_ok: int
    n_failed: int
    n_failed_total: int
    interrupted: bool
    rows: list
    files: list


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None):
    """A ``distributed.Client``: on an existing scheduler, or on a local process cluster."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    # Worker warnings (the event loop blocked by a long numba call) are noise for a user;
    # task failures reach the records, not the log. The scheduler's HTTP server (dashboard
    # when bokeh is installed) takes a free port rather than warning that 8787 is taken.
    cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1,
                           processes=True, dashboard_address=":0", silence_logs=logging.ERROR)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def run_sweep(spec: SweepSpec, out_dir: Path, *, workers: int | None = None,
              scheduler: str | None = None, retry_failed: bool = False,
              progress: bool = False, figures: bool = True, say=None) -> SweepOutcome:
    """Run (or resume) a sweep into ``out_dir`` and write the aggregate table and figures.

    Parameters
    ----------
    spec : SweepSpec
    out_dir : Path
    workers : int, optional
        Worker processes of the local cluster (default: the usable CPUs). Ignored with
        ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``).
    retry_failed : bool
        Run again the tasks whose record has status ``failed``.
    progress : bool
        tqdm progress bar on stderr.
    figures : bool
        Write the PNG figures.
    say : callable(str), optional
        Status messages.

    Returns
    -------
    SweepOutcome
        On KeyboardInterrupt the finished records are kept, the rest cancelled, no aggregate is
        written and ``interrupted`` is True.
    """
    from tqdm import tqdm

    from fgnav import __version__

    say = say or (lambda _msg: None)
    out_dir = Path(out_dir)
    tasks = expand_tasks(spec)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": "fgnav-sweep/1", "fgnav_version": __version__, "grid_file": str(spec.path),
        "grid_toml": spec.text, "base": str(spec.base_path), "pipelines": list(spec.pipelines),
        "reference": spec.reference, "seeds": list(spec.seeds), "grid_keys": spec.grid_keys,
        "tasks": [{"task_id": t.task_id, "point": t.point, "seed": t.seed} for t in tasks],
    }
    write_atomic(out_dir / "sweep.json", json.dumps(jsonable(manifest), indent=1) + "\n")
    done = load_records(out_dir)
    todo = [t for t in tasks if t.task_id not in done
            or (retry_failed and done[t.task_id].get("status") != "ok")]
    n_skip = len(tasks) - len(todo)
    say(f"{len(tasks)} tasks ({len(spec.points())} grid points x {len(spec.seeds)} seeds,"
        f" {len(spec.pipelines)} pipelines each): {n_skip} already recorded, {len(todo)} to run")
    run_id = uuid.uuid4().hex
    n_ok = n_failed = 0
    interrupted = False
    if todo:
        from distributed import as_completed

        bar = tqdm(total=len(todo), desc="sweep", unit="task", disable=not progress,
                   file=sys.stderr)
        try:
            with dask_client(workers, scheduler) as client:
                say(f"Dask scheduler {client.scheduler.address}, dashboard"
                    f" {client.dashboard_link}")
                futures = {}
                for t in todo:
                    fut = client.submit(run_task, t.params(), key=f"fgnav-sweep-{t.task_id}",
                                        pure=False)
                    futures[fut] = t
                try:
                    for fut in as_completed(list(futures)):
                        t = futures.pop(fut)
                        try:
                            rec = fut.result()
                        except (Exception, asyncio.CancelledError) as exc:  # Dask's own failure
                            rec = _dask_failure(t, fut, exc)
                        rec["sweep_run_id"] = run_id
                        rec["attempt"] = int(done.get(t.task_id, {}).get("attempt", 0)) + 1
                        write_record(out_dir, rec)
                        fut.release()
                        if rec["status"] == "ok":
                            n_ok += 1
                        else:
                            n_failed += 1
                            err = rec["errors"][0]
                            bar.write(f"task {t.task_id} {t.point} seed {t.seed} failed in"
                                      f" {err['stage']}"
                                      f"{' ' + err['pipeline'] if err['pipeline'] else ''}:"
                                      f" {err['type']}: {err['message']}", file=sys.stderr)
                        bar.update()
                except KeyboardInterrupt:
                    interrupted = True
                    client.cancel(list(futures))
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    if interrupted:
        return SweepOutcome(out_dir, len(tasks), n_skip, n_ok + n_failed, n_ok, n_failed, -1,
                            True, [], [])
    records = load_records(out_dir)
    n_failed_total = sum(1 for t in tasks if records.get(t.task_id, {}).get("status") != "ok")
    rows = aggregate(spec, tasks, records)
    files = write_aggregates(out_dir, spec, rows)
    if figures:
        files += plot_aggregates(out_dir, spec, rows)
    return SweepOutcome(out_dir, len(tasks), n_skip, n_ok + n_failed, n_ok, n_failed,
                        n_failed_total, False, rows, files)


# ---- aggregation -----------------------------------------------------------------------------


def _host_values(row: dict) -> dict:
    h = row["host"]
    e = h["rmse_ecef_m"]
    nan = float("nan")
    f = lambda v: nan if v is None else float(v)  # noqa: E731
    return {"3d": f(h["rmse_3d_m"]), "x": f(e["x"]), "y": f(e["y"]), "z": f(e["z"]),
            "nees": f(h.get("nees_pos_mean")), "runtime": f(row.get("runtime_s"))}


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values, dtype=float)
    mean = float(np.mean(a))
    std = float(np.std(a, ddof=1)) if a.size > 1 else None
    return mean, std


def aggregate(spec: SweepSpec, tasks: list[Task], records: dict[str, dict]) -> list[dict]:
    """Aggregate rows: grid point x pipeline x mode, statistics over the seeds.

    Returns
    -------
    list of dict
        Keys: the grid keys, ``pipeline``, ``mode``, ``n_seeds`` (seeds with a row),
        ``n_missing`` (seeds of the point without one: failed or not run), then
        ``<metric>_mean`` / ``<metric>_std`` for ``rmse_3d_m``, ``rmse_x_m``, ``rmse_y_m``,
        ``rmse_z_m`` (host, ECEF axes, metres) and ``factor_3d``, ``factor_x``, ``factor_y``,
        ``factor_z`` (per seed RMSE(reference) / RMSE(pipeline), same mode when the reference
        has it, else its causal row), and ``nees_pos_mean_mean``, ``runtime_s_mean``. A std
        of fewer than 2 seeds is None.
    """
    order = {n: i for i, n in enumerate(spec.pipelines)}
    by_point: dict[str, list[Task]] = {}
    for t in tasks:
        by_point.setdefault(json.dumps(t.point, sort_keys=True), []).append(t)
    tables_by_point = []
    for point in spec.points():
        ts = by_point.get(json.dumps(point, sort_keys=True), [])
        tables = [{(r["name"], r["mode"]): r for r in records[t.task_id].get("results", [])}
                  for t in ts if t.task_id in records]
        tables_by_point.append((point, ts, tables))
    # The same rows at every grid point (a point whose tasks all failed shows n_seeds = 0);
    # a pipeline that never produced a row anywhere gets its causal row.
    seen = {k for _, _, tables in tables_by_point for tab in tables for k in tab}
    seen |= {(n, "causal") for n in spec.pipelines if not any(k[0] == n for k in seen)}
    keys = sorted(seen, key=lambda k: (order.get(k[0], len(order)), k[0], k[1] != "causal",
                                       k[1]))
    rows = []
    for point, ts, tables in tables_by_point:
        for name, mode in keys:
            vals = {m: [] for _, m in _METRICS}
            factors = {m: [] for _, m in _METRICS}
            nees, runtime = [], []
            for tab in tables:
                row = tab.get((name, mode))
                if row is None:
                    continue
                v = _host_values(row)
                for _, m in _METRICS:
                    vals[m].append(v[m])
                nees.append(v["nees"])
                runtime.append(v["runtime"])
                ref = tab.get((spec.reference, mode)) or tab.get((spec.reference, "causal"))
                if ref is not None:
                    rv = _host_values(ref)
                    for _, m in _METRICS:
                        factors[m].append(rv[m] / v[m] if v[m] else float("nan"))
            out = dict(point)
            out.update(pipeline=name, mode=mode, n_seeds=len(vals["3d"]),
                       n_missing=len(ts) - len(vals["3d"]))
            for col, m in _METRICS:
                out[f"{col}_mean"], out[f"{col}_std"] = _mean_std(vals[m])
            for _, m in _METRICS:
                out[f"factor_{m}_mean"], out[f"factor_{m}_std"] = _mean_std(factors[m])
            out["nees_pos_mean_mean"] = _mean_std(nees)[0]
            out["runtime_s_mean"] = _mean_std(runtime)[0]
            rows.append(out)
    return rows


def _csv_cell(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, (list, tuple, bool)):
        return json.dumps(v)
    return repr(v) if isinstance(v, float) else str(v)


def _pm(mean, std, nd) -> str:
    if mean is None or not math.isfinite(mean):
        return "-"
    return f"{mean:.{nd}f}" + ("" if std is None or not math.isfinite(std) else f" ± {std:.{nd}f}")


def write_aggregates(out_dir: Path, spec: SweepSpec, rows: list[dict]) -> list[Path]:
    """``aggregate.csv`` (full precision) and ``aggregate.md`` (mean ± std), atomically."""
    out_dir = Path(out_dir)
    stat_cols = ["n_seeds", "n_missing"]
    for col, _ in _METRICS:
        stat_cols += [f"{col}_mean", f"{col}_std"]
    for _, m in _METRICS:
        stat_cols += [f"factor_{m}_mean", f"factor_{m}_std"]
    stat_cols += ["nees_pos_mean_mean", "runtime_s_mean"]
    cols = spec.grid_keys + ["pipeline", "mode"] + stat_cols
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_csv_cell(r.get(c)) for c in cols])
    pc = out_dir / "aggregate.csv"
    write_atomic(pc, buf.getvalue())

    ref = spec.reference
    lines = [
        f"# fgnav sweep: {spec.name}", "",
        f"Base scenario `{spec.base}`, seeds {list(spec.seeds)}; host position RMSE (m) at the"
        f" GNSS epochs after a {spec.warmup_s:g} s warm-up, ECEF x/y/z axes; mean ± sample std"
        f" over seeds. Improvement factor = RMSE({ref}) / RMSE(pipeline), per seed on the same"
        " dataset (> 1: better than the reference).", "",
    ]
    head = [*spec.grid_keys, "pipeline", "n", "3D (m)", "x (m)", "y (m)", "z (m)",
            f"factor 3D vs {ref}", "factor x", "factor y", "factor z"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        name = r["pipeline"] + ("" if r["mode"] == "causal" else f" ({r['mode']})")
        cells = [_csv_cell(r[k]) for k in spec.grid_keys] + [name]
        cells.append(str(r["n_seeds"]) + (f" ({r['n_missing']} missing)" if r["n_missing"]
                                          else ""))
        cells += [_pm(r[f"{c}_mean"], r[f"{c}_std"], 3) for c, _ in _METRICS]
        cells += [_pm(r[f"factor_{m}_mean"], r[f"factor_{m}_std"], 2) for _, m in _METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    pm = out_dir / "aggregate.md"
    write_atomic(pm, "\n".join(lines) + "\n")
    return [pc, pm]


_AXIS_LABELS = {
    "gnss.host_visible": "host visible satellites",
    "gnss.wingman_visible": "wingman visible satellites",
    "uwb.nlos_links": "UWB links NLOS at once",
    "swarm.wingmen": "wingmen",
}
_UNIT_SUFFIXES = (("_mps", "m/s"), ("_deg", "deg"), ("_hz", "Hz"), ("_m", "m"), ("_s", "s"),
                  ("_g", "g"))


def axis_label(key: str) -> str:
    """Plot label of a scenario key, with its unit (from the key's suffix) or [-]."""
    if key in _AXIS_LABELS:
        return f"{_AXIS_LABELS[key]} [-]"
    for suffix, unit in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return f"{key} [{unit}]"
    return f"{key} [-]"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _save_figure(fig, path: Path) -> Path:
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    return path


def plot_aggregates(out_dir: Path, spec: SweepSpec, rows: list[dict], max_panels: int = 12
                    ) -> list[Path]:
    """RMSE and improvement factor vs each numeric grid key (PNG; matplotlib, no pyplot).

    One panel per combination of the other grid keys' values; with more than ``max_panels``
    combinations a single panel shows the mean over the other keys (said in its title).
    """
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    files = []
    series = list(dict.fromkeys((r["pipeline"], r["mode"]) for r in rows))
    for key, values in spec.grid:
        if len(values) < 2 or not all(_is_number(v) for v in values):
            continue
        others = [(k, v) for k, v in spec.grid if k != key]
        combos = [dict(zip([k for k, _ in others], c, strict=True))
                  for c in itertools.product(*(v for _, v in others))]
        marginal = len(combos) > max_panels
        panels = [None] if marginal else combos
        for what in ("rmse", "improvement"):
            col = "rmse_3d_m" if what == "rmse" else "factor_3d"
            n = len(panels)
            ncol = min(n, 3)
            nrow = math.ceil(n / ncol)
            fig = Figure(figsize=(4.2 * ncol + 1.8, 3.3 * nrow + 0.6), layout="constrained")
            axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
            for ax, combo in zip(axes, panels, strict=False):
                for i_series, (name, mode) in enumerate(series):
                    if what == "improvement" and name == spec.reference:
                        continue
                    xs, ys, es = [], [], []
                    for v in values:
                        sel = [r for r in rows if r["pipeline"] == name and r["mode"] == mode
                               and r[key] == v
                               and (combo is None or all(r[k] == c for k, c in combo.items()))]
                        means = [r[f"{col}_mean"] for r in sel if r[f"{col}_mean"] is not None]
                        if not means:
                            continue
                        xs.append(v)
                        ys.append(float(np.mean(means)))
                        stds = [r[f"{col}_std"] for r in sel if r[f"{col}_std"] is not None]
                        es.append(float(np.mean(stds)) if stds and len(sel) == 1 else 0.0)
                    if xs:
                        label = name + ("" if mode == "causal" else f" ({mode})")
                        ax.errorbar(xs, ys, yerr=es, marker="o", ms=4, capsize=3, lw=1.2,
                                    label=label, color=f"C{i_series % 10}")
                ax.set_xlabel(axis_label(key))
                if what == "rmse":
                    ax.set_ylabel("host 3D RMSE [m]")
                    ax.set_yscale("log")
                else:
                    ax.set_ylabel(f"improvement factor vs {spec.reference} [-]")
                    ax.set_yscale("log")
                    ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
                if combo is None:
                    ax.set_title("mean over " + ", ".join(k for k, _ in others)
                                 if others else "")
                else:
                    ax.set_title(", ".join(f"{k} = {_csv_cell(v)}" for k, v in combo.items()),
                                 fontsize=9)
                ax.grid(True, which="both", alpha=0.3)
            for ax in axes[n:]:
                ax.set_visible(False)
            handles, labels = axes[0].get_legend_handles_labels()
            if handles:
                fig.legend(handles, labels, loc="outside right upper", fontsize=8)
            fig.suptitle(f"{spec.name}: host {'3D RMSE' if what == 'rmse' else 'improvement'}"
                         f" vs {key} (mean ± std over {len(spec.seeds)} seeds)", fontsize=10)
            files.append(_save_figure(fig, out_dir / f"{what}_vs_{key.replace('.', '_')}.png"))
    return files


# ---- command line ----------------------------------------------------------------------------


def default_out_dir(spec: SweepSpec) -> Path:
    """``results/sweep-<name>``: stable, so rerunning the same command resumes."""
    return Path("results") / f"sweep-{spec.name}"


def main_sweep(args) -> int:
    """``fgnav sweep``: exit 0 when every task succeeded, 1 when some failed (their records and
    the aggregates are written), 2 on a bad grid file, 130 when interrupted."""
    tty = sys.stderr.isatty() and not args.quiet

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    spec = load_grid(args.grid)
    out = args.out or default_out_dir(spec)

    def on_term(signum, frame):  # `kill` (a batch system's stop) ends like Ctrl-C
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        res = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler,
                        retry_failed=args.retry_failed, progress=tty, figures=args.figures,
                        say=say)
    finally:
        signal.signal(signal.SIGTERM, old)
    if res.interrupted:
        print(f"fgnav sweep: interrupted; {res.n_skipped + res.n_run} of {res.n_tasks} tasks"
              f" recorded in {res.out_dir}/records; run the same command again to resume",
              file=sys.stderr)
        return 130
    print((res.out_dir / "aggregate.md").read_text())
    n_failed = res.n_failed_total
    print(f"wrote {res.out_dir}/: {res.n_tasks} tasks ({res.n_skipped} from earlier runs,"
          f" {res.n_run} run now), aggregate.csv, aggregate.md, {len(res.files) - 2} figures")
    if n_failed:
        print(f"fgnav sweep: {n_failed} task(s) failed; their records hold the errors"
              " (rerun with --retry-failed to try them again)", file=sys.stderr)
        return 1
    return 0
