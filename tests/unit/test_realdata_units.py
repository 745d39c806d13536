"""Closed-form checks of the real-data building blocks: the EM mixture, planar RWGH, the
SPP range model, the dead-reckoning alignment."""

import numpy as np
import pytest

from fgnav.constants import C_M_PER_S, OMEGA_IE_RAD_PER_S
from fgnav.graph.mixture import Mixture, fit_mixture
from fgnav.graph.urban_init import align_dead_reckoning, predicted_range_m, spp
from fgnav.nlos.trilateration2d import improved_rwgh_2d, rwgh_2d, trilaterate_2d

ANCHORS = np.array([[-0.02, -0.01], [-0.02, 2.365], [2.385, 2.36], [2.385, -0.005]])


def test_em_recovers_a_two_component_mixture():
    rng = np.random.default_rng(3)
    z = np.r_[rng.normal(0.0, 1.0, 7000), rng.normal(6.0, 2.0, 3000)]
    start = Mixture(weight=np.array([[0.5, 0.5]]), mean=np.array([0.0, 3.0]),
                    spread=np.array([1.0, 3.0]))
    m = fit_mixture(z, start, iterations=200, tol=1e-10)
    # sampling error of 10^4 draws: ~0.01-0.05 on each parameter
    np.testing.assert_allclose(m.weight[0], [0.7, 0.3], atol=0.02)
    np.testing.assert_allclose(m.mean, [0.0, 6.0], atol=0.1)
    np.testing.assert_allclose(m.spread, [1.0, 2.0], atol=0.06)


def test_em_class_weights_and_factor_terms():
    rng = np.random.default_rng(4)
    z = np.r_[rng.normal(0, 1, 4000), rng.normal(8, 2, 1000), rng.normal(0, 1, 1000),
              rng.normal(8, 2, 4000)]
    cls = np.r_[np.zeros(5000, int), np.ones(5000, int)]
    start = Mixture(weight=np.array([[0.5, 0.5], [0.5, 0.5]]), mean=np.array([0.0, 4.0]),
                    spread=np.array([1.0, 3.0]))
    m = fit_mixture(z, start, cls, iterations=200, tol=1e-10)
    np.testing.assert_allclose(m.weight[:, 0], [0.8, 0.2], atol=0.02)
    w, off = m.factor_terms(np.array([0.0, 8.0]), np.array([0, 1]))
    # a clear LOS residual gets the LOS information and no offset; a clear NLOS one the
    # NLOS component's information 1/s^2 and its mean as offset
    assert w[0] == pytest.approx(1.0 / m.spread[0] ** 2, rel=1e-3)
    assert off[0] == pytest.approx(0.0, abs=1e-3)
    assert w[1] == pytest.approx(1.0 / m.spread[1] ** 2, rel=1e-3)
    assert off[1] == pytest.approx(m.mean[1], rel=1e-3)


def test_planar_fixes_exact_and_rwgh_downweights_a_long_range():
    x = np.array([1.2, 0.7])
    d = np.linalg.norm(ANCHORS - x, axis=1)
    np.testing.assert_allclose(trilaterate_2d(ANCHORS, d)[0], x, atol=1e-9)
    np.testing.assert_allclose(rwgh_2d(ANCHORS, d), x, atol=1e-6)
    np.testing.assert_allclose(improved_rwgh_2d(ANCHORS, d), x, atol=1e-6)
    d_bad = d.copy()
    d_bad[2] += 0.5  # one NLOS range
    e_ls = np.linalg.norm(trilaterate_2d(ANCHORS, d_bad)[0] - x)
    e_irwgh = np.linalg.norm(improved_rwgh_2d(ANCHORS, d_bad) - x)
    assert e_irwgh < 0.2 * e_ls  # the consistent triple dominates


def test_planar_degenerate_input():
    with pytest.raises(ValueError, match=">= 3 valid ranges"):
        trilaterate_2d(ANCHORS, [1.0, np.nan, np.nan, 2.0])
    with pytest.raises(ValueError, match="collinear"):
        trilaterate_2d([[0, 0], [1, 0], [2, 0]], [1.0, 1.0, 1.0])


def test_sagnac_term_and_spp_on_exact_ranges():
    r = np.array([3785108.1, 899901.5, 5037234.5])
    sats = np.array([[14567933.9, 2809850.9, 21875628.0], [18145814.9, 11532054.1, 13684003.6],
                     [-2627840.9, 14823988.9, 21663854.5], [10451376.7, -15037178.5, 19241858.0],
                     [20545752.3, 12660789.1, 11248543.0], [502038.8, 11070509.5, 22974210.1]])
    rho = predicted_range_m(sats, r)
    sag = OMEGA_IE_RAD_PER_S / C_M_PER_S * (sats[:, 0] * r[1] - sats[:, 1] * r[0])
    np.testing.assert_allclose(rho - np.linalg.norm(sats - r, axis=1), sag, atol=1e-9)
    system = np.array([1, 1, 1, 4, 4, 4])
    pr = rho + np.where(system == 1, 1000.0, 1010.0)  # clocks of 1000 m and 1010 m
    res = spp(np.zeros(6, int), 1, pr, np.full(6, 25.0), sats, system)
    np.testing.assert_allclose(res.pos_ecef_m[0], r, atol=1e-4)  # 0.1 mm
    np.testing.assert_allclose(res.clock_m[0], [1000.0, 1010.0], atol=1e-4)


def test_alignment_recovers_rotation_and_shift_despite_outliers():
    rng = np.random.default_rng(5)
    t = np.linspace(0, 50, 200)
    dr = np.column_stack([t * 3, 10 * np.sin(t / 5)])
    a = 0.9
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    fix = dr @ R.T + [100.0, -40.0] + rng.normal(0, 2.0, dr.shape)
    fix[::7] += 150.0  # gross outliers
    ang, shift = align_dead_reckoning(dr, fix)
    assert ang == pytest.approx(a, abs=0.01)
    np.testing.assert_allclose(shift, [100.0, -40.0], atol=1.5)


def test_one_sided_kernel_weight_is_taken_at_measured_minus_predicted():
    """The convention the real-data weights rely on: gtsam's Robust model evaluates its
    estimator at (z - h(x)) / sigma, so a range measured too long is the down-weighted one."""
    gtsam = pytest.importorskip("gtsam")
    from fgnav.graph import model

    nm = model.range_noise(0.1, "acauchy")
    v = gtsam.Values()
    v.insert(0, gtsam.Pose2(0, 0, 0))
    v.insert(1, gtsam.Point2(5, 0))
    for z, long_ in ((6.0, True), (4.0, False)):
        f = gtsam.RangeFactor2D(0, 1, z, nm)
        resid = z - 5.0
        assert f.error(v) == pytest.approx(nm.robust().loss(resid / 0.1))
        assert (nm.robust().weight(resid / 0.1) < 0.1) == long_
