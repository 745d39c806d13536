"""`fgnav run`: the run folder, the report schema, thesis-style tables, figures, CLI errors."""

from __future__ import annotations

import json

import pytest

from fgnav.cli import main
from fgnav.measurements import save_dataset


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    rc = main(["run", "quick", "--duration", "90", "--seed", "2", "--pipelines",
               "tc:none,ekf:none,ekf:detect,ekf:oracle,isam2:flag", "--out", str(out), "-q"])
    assert rc == 0
    return out


def test_report_json_schema(run_dir):
    rep = json.loads((run_dir / "report.json").read_text())
    for key in ("fgnav_version", "scenario", "seed", "duration_s", "pipelines", "warmup_s"):
        assert key in rep
    assert rep["seed"] == 2 and rep["duration_s"] == 90.0
    assert rep["scenario"]["gnss"]["host_visible"] == 8
    names = [(p["name"], p["mode"]) for p in rep["pipelines"]]
    assert ("isam2:flag", "causal") in names and ("isam2:flag", "smoothed") in names
    for p in rep["pipelines"]:
        assert {"name", "estimator", "nlos", "mode", "host", "runtime_s"} <= set(p)
        assert p["mode"] in ("causal", "smoothed")
        h = p["host"]
        assert set(h["rmse_ecef_m"]) == {"x", "y", "z"} and set(h["rmse_enu_m"]) == {"e", "n", "u"}
        assert h["rmse_3d_m"] > 0 and "nees_pos_mean" in h
    det = next(p for p in rep["pipelines"] if p["name"] == "ekf:detect")
    assert {"precision", "recall", "mean_delay_s"} <= set(det["nlos_detection"])
    assert det["distance_rmse_m"]["reference"] == "true distance"
    oracle = next(p for p in rep["pipelines"] if p["name"] == "ekf:oracle")
    assert oracle["reads_truth"] is True
    ekf = next(p for p in rep["pipelines"] if p["name"] == "ekf:none")
    assert len(ekf["uavs"]) == 10


def test_report_md_has_thesis_table_and_figures(run_dir):
    md = (run_dir / "report.md").read_text()
    assert "thesis Table 7.1" in md and "| x |" in md and "3.5452" in md
    for fig in ("errors_xyz.png", "error_cdf.png", "nlos_timeline.png", "distances.png",
                "trajectory.png"):
        p = run_dir / fig
        assert p.is_file() and p.stat().st_size > 10_000
    assert not list(run_dir.glob(".*.tmp"))


def test_run_on_a_dataset_file_and_bad_pipeline(tmp_path, quick_ds, capsys):
    p = save_dataset(quick_ds, tmp_path / "q.npz")
    out = tmp_path / "r"
    assert main(["run", "--dataset", str(p), "--pipelines", "tc:none", "--out", str(out),
                 "--no-figures", "-q"]) == 0
    assert json.loads((out / "report.json").read_text())["scenario"]["name"] == "quick"
    assert main(["run", "quick", "--pipelines", "ekf:bogus", "--out", str(out)]) == 2
    assert "ekf:bogus" in capsys.readouterr().err


def test_uav_table_lists_every_uav_of_joint_swarm_rows():
    from fgnav.report import format_uav_table

    def uavs(*rmse):
        return [{"uav": i, "rmse_3d_m": e} for i, e in enumerate(rmse)]

    rows = [
        {"name": "ekf:oracle", "estimator": "ekf", "mode": "causal", "uavs": uavs(0.3, 0.4, 0.6)},
        {"name": "isam2:oracle", "estimator": "isam2", "mode": "causal", "uavs": uavs(0.2)},
        {"name": "swarm-sliding:oracle", "estimator": "swarm-sliding", "mode": "causal",
         "uavs": uavs(0.25, 0.3, 0.5)},
    ]
    lines = format_uav_table(rows).splitlines()
    assert lines[0].startswith("| pipeline | mode | host | w1 | w2 | wingmen mean |")
    assert lines[2] == "| wingmen's own EKFs | causal | - | 0.400 | 0.600 | 0.500 |"
    assert lines[3] == "| swarm-sliding:oracle | causal | 0.250 | 0.300 | 0.500 | 0.400 |"
    assert len(lines) == 4  # the host-centric graph has no wingman estimates of its own
    assert format_uav_table(rows[:2]) == ""
