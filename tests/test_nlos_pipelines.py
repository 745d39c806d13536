"""NLOS identification/compensation and RWGH inside the cooperative EKF, scored against truth."""

from __future__ import annotations

import numpy as np
import pytest

from fgnav.config import NlosConfig
from fgnav.metrics import nlos_scores, position_metrics
from fgnav.nlos import ALPHA_TABLE_5_1, NlosDetector, alpha_for_satellites
from fgnav.pipelines import RunContext, get
from fgnav.scenario import load_scenario
from fgnav.sim import simulate


def test_alpha_table_and_interpolation():
    for n, a in ALPHA_TABLE_5_1.items():
        assert alpha_for_satellites(n) == pytest.approx(a)
    assert alpha_for_satellites(7) == pytest.approx(0.5 * (0.12 + 0.23))
    assert alpha_for_satellites(2) == pytest.approx(0.5 * (0.47 + 0.91))
    assert alpha_for_satellites(0) == pytest.approx(0.91)
    assert alpha_for_satellites(12) == pytest.approx(0.12)


def test_detector_holds_through_event_and_recovers():
    """A synthetic link: LOS noise, a 3 s NLOS event of +40..60 m per sample, LOS again."""
    rng = np.random.default_rng(0)
    t = np.arange(0, 30, 0.1)
    true = np.zeros(t.size, dtype=bool)
    true[100:130] = True
    rng_m = 100.0 + 0.15 * rng.standard_normal(t.size) + true * rng.uniform(40, 60, t.size)
    det = NlosDetector(1, NlosConfig(), sigma_uwb_m=0.15)
    flags = np.array([det.update(tk, [r], [100.0], [0.3])[0] for tk, r in zip(t, rng_m,
                                                                               strict=True)])
    np.testing.assert_array_equal(flags, true)


def test_detector_event_mode_constant_error_is_held():
    t = np.arange(0, 20, 0.1)
    true = (t >= 5) & (t < 9)
    meas = 80.0 + np.where(true, 45.0, 0.0)
    det = NlosDetector(1, NlosConfig(), sigma_uwb_m=0.15)
    flags = np.array([det.update(tk, [r], [80.0])[0] for tk, r in zip(t, meas, strict=True)])
    np.testing.assert_array_equal(flags, true)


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
