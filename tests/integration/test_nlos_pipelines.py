"""NLOS identification/compensation and RWGH inside the cooperative EKF, scored against truth."""

from __future__ import annotations

import pytest

from fgnav.metrics import nlos_scores, position_metrics
from fgnav.pipelines import RunContext, get
from fgnav.scenario import load_scenario
from fgnav.sim import simulate


@pytest.fixture(scope="module")
def ctx_8sats():
    ds = simulate(load_scenario("thesis_8sats", duration_s=300.0, seed=3))
    return RunContext(ds)


def test_detector_precision_recall_thesis_8sats(ctx_8sats):
    r = get("ekf:detect").run(ctx_8sats)[0]
    scores = nlos_scores(ctx_8sats.ds, r.record)
    d = scores["nlos_detection"]
    assert d["precision"] >= 0.95 and d["recall"] >= 0.95, d
    assert d["mean_delay_s"] <= 0.2
    dist = scores["distance_rmse_m"]
    # Compensated ranges are scored against the TRUE distance: about a metre on
    # NLOS samples (the INS/EKF prediction's error; 1.03 m measured), against ~50 m raw.
    assert dist["nlos_samples"] < 2.0 and dist["raw_nlos_samples"] > 40.0


@pytest.mark.parametrize("nlos", ["detect", "irwgh"])
def test_nlos_processing_beats_raw_ranges(ctx_8sats, nlos):
    ds = ctx_8sats.ds
    none = position_metrics(get("ekf:none").run(ctx_8sats)[0].host, ds).as_dict()
    proc = get(f"ekf:{nlos}").run(ctx_8sats)[0]
    m = position_metrics(proc.host, ds).as_dict()
    assert m["rmse_3d_m"] < 0.5 * none["rmse_3d_m"], (m["rmse_3d_m"], none["rmse_3d_m"])
    if nlos == "irwgh":
        s = nlos_scores(ds, proc.record)["rwgh_solves_per_epoch"]
        assert s["max"] == 141  # improved RWGH, subsets from 4, n = 9 (docs/design.md D6)
