"""Sweep grid expansion, record checks and aggregation on synthetic records (no Dask cluster:
every task of these grids has a record, so nothing is run)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from fgnav.jsonio import jsonable, write_json
from fgnav.sweep import (
    RECORD_FORMAT,
    aggregate,
    execute_sweep,
    expand_tasks,
    load_grid,
    load_records,
    local_workers,
    record_problem,
    run_sweep,
    task_id,
    write_record,
)


def _row(name: str, r3: float | None, x: float | None = 1.0, *, mode: str = "causal") -> dict:
    return {"name": name, "mode": mode, "runtime_s": 1.0,
            "host": {"rmse_3d_m": r3, "rmse_ecef_m": {"x": x, "y": 1.0, "z": 1.0},
                     "nees_pos_mean": 3.0}}


def _record(task, results, *, status: str = "ok") -> dict:
    return {"format": RECORD_FORMAT, "task_id": task.task_id, "status": status,
            "point": task.point, "seed": task.seed, "results": results, "errors": [],
            "attempt": 1, "sweep_run_id": "test"}


@pytest.fixture
def spec3(tmp_path):
    """One grid point x 3 seeds, reference ekf:none."""
    grid = tmp_path / "g.toml"
    grid.write_text('base = "quick"\nduration_s = 20.0\nwarmup_s = 5.0\nseeds = [1, 2, 3]\n'
                    'pipelines = ["ekf:none", "ekf:oracle"]\n[grid]\n"gnss.host_visible" = [8]\n')
    return load_grid(grid)


def _good_records(tasks) -> dict:
    ref3, ora3 = [10.0, 20.0, 40.0], [1.0, 2.0, 8.0]
    return {t.task_id: _record(t, [_row("ekf:none", ref3[i], 4.0),
                                   _row("ekf:oracle", ora3[i], 2.0)])
            for i, t in enumerate(tasks)}


def test_task_ids_are_stable_and_independent_of_spelling(tmp_path):
    a = tmp_path / "a.toml"
    b = tmp_path / "b.toml"
    a.write_text('base = "quick"\nduration_s = 20\nseeds = 2\npipelines = ["tc:none"]\n'
                 'warmup_s = 5\n[grid]\n"uwb.nlos_links" = [2, 3]\n')
    b.write_text('description = "same tasks"\nbase = "quick"\nduration_s = 20.0\nseeds = [1, 2]\n'
                 'pipelines = ["tc:none"]\nwarmup_s = 5.0\n[grid.uwb]\nnlos_links = [2, 3]\n')
    ta, tb = expand_tasks(load_grid(a)), expand_tasks(load_grid(b))
    assert [t.task_id for t in ta] == [t.task_id for t in tb]
    assert len({t.task_id for t in ta}) == 4
    assert [(t.point["uwb.nlos_links"], t.seed) for t in ta] == [(2, 1), (2, 2), (3, 1), (3, 2)]
    t0 = ta[0]
    assert task_id(t0.scenario, ["tc:none"], 5.0) == t0.task_id
    assert task_id(t0.scenario, ["tc:none", "ekf:none"], 5.0) != t0.task_id
    assert task_id(t0.scenario, ["tc:none"], 6.0) != t0.task_id


def test_aggregate_statistics_on_synthetic_records(spec3):
    tasks = expand_tasks(spec3)
    recs = _good_records(tasks)
    recs.pop(tasks[2].task_id)  # seed 3 missing (e.g. not run): 2 seeds aggregated
    agg = aggregate(spec3, tasks, recs)
    assert (agg.n_tasks, agg.n_ok, agg.n_failed, agg.n_not_run, agg.skipped) == (3, 2, 0, 1, {})
    rows = {r["pipeline"]: r for r in agg.rows}
    o = rows["ekf:oracle"]
    assert (o["n_seeds"], o["n_missing"], o["n_nonfinite"]) == (2, 1, 0)
    assert o["rmse_3d_m_mean"] == pytest.approx(1.5)
    assert o["rmse_3d_m_std"] == pytest.approx(np.sqrt(0.5))  # ddof = 1
    assert o["factor_3d_mean"] == pytest.approx(10.0) and o["factor_3d_std"] == 0.0
    assert o["factor_x_mean"] == pytest.approx(2.0)
    assert o["nees_pos_mean_mean"] == 3.0
    assert rows["ekf:none"]["factor_3d_mean"] == 1.0


def test_a_null_rmse_is_left_out_of_the_mean_and_the_count(spec3):
    """One seed's null (non-finite) RMSE: statistics over the 2 finite seeds, counted apart."""
    tasks = expand_tasks(spec3)
    recs = _good_records(tasks)
    recs[tasks[1].task_id]["results"][1] = _row("ekf:oracle", None, None)  # seed 2 diverged
    o = {r["pipeline"]: r for r in aggregate(spec3, tasks, recs).rows}["ekf:oracle"]
    assert (o["n_seeds"], o["n_missing"], o["n_nonfinite"]) == (2, 0, 1)
    assert o["rmse_3d_m_mean"] == pytest.approx(4.5)  # seeds 1 and 3: 1 and 8 m
    assert o["rmse_3d_m_std"] == pytest.approx(np.std([1.0, 8.0], ddof=1))
    assert o["factor_3d_mean"] == pytest.approx(np.mean([10.0, 5.0]))
    assert o["rmse_x_m_mean"] == pytest.approx(2.0)

    # A null reference: that seed's factor is left out, its RMSE stays in.
    recs = _good_records(tasks)
    recs[tasks[0].task_id]["results"][0] = _row("ekf:none", None, None)
    rows = {r["pipeline"]: r for r in aggregate(spec3, tasks, recs).rows}
    o = rows["ekf:oracle"]
    assert o["n_seeds"] == 3 and o["rmse_3d_m_mean"] == pytest.approx(11.0 / 3.0)
    assert o["factor_3d_mean"] == pytest.approx(np.mean([10.0, 5.0]))
    assert rows["ekf:none"]["n_nonfinite"] == 1


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (lambda r: r["results"][0]["host"].update(rmse_3d_m="1.5"), "rmse_3d_m"),
        (lambda r: r["results"][0]["host"].pop("rmse_3d_m"), "rmse_3d_m"),
        (lambda r: r["results"][1]["host"]["rmse_ecef_m"].pop("y"), "rmse_ecef_m.y"),
        (lambda r: r["results"][0].pop("host"), "host"),
        (lambda r: r["results"][0].update(name=3), "name"),
        (lambda r: r["results"][0].update(runtime_s=True), "runtime_s"),
        (lambda r: r["results"][0]["host"].update(nees_pos_mean=[1.0]), "nees_pos_mean"),
        (lambda r: r.update(results={"ekf:none": 1.0}), "results"),
        (lambda r: r.pop("results"), "results"),
        (lambda r: r.update(status="done"), "status"),
        (lambda r: r["results"].append("row"), "results[2]"),
    ],
    ids=["string-rmse", "missing-rmse", "missing-axis", "missing-host", "numeric-name",
         "bool-runtime", "list-nees", "results-not-list", "no-results", "bad-status",
         "row-not-object"],
)
def test_record_problem_names_the_key(spec3, change, key):
    (t, *_) = expand_tasks(spec3)
    rec = _good_records([t])[t.task_id]
    assert record_problem(rec) is None
    change(rec)
    problem = record_problem(rec)
    assert problem is not None and key in problem


def test_a_malformed_record_is_skipped_with_a_warning_naming_the_file(spec3, tmp_path, capsys):
    out = tmp_path / "out"
    tasks = expand_tasks(spec3)
    recs = _good_records(tasks)
    recs[tasks[0].task_id]["results"][1]["host"]["rmse_3d_m"] = "fast"
    del recs[tasks[2].task_id]["results"][0]["host"]["rmse_ecef_m"]
    for rec in recs.values():
        write_record(out, rec)
    warnings = []
    res = execute_sweep(spec3, out, figures=False, warn=warnings.append)  # nothing to run
    assert res.n_run == 0 and res.n_unsuccessful == 2
    assert set(res.aggregate.skipped) == {tasks[0].task_id, tasks[2].task_id}
    assert len(warnings) == 2
    w0 = next(w for w in warnings if tasks[0].task_id in w)
    assert str(out / "records" / f"{tasks[0].task_id}.json") in w0 and "'fast'" in w0
    assert "rmse_ecef_m" in next(w for w in warnings if tasks[2].task_id in w)
    md = (out / "aggregate.md").read_text()
    assert "skipped records: 2." in md and f"`records/{tasks[0].task_id}.json`" in md
    with open(out / "aggregate.csv", newline="") as fh:
        rows = {r["pipeline"]: r for r in csv.DictReader(fh)}
    assert rows["ekf:oracle"]["n_seeds"] == "1" and rows["ekf:oracle"]["n_missing"] == "2"
    assert float(rows["ekf:oracle"]["rmse_3d_m_mean"]) == 2.0  # seed 2 alone

    # The command: exit status 1 (not every task succeeded), the warning on stderr.
    rc = run_sweep(spec3.path, workers=None, scheduler=None, out=out, retry_failed=False,
                   figures=False, progress=False)
    err = capsys.readouterr().err
    assert rc == 1
    assert f"fgnav sweep: warning: {out / 'records' / tasks[0].task_id}.json" in err
    assert "2 task(s) failed" in err


def test_an_ok_record_without_results_counts_as_failed(spec3, tmp_path, capsys):
    out = tmp_path / "out"
    tasks = expand_tasks(spec3)
    recs = _good_records(tasks)
    recs[tasks[1].task_id]["results"] = []
    for rec in recs.values():
        write_record(out, rec)
    agg = aggregate(spec3, tasks, load_records(out))
    assert (agg.n_ok, agg.n_failed, agg.skipped) == (2, 1, {})
    assert all(r["n_seeds"] == 2 and r["n_missing"] == 1 for r in agg.rows)
    rc = run_sweep(spec3.path, workers=None, scheduler=None, out=out, retry_failed=False,
                   figures=False, progress=False)
    assert rc == 1 and "1 task(s) failed" in capsys.readouterr().err
    assert "Tasks: 3 (2 ok, 1 failed, 0 not run)" in (out / "aggregate.md").read_text()


def test_records_of_other_tasks_and_foreign_files_are_ignored(spec3, tmp_path):
    out = tmp_path / "out"
    tasks = expand_tasks(spec3)
    for rec in _good_records(tasks).values():
        write_record(out, rec)
    folder = out / "records"
    (folder / "0123456789abcdef.json").write_text(json.dumps(
        {"format": RECORD_FORMAT, "task_id": "0123456789abcdef", "status": "ok",
         "results": "garbage"}))  # valid, of no task of this grid
    (folder / "notes.json").write_text("{not json")
    (folder / f"{tasks[0].task_id}x.json").write_text(json.dumps(
        {"format": RECORD_FORMAT, "task_id": tasks[0].task_id}))  # name != task id
    recs = load_records(out)
    assert set(recs) == {t.task_id for t in tasks} | {"0123456789abcdef"}
    agg = aggregate(spec3, tasks, recs)
    assert (agg.n_ok, agg.skipped) == (3, {})


@pytest.mark.parametrize(("requested", "n_tasks", "expected"),
                         [(6, 2, 2), (2, 6, 2), (1, 1, 1), (3, 0, 1)])
def test_local_workers_are_capped_at_the_tasks(requested, n_tasks, expected):
    assert local_workers(requested, n_tasks) == expected


def test_local_workers_default_and_bad_value():
    assert 1 <= local_workers(None, 1000) <= 1000
    assert local_workers(None, 1) == 1
    with pytest.raises(ValueError, match="workers"):
        local_workers(0, 3)


def test_jsonable_and_write_json(tmp_path):
    doc = {1: np.float64("nan"), "a": (np.int64(3), np.array([1.0, np.inf])), "b": -math.inf}
    assert jsonable(doc) == {"1": None, "a": [3, [1.0, None]], "b": None}
    p = write_json(tmp_path / "d.json", doc)
    assert json.loads(p.read_text()) == jsonable(doc)
    with pytest.raises(TypeError):
        write_json(tmp_path / "bad.json", {"x": object()})
    assert sorted(x.name for x in tmp_path.iterdir()) == ["d.json"]  # nothing half-written
