"""The libRSF reference datasets end to end through ``fgnav run --dataset ... --truth ...``.

The pinned numbers were measured on these files; the pipelines are deterministic (no random
draw), so the tolerances only cover floating-point differences between BLAS builds
(1 mm indoors, 5 cm on the 1.7 km Berlin track), not run-to-run noise.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from fgnav.apps import realdata
from fgnav.cli import main
from fgnav.errors import SolverError

DATA = Path(__file__).resolve().parents[1] / "data" / "librsf"
LAB = DATA / "indoor_uwb_labyrinth"
BERLIN = DATA / "smartloc_berlin_potsdamer_platz"


def _run(tmp_path, folder, stem, pipelines):
    out = tmp_path / "run"
    rc = main(["run", "--dataset", str(folder / f"{stem}_Input.txt"), "--truth",
               str(folder / f"{stem}_GT.txt"), "--pipelines", pipelines, "--out", str(out)])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    return out, {p["name"]: p for p in rep["pipelines"]}


def test_labyrinth_best_rows(tmp_path):
    out, rows = _run(tmp_path, LAB, "Indoor_UWB",
                     "trilat:none,batch:none,batch:atukey,batchcal:dcs,isam2:detect")
    want = {"trilat:none": 0.2095, "batch:none": 0.0936, "batch:atukey": 0.0750,
            "batchcal:dcs": 0.0255}
    for name, rmse in want.items():
        assert rows[name]["rmse_2d_m"] == pytest.approx(rmse, abs=1e-3), name  # 1 mm
        assert rows[name]["coverage"] >= 0.99
    assert rows["batch:atukey"]["rmse_2d_m"] <= 0.085  # target: best robust graph
    assert rows["batchcal:dcs"]["rmse_2d_m"] <= 0.065  # target: with bias and scale
    det = rows["isam2:detect"]["detector"]
    assert det["n_nlos"] == 11 and det["n_flagged"] == 32
    assert det["recall"] == pytest.approx(7 / 11)
    pos = np.loadtxt(out / "positions_batchcal_dcs_smoothed.csv", delimiter=",", skiprows=1)
    assert pos.shape == (233, 3)
    assert (out / "track.png").exists() and (out / "weights.png").exists()


def test_labyrinth_rwgh_and_mixture(tmp_path):
    _, rows = _run(tmp_path, LAB, "Indoor_UWB", "trilat:rwgh,trilat:irwgh,batch:mixture")
    assert rows["trilat:rwgh"]["rmse_2d_m"] == pytest.approx(0.2327, abs=1e-3)  # 1 mm
    assert rows["trilat:irwgh"]["rmse_2d_m"] == pytest.approx(0.2600, abs=1e-3)
    assert rows["batch:mixture"]["rmse_2d_m"] == pytest.approx(0.0314, abs=1e-3)


def test_bad_truth_dimension_exits_2(tmp_path, capsys):
    rc = main(["run", "--dataset", str(LAB / "Indoor_UWB_Input.txt"), "--truth",
               str(BERLIN / "Berlin_Potsdamer_Platz_GT.txt"), "--out", str(tmp_path)])
    assert rc == 2
    assert "3-D truth for a 2-D ranging dataset" in capsys.readouterr().err


def test_unknown_pipeline_exits_2(tmp_path, capsys):
    rc = main(["run", "--dataset", str(LAB / "Indoor_UWB_Input.txt"), "--pipelines",
               "batch:gnc", "--out", str(tmp_path)])
    assert rc == 2
    assert "unknown for this dataset: batch:gnc" in capsys.readouterr().err


@pytest.mark.slow
def test_berlin_best_rows(tmp_path):
    _, rows = _run(tmp_path, BERLIN, "Berlin_Potsdamer_Platz",
                   "spp:none,batch:none,batch:mixture")
    assert rows["spp:none"]["rmse_2d_m"] == pytest.approx(34.57, abs=0.05)  # 5 cm
    assert rows["batch:none"]["rmse_2d_m"] == pytest.approx(18.10, abs=0.05)
    mix = rows["batch:mixture"]
    assert mix["rmse_2d_m"] == pytest.approx(4.95, abs=0.05)
    assert mix["rmse_2d_m"] <= 7.5 and mix["max_2d_m"] <= 15.0  # targets
    assert all(r["coverage"] >= 0.95 for r in rows.values())


@pytest.mark.slow
def test_berlin_best_causal_row(tmp_path):
    """The causal sliding-window mixture (about 2 min)."""
    _, rows = _run(tmp_path, BERLIN, "Berlin_Potsdamer_Platz", "window:mixture")
    r = rows["window:mixture"]
    assert r["mode"] == "causal" and r["coverage"] == 1.0
    assert r["rmse_2d_m"] == pytest.approx(11.45, abs=0.05)  # 5 cm
    assert r["rmse_3d_m"] == pytest.approx(18.87, abs=0.05)
    assert r["rmse_2d_m"] <= 12.0 and r["rmse_3d_m"] <= 22.0  # targets


def test_a_failing_pipeline_is_a_failed_row_and_status_1(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise SolverError("isam2:none: update at epoch 3 failed (test)")

    monkeypatch.setattr(realdata.indoor, "solve_indoor_causal", boom)
    out = tmp_path / "run"
    rc = main(["run", "--dataset", str(LAB / "Indoor_UWB_Input.txt"), "--truth",
               str(LAB / "Indoor_UWB_GT.txt"), "--pipelines", "trilat:none,isam2:none",
               "--out", str(out)])
    assert rc == 1
    rep = json.loads((out / "report.json").read_text())
    bad = [p for p in rep["pipelines"] if p["name"] == "isam2:none"][0]
    assert bad["status"] == "failed" and "epoch 3" in bad["error"]
    assert "isam2:none failed" in (out / "report.md").read_text()
    assert (out / "positions_trilat_none_epoch.csv").exists()


def test_malformed_librsf_file_exits_2_naming_the_line(tmp_path, capsys):
    bad = tmp_path / "in.txt"
    lines = (LAB / "Indoor_UWB_Input.txt").read_text().splitlines()
    lines[5] = lines[5].replace("0.01", "nan", 1)
    bad.write_text("\n".join(lines) + "\n")
    rc = main(["run", "--dataset", str(bad), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"{bad}:6:" in err and "non-finite" in err
    assert not (tmp_path / "o" / "report.json").exists()


def test_scenario_options_refused_for_recorded_data(tmp_path, capsys):
    rc = main(["run", "--dataset", str(LAB / "Indoor_UWB_Input.txt"), "--seed", "3",
               "--out", str(tmp_path)])
    assert rc == 2
    assert "recorded data" in capsys.readouterr().err
