"""The relative-navigation metric: common errors cancel, baseline errors do not."""

import numpy as np
import pytest

from fgnav.metrics import evaluation_times, relative_metrics
from fgnav.solution import Solution


def _solution(ds, uav, offset_m):
    t = evaluation_times(ds, 0.0)
    k = np.rint(t / ds.dt_imu).astype(np.int64)
    ecef = ds.truth.ecef_m[uav, k] + np.asarray(offset_m, float)
    n = t.size
    return Solution(t=t, ecef=ecef, cov_ecef=np.tile(np.eye(3), (n, 1, 1)),
                    vel_enu=np.zeros((n, 3)), uav=uav)


def test_common_errors_cancel_and_baseline_errors_count(quick_ds):
    ds = quick_ds
    common = [3.0, -2.0, 5.0]  # e.g. a GNSS error every UAV shares
    host = _solution(ds, 0, common)
    same = [_solution(ds, i, common) for i in (1, 2, 3)]
    m = relative_metrics(host, same, ds)
    assert m["relative_rmse_mean_m"] == pytest.approx(0.0, abs=1e-9)  # 1 nm
    moved = [_solution(ds, 1, np.add(common, [0.0, 0.4, 0.3])), *same[1:]]
    m = relative_metrics(host, moved, ds)
    assert m["relative_rmse_m"]["1"] == pytest.approx(0.5, abs=1e-9)
    assert m["relative_rmse_m"]["2"] == pytest.approx(0.0, abs=1e-9)
    assert m["relative_rmse_mean_m"] == pytest.approx(0.5 / 3, abs=1e-9)
