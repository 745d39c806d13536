"""``fgnav bench`` on a short run, and its graph-over-EKF ratios."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fgnav.cli import main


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
