"""A dataset of measurements only (no truth, no simulator provenance) runs every pipeline
that does not read truth, and the report says that no truth was given."""

import json

import numpy as np
import pytest

from fgnav.cli import main
from fgnav.measurements import load_dataset, save_dataset
from fgnav.pipelines import catalogue, resolve_names
from fgnav.scenario import load_scenario
from fgnav.sim import simulate

# One of every estimator and every NLOS handling that does not read truth.
SUBSET = ("tc:none,ekf:none,ekf:detect,ekf:rwgh,ekf:irwgh,isam2:flag,fixedlag:irwgh,"
          "sliding:huber,batch:gnc,swarm-fixedlag:acauchy,swarm-batch:dcs,isam2:tukey,"
          "swarm-isam2:gm,swarm-sliding:cauchy,batch:atukey")


@pytest.fixture(scope="module")
def log_file(tmp_path_factory):
    ds = simulate(load_scenario("quick", duration_s=62.0, seed=5)).without_truth()
    assert ds.truth is None and ds.scenario is None
    path = save_dataset(ds, tmp_path_factory.mktemp("log") / "log.npz")
    with np.load(path, allow_pickle=False) as z:
        assert not [k for k in z.files if k.startswith("truth_")]
        assert "scenario_toml" not in z.files
    return path


def test_subset_covers_every_estimator_and_handling():
    specs = [catalogue()[n] for n in SUBSET.split(",")]
    assert {s.estimator for s in specs} == {s.estimator for s in catalogue().values()}
    assert ({s.nlos for s in specs}
            == {s.nlos for s in catalogue().values() if not s.reads_truth})


def test_measurements_only_run_reports_no_truth(log_file, tmp_path, capsys):
    assert load_dataset(log_file).truth is None
    out = tmp_path / "run"
    assert main(["run", "--dataset", str(log_file), "--pipelines", SUBSET, "--out", str(out),
                 "-q"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["truth"] is False and "no truth was given" in rep["evaluation"]
    assert rep["scenario"] is None
    names = {p["name"] for p in rep["pipelines"]}
    assert names == set(SUBSET.split(","))
    for p in rep["pipelines"]:
        assert p["status"] == "ok", p
        assert "rmse_3d_m" not in p["host"] and p["host"]["n_epochs"] > 0
        if p["mode"] == "causal":  # smoothed rows carry no covariances (null)
            assert p["host"]["pos_sd_3d_m_mean"] > 0.0
        # residual consistency, truth-free: pseudorange chi2/dof near 1 for a sane solution
        assert 0.2 < p["health"]["gnss_chi2_dof_median"] < 9.0, p["name"]
    assert "no truth was given" in (out / "report.md").read_text()
    assert (out / "trajectory.png").is_file()


def test_default_set_without_truth_leaves_out_the_oracle():
    names = resolve_names(None, truth=False)
    assert names and not any(catalogue()[n].reads_truth for n in names)
    assert "ekf:oracle" in resolve_names(None, truth=True)


def test_oracle_refuses_a_dataset_without_truth(log_file, tmp_path, capsys):
    rc = main(["run", "--dataset", str(log_file), "--pipelines", "ekf:oracle", "--out",
               str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "ekf:oracle" in err and "no truth" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_every_pipeline_runs_without_truth(log_file, tmp_path):
    out = tmp_path / "all"
    assert main(["run", "--dataset", str(log_file), "--pipelines", "all", "--out", str(out),
                 "-q", "--no-figures"]) == 0
    rep = json.loads((out / "report.json").read_text())
    expected = {n for n, s in catalogue().items() if not s.reads_truth}
    assert {p["name"] for p in rep["pipelines"]} == expected
    assert all(p["status"] == "ok" for p in rep["pipelines"])
