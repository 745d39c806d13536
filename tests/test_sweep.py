"""``fgnav sweep``: a real interruption and resume on a 2-worker local Dask cluster, failed tasks
recorded with their error, aggregates recomputed from the records, grid-file validation."""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fgnav.cli import main
from fgnav.scenario import SCENARIO_DIR
from fgnav.sweep import (
    RECORD_FORMAT,
    aggregate,
    expand_tasks,
    load_grid,
    load_records,
    task_id,
)

pytest.importorskip("distributed")

QUICK_GRID = SCENARIO_DIR / "sweep_quick.toml"


def _sweep_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "fgnav.cli", "sweep", *map(str, args)]


def _snapshot(out: Path) -> dict[str, tuple[str, int]]:
    """task id -> (sweep_run_id, mtime in ns) of every record."""
    snap = {}
    for p in (out / "records").glob("*.json"):
        snap[p.stem] = (json.loads(p.read_text())["sweep_run_id"], p.stat().st_mtime_ns)
    return snap


@pytest.fixture(scope="module")
def quick_sweep(tmp_path_factory):
    """sweep_quick.toml on 2 workers, interrupted by SIGINT (as Ctrl-C) right after its first
    record appears, then resumed by the same command."""
    out = tmp_path_factory.mktemp("sweep") / "quick"
    cmd = _sweep_cmd(QUICK_GRID, "--workers", 2, "--out", out)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120.0
    while proc.poll() is None and time.monotonic() < deadline:
        if list((out / "records").glob("*.json")):
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err1 = proc.communicate(timeout=60)
    first = _snapshot(out)
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    return {"out": out, "rc1": proc.returncode, "err1": err1, "first": first,
            "rc2": second.returncode, "out2": second.stdout, "err2": second.stderr}


def test_interrupted_sweep_resumes_without_rerunning(quick_sweep):
    s = quick_sweep
    assert s["rc1"] == 130, s["err1"]
    assert "interrupted" in s["err1"]
    spec = load_grid(QUICK_GRID)
    ids = {t.task_id for t in expand_tasks(spec)}
    assert len(ids) == 4  # 2 grid points x 2 seeds
    assert 1 <= len(s["first"]) < len(ids), "the interruption came too late to test resuming"
    assert s["rc2"] == 0, s["err2"]
    assert f"{len(s['first'])} already recorded" in s["err2"]
    after = _snapshot(s["out"])
    assert set(after) == ids  # exactly one record per grid point x seed
    assert not [p for p in (s["out"] / "records").iterdir() if p.suffix != ".json"]
    for tid, (run_id, mtime) in s["first"].items():  # nothing finished was run again
        assert after[tid] == (run_id, mtime)
    new_runs = {after[t][0] for t in ids - set(s["first"])}
    assert len(new_runs) == 1 and new_runs.isdisjoint({r for r, _ in s["first"].values()})
    recs = load_records(s["out"])
    assert {(r["point"]["gnss.host_visible"], r["seed"]) for r in recs.values()} == {
        (8, 1), (8, 2), (3, 1), (3, 2)}
    for r in recs.values():
        assert r["format"] == RECORD_FORMAT and r["status"] == "ok" and r["attempt"] == 1
        assert r["errors"] == []
        assert {row["name"] for row in r["results"]} == set(spec.pipelines)
        assert r["scenario"]["duration_s"] == 90.0 and r["scenario"]["seed"] == r["seed"]


def test_aggregate_files_match_the_records(quick_sweep):
    out = quick_sweep["out"]
    spec = load_grid(QUICK_GRID)
    recs = list(load_records(out).values())
    with open(out / "aggregate.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["gnss.host_visible"], r["pipeline"]) for r in rows] == [
        (str(hv), p) for hv in (8, 3) for p in spec.pipelines]

    def host(rec, name):
        return next(r["host"] for r in rec["results"] if r["name"] == name)

    for row in rows:
        sel = [r for r in recs if r["point"]["gnss.host_visible"] == int(row["gnss.host_visible"])]
        assert int(row["n_seeds"]) == len(sel) == 2 and int(row["n_missing"]) == 0
        rmse = np.array([host(r, row["pipeline"])["rmse_3d_m"] for r in sel])
        x = np.array([host(r, row["pipeline"])["rmse_ecef_m"]["x"] for r in sel])
        ref = np.array([host(r, spec.reference)["rmse_3d_m"] for r in sel])
        rtol = 1e-12  # the CSV holds repr() of the floats
        assert math.isclose(float(row["rmse_3d_m_mean"]), rmse.mean(), rel_tol=rtol)
        assert math.isclose(float(row["rmse_3d_m_std"]), rmse.std(ddof=1), rel_tol=rtol)
        assert math.isclose(float(row["rmse_x_m_mean"]), x.mean(), rel_tol=rtol)
        assert math.isclose(float(row["factor_3d_mean"]), (ref / rmse).mean(), rel_tol=rtol)
        assert math.isclose(float(row["factor_3d_std"]), (ref / rmse).std(ddof=1), rel_tol=rtol)
    md = (out / "aggregate.md").read_text()
    table = [ln for ln in md.splitlines() if ln.startswith("| ") and "pipeline" not in ln]
    assert len(table) == 6
    assert "±" in table[0] and f"factor 3D vs {spec.reference}" in md
    for name in ("rmse_vs_gnss_host_visible.png", "improvement_vs_gnss_host_visible.png"):
        assert (out / name).stat().st_size > 10_000
    manifest = json.loads((out / "sweep.json").read_text())
    assert len(manifest["tasks"]) == 4 and manifest["grid_toml"] == QUICK_GRID.read_text()


def test_failed_task_is_recorded_and_the_sweep_finishes(tmp_path, capsys):
    # 30 of the 36 satellites pass validation (<= constellation size) but the sky never has
    # 30 above the mask: simulate() raises a ScenarioError inside the worker, at run time.
    grid = tmp_path / "fail.toml"
    grid.write_text('base = "quick"\nduration_s = 20.0\nwarmup_s = 5.0\nseeds = [1]\n'
                    'pipelines = ["tc:none"]\n[grid]\n"gnss.host_visible" = [8, 30]\n')
    out = tmp_path / "out"
    rc = main(["sweep", str(grid), "--workers", "2", "--out", str(out), "-q", "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 1 and "1 task(s) failed" in err
    recs = {r["point"]["gnss.host_visible"]: r for r in load_records(out).values()}
    assert set(recs) == {8, 30}
    assert recs[8]["status"] == "ok" and recs[8]["results"][0]["name"] == "tc:none"
    bad = recs[30]
    assert bad["status"] == "failed" and bad["results"] == []
    (e,) = bad["errors"]
    assert e["stage"] == "simulate" and e["type"] == "ScenarioError"
    assert "gnss.host_visible" in e["message"] and "30 satellites requested" in e["message"]
    assert "Traceback" in e["traceback"] and "select_visible" in e["traceback"]
    with open(out / "aggregate.csv", newline="") as fh:
        rows = {r["gnss.host_visible"]: r for r in csv.DictReader(fh)}
    assert rows["8"]["n_seeds"] == "1" and rows["8"]["rmse_3d_m_std"] == ""
    assert rows["30"]["n_seeds"] == "0" and rows["30"]["n_missing"] == "1"
    assert rows["30"]["rmse_3d_m_mean"] == ""

    # A failed task is finished: rerunning runs nothing; --retry-failed runs it again.
    assert main(["sweep", str(grid), "--out", str(out), "-q", "--no-figures"]) == 1
    assert load_records(out)[bad["task_id"]]["attempt"] == 1
    assert main(["sweep", str(grid), "--workers", "1", "--out", str(out), "-q", "--no-figures",
                 "--retry-failed"]) == 1
    again = load_records(out)
    assert again[bad["task_id"]]["attempt"] == 2
    assert again[recs[8]["task_id"]]["sweep_run_id"] == recs[8]["sweep_run_id"]


GOOD = {"base": '"quick"', "duration_s": "20.0", "warmup_s": "5.0", "seeds": "[1]",
        "pipelines": '["tc:none", "ekf:none"]'}


@pytest.mark.parametrize(
    ("change", "grid", "key"),
    [
        ({"pipelinez": '["tc:none"]'}, "", "pipelinez"),
        ({"pipelines": '["ekf:nope"]'}, "", "ekf:nope"),
        ({"reference": '"ekf:oracle"'}, "", "reference"),
        ({"seeds": "[]"}, "", "seeds"),
        ({"seeds": "[1, 1]"}, "", "seeds"),
        ({"base": '"no_such_scenario"'}, "", "base"),
        ({"warmup_s": "30.0"}, "", "warmup_s"),
        ({}, '[grid]\n"gnss.host_visibl" = [8, 6]\n', "gnss.host_visibl"),
        ({}, '[grid]\n"uwb.nlos_links" = [2, 12]\n', "uwb.nlos_links"),
        ({}, '[grid]\n"uwb.nlos_links" = []\n', "uwb.nlos_links"),
        ({}, '[grid]\nseed = [1, 2]\n', "grid.seed"),
        ({}, '[grid.gnss]\nhost_visible = [8, 8]\n', "gnss.host_visible"),
        ({}, '[set]\n"uwb.sigma_m" = "big"\n', "uwb.sigma_m"),
        ({}, '[set]\n"imu.rate_hz" = 7.0\n', "imu.rate_hz"),
        ({}, '[grid]\n"gnss.host_visible" = [8]\n[set]\n"gnss.host_visible" = 6\n',
         "gnss.host_visible"),
    ],
    ids=["unknown-top-key", "unknown-pipeline", "reference-not-run", "no-seeds",
         "repeated-seed", "unknown-base", "warmup-too-long", "unknown-grid-key",
         "impossible-grid-value", "empty-grid-values", "seed-in-grid", "repeated-grid-value",
         "bad-type-in-set", "cross-check-in-set", "key-in-grid-and-set"],
)
def test_bad_grid_exits_2_naming_the_key(tmp_path, capsys, change, grid, key):
    top = {**GOOD, **change}
    path = tmp_path / "bad.toml"
    path.write_text("".join(f"{k} = {v}\n" for k, v in top.items()) + grid)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err
    assert not out.exists()  # refused before any task ran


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


def test_aggregate_statistics_on_synthetic_records(tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text('base = "quick"\nduration_s = 20.0\nwarmup_s = 5.0\nseeds = [1, 2, 3]\n'
                    'pipelines = ["ekf:none", "ekf:oracle"]\n[grid]\n"gnss.host_visible" = [8]\n')
    spec = load_grid(grid)
    tasks = expand_tasks(spec)

    def row(name, r3, x):
        return {"name": name, "mode": "causal", "runtime_s": 1.0,
                "host": {"rmse_3d_m": r3, "rmse_ecef_m": {"x": x, "y": 1.0, "z": 1.0},
                         "nees_pos_mean": 3.0}}

    ref3, ora3 = [10.0, 20.0, 40.0], [1.0, 2.0, 8.0]
    recs = {t.task_id: {"status": "ok", "results": [row("ekf:none", ref3[i], 4.0),
                                                     row("ekf:oracle", ora3[i], 2.0)]}
            for i, t in enumerate(tasks)}
    recs.pop(tasks[2].task_id)  # seed 3 missing (e.g. failed): 2 seeds aggregated
    rows = {r["pipeline"]: r for r in aggregate(spec, tasks, recs)}
    o = rows["ekf:oracle"]
    assert o["n_seeds"] == 2 and o["n_missing"] == 1
    assert o["rmse_3d_m_mean"] == pytest.approx(1.5)
    assert o["rmse_3d_m_std"] == pytest.approx(np.sqrt(0.5))  # ddof = 1
    assert o["factor_3d_mean"] == pytest.approx(10.0) and o["factor_3d_std"] == 0.0
    assert o["factor_x_mean"] == pytest.approx(2.0)
    assert rows["ekf:none"]["factor_3d_mean"] == 1.0


def test_a_dask_level_failure_becomes_a_failed_record(tmp_path):
    """What Dask itself raises (here: a task function that fails outside run_task's own
    error capture) is turned into a failed record with type, message and traceback."""
    from distributed import Client, LocalCluster

    from fgnav.sweep import _dask_failure

    grid = tmp_path / "g.toml"
    grid.write_text('base = "quick"\nduration_s = 20.0\nwarmup_s = 5.0\nseeds = [1]\n'
                    'pipelines = ["tc:none"]\n')
    (task,) = expand_tasks(load_grid(grid))
    with LocalCluster(n_workers=1, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        fut = client.submit(int, "not a number")
        with pytest.raises(ValueError) as info:
            fut.result()
        rec = _dask_failure(task, fut, info.value)
    assert rec["status"] == "failed" and rec["task_id"] == task.task_id
    (e,) = rec["errors"]
    assert e["stage"] == "dask" and e["type"] == "ValueError" and "not a number" in e["message"]
    assert "ValueError" in e["traceback"]


def test_sweep_on_an_existing_scheduler(tmp_path):
    """--scheduler: the same code on a scheduler it did not start (in-process here, cheap)."""
    from distributed import LocalCluster

    from fgnav.sweep import run_sweep

    grid = tmp_path / "g.toml"
    grid.write_text('base = "quick"\nduration_s = 20.0\nwarmup_s = 5.0\nseeds = [1, 2]\n'
                    'pipelines = ["tc:none"]\n')
    spec = load_grid(grid)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                      dashboard_address=":0") as cluster:
        res = run_sweep(spec, tmp_path / "out", scheduler=cluster.scheduler_address,
                        figures=False)
        assert cluster.scheduler.status.name == "running"  # left running for its owner
    assert (res.n_tasks, res.n_ok, res.n_failed_total, res.interrupted) == (2, 2, 0, False)
    recs = load_records(tmp_path / "out")
    assert {r["seed"] for r in recs.values()} == {1, 2}
    assert all(r["worker"]["address"] for r in recs.values())


def test_bench_writes_bench_json(tmp_path, capsys):
    """``fgnav bench`` on a short run: every section, ratios and real-time factors present."""
    out = tmp_path / "bench.json"
    assert main(["bench", "quick", "--duration", "70", "--pipelines",
                 "tc:none,ekf:none,ekf:irwgh", "--rwgh-epochs", "5", "-q", "-o", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["complete"] is True and doc["duration_s"] == 70.0 and doc["total_wall_s"] > 0
    assert doc["machine"]["cpu_count"] >= 1 and doc["machine"]["numpy"] == np.__version__
    assert set(doc["simulate"]["stages_s"]) >= {"GNSS", "UWB"}
    assert {n: p["status"] for n, p in doc["pipelines"].items()} == {
        "tc:none": "ok", "ekf:none": "ok", "ekf:irwgh": "ok"}
    assert doc["graph"]["status"] == "skipped"
    r = doc["rwgh"]
    assert r["n_epochs"] == 5 and (r["classic"]["n_solves"], r["improved"]["n_solves"]) == (
        382, 141)
    assert doc["ratios"]["rwgh_improved_over_classic_median"] == pytest.approx(
        r["improved"]["median_us"] / r["classic"]["median_us"])
    rtf = doc["real_time_factors"]
    assert rtf["ekf:none"] == pytest.approx(70.0 / doc["pipelines"]["ekf:none"]["wall_s"])
    assert "total wall time" in capsys.readouterr().out


def test_bench_graph_ratios_pick_the_ekf_of_the_same_input():
    from fgnav.bench import _ratios

    ok = {"status": "ok"}
    doc = {
        "rwgh": {"improved": {"median_us": 1.0, "mean_us": 1.0},
                 "classic": {"median_us": 2.0, "mean_us": 2.0}},
        "pipelines": {"ekf:none": {**ok, "wall_s": 4.0}, "ekf:irwgh": {**ok, "wall_s": 10.0}},
        "wingmen_ekf": {"wall_s": 6.0},
        "graph": {"pipelines": {"isam2:irwgh": {**ok, "wall_s": 20.0},
                                "isam2:acauchy": {**ok, "wall_s": 12.0},
                                "swarm-sliding:acauchy": {**ok, "wall_s": 50.0},
                                "batch:gnc": {"status": "failed"}}},
    }
    over = _ratios(doc)["graph_over_ekf_wall"]
    assert over == {"isam2:irwgh / ekf:irwgh": 2.0, "isam2:acauchy / ekf:none": 3.0,
                    "swarm-sliding:acauchy / (ekf:none + wingmen EKFs)": 5.0}
