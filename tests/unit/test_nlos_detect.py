"""NLOS identification (thesis sec. 5.1) and compensation weights (Table 5.1), synthetic links."""

from __future__ import annotations

import numpy as np
import pytest

from fgnav.config import NlosConfig
from fgnav.nlos import ALPHA_TABLE_5_1, NlosDetector, alpha_for_satellites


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
