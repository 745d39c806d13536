"""What the graphs take from the EKF's range processors (fgnav.nlos.handlings)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from fgnav.nlos.handlings import handling
from fgnav.nlos.processors import NlosRecord


def _record():
    """Two links, four epochs: RWGH corrects every usable range, flags link 1 at epoch 1 and
    rejects epoch 2 (all its ranges dropped); link 0 has no range at epoch 3."""
    raw = np.array([[10.0, 11.0, 12.0, np.nan],
                    [20.0, 71.0, 22.0, 23.0]])
    corrected = np.array([[10.3, 10.8, np.nan, np.nan],
                          [19.6, 21.2, np.nan, 22.9]])
    flags = np.zeros(raw.shape, dtype=bool)
    flags[1, 1] = True
    rec = NlosRecord(ranges_used=corrected, extra_var=np.where(np.isfinite(corrected), 0.4, 0.0),
                     flags=flags, rejected=np.array([False, False, True, False]))
    return SimpleNamespace(uwb_range_m=raw), rec


@pytest.mark.parametrize("name", ["rwgh", "irwgh"])
def test_a_graph_takes_rwgh_identification_on_the_raw_ranges(name):
    ds, rec = _record()
    ranges, extra = handling(name).graph_ranges(ds, lambda n: rec if n == name else None)
    expect = np.array([[10.0, 11.0, np.nan, np.nan],
                       [20.0, np.nan, np.nan, 23.0]])
    np.testing.assert_array_equal(ranges, expect)  # raw values, not the corrected distances
    assert extra is None


def test_detect_hands_the_graph_its_compensated_ranges():
    ds, rec = _record()
    ranges, extra = handling("detect").graph_ranges(ds, lambda n: rec)
    assert ranges is rec.ranges_used and extra is rec.extra_var
