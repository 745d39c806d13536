"""Trilateration and residual weighting (fgnav.nlos.trilateration).

Tiers: closed forms (GDOP, solve counts, chi-square gate constant), noise-free exactness, NLOS
suppression statistics over seeded trials, invariance properties (hypothesis), degenerate input.
"""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from fgnav.nlos.trilateration import (
    RwghResult,
    classic_solve_count,
    gdop,
    improved_rwgh,
    improved_solve_count,
    rwgh,
    trilaterate,
)

# The module object, for its private helpers and constants.
rwgh_module = importlib.import_module("fgnav.nlos.trilateration")

ATOL_EXACT_M = 1e-6  # 1 um: noise-free ranges must give the exact fix, far below UWB noise
ATOL_INVARIANT_M = 1e-6  # 1 um: a rigid motion / relabelling changes only rounding (~1e-9 m)
UWB_SD_M = 0.15  # thesis Table 4.1 (DESIGN.md item 3)
ESTIMATORS = [pytest.param(rwgh, id="classic"), pytest.param(improved_rwgh, id="improved")]


def formation(rng: np.random.Generator, host_n: np.ndarray, n: int, max_gdop: float = 5.0):
    """``n`` anchors (n, 3) [m] 30-200 m from ``host_n`` with alternating elevations of 10-45 deg.

    Redrawn (deterministically, from ``rng``) until the GDOP at the host is <= ``max_gdop``, so
    that the geometry is a stated precondition of the test rather than luck.
    """
    while True:
        az_rad = np.sort(rng.uniform(0.0, 2.0 * np.pi, n))
        el_rad = np.radians(rng.uniform(10.0, 45.0, n)) * np.where(np.arange(n) % 2, 1.0, -1.0)
        r_m = rng.uniform(30.0, 200.0, n)
        u = np.stack(
            [np.cos(el_rad) * np.cos(az_rad), np.cos(el_rad) * np.sin(az_rad), np.sin(el_rad)],
            axis=-1,
        )
        anchors_n = host_n + r_m[:, None] * u
        if gdop(anchors_n, host_n) <= max_gdop:
            return anchors_n


def biased_epoch(rng: np.random.Generator, n: int = 9, n_nlos: int = 3):
    """One epoch: host (3,), anchors (n, 3), ranges (n,) with N(0, 0.15^2) noise and ``n_nlos``
    ranges biased by U(40, 60) m, the NLOS indices, and an INS-like prior N(host, 3^2) [m]."""
    host_n = rng.uniform(-100.0, 100.0, 3)
    anchors_n = formation(rng, host_n, n)
    ranges_m = np.linalg.norm(anchors_n - host_n, axis=1) + rng.normal(0.0, UWB_SD_M, n)
    nlos = rng.choice(n, n_nlos, replace=False)
    ranges_m[nlos] += rng.uniform(40.0, 60.0, n_nlos)
    prior_n = host_n + rng.normal(0.0, 3.0, 3)
    return host_n, anchors_n, ranges_m, nlos, prior_n


# ------------------------------------------------------------------------------------------------
# Closed forms
# ------------------------------------------------------------------------------------------------
def test_gdop_octahedron_closed_form():
    # Six anchors on the axes: H^T H = 2 I, so GDOP = sqrt(3 / 2).
    anchors = np.vstack([np.eye(3), -np.eye(3)]) * 50.0
    assert gdop(anchors, np.zeros(3)) == pytest.approx(math.sqrt(1.5), rel=1e-12)


def test_gdop_coplanar_lines_of_sight_is_infinite():
    anchors = np.array([[10.0, 0, 0], [0, 10.0, 0], [-10.0, 0, 0], [0, -10.0, 0]])
    assert gdop(anchors, np.zeros(3)) == math.inf


def test_prior_gate_constant_is_the_chi_square_quantile():
    assert rwgh_module._PRIOR_GATE_CHI2 == pytest.approx(chi2.ppf(1.0 - 1e-4, 3), rel=1e-6)


@pytest.mark.parametrize(
    ("m", "s", "classic", "improved"),
    [(9, 3, 466, 105), (9, 4, 382, 141), (7, 4, 64, 41), (6, 5, 7, 7), (4, 4, 1, 1)],
)
def test_solve_count_formulas(m, s, classic, improved):
    # DESIGN.md items 6-7: 466 / 105 (s = 3) and 382 / 141 (s = 4) for 9 anchors.
    assert classic_solve_count(m, s) == classic == sum(math.comb(m, k) for k in range(s, m + 1))
    assert improved_solve_count(m, s) == improved
    assert improved == math.comb(m, s) + sum(m - i + 1 for i in range(s + 1, m + 1))


# ------------------------------------------------------------------------------------------------
# Noise-free exactness
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("n", [4, 5, 6, 7, 8, 9])
@pytest.mark.parametrize("prior_kind", ["none", "prior", "prior+sigma", "far prior"])
def test_exact_ranges_give_exact_position(estimator, n, prior_kind):
    rng = np.random.default_rng([7, n])
    host = rng.uniform(-100.0, 100.0, 3)
    anchors = formation(rng, host, n)
    ranges = np.linalg.norm(anchors - host, axis=1)
    kwargs = {
        "none": {},
        "prior": {"prior": host + [4.0, -3.0, 2.0]},
        "prior+sigma": {"prior": host + [4.0, -3.0, 2.0], "prior_sigma": 5.0},
        # A prior 40 sigma off: every fix is gated, the flagged fallback is still exact.
        "far prior": {"prior": host + [40.0, 0.0, 0.0], "prior_sigma": 1.0},
    }[prior_kind]
    res = estimator(anchors, ranges, **kwargs)
    np.testing.assert_allclose(res.position, host, rtol=0, atol=ATOL_EXACT_M)
    np.testing.assert_allclose(res.corrected_ranges, ranges, rtol=0, atol=ATOL_EXACT_M)
    if n == 4 or prior_kind == "far prior":
        assert res.fallback == "least_squares_all"
    else:
        assert res.fallback is None


@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("prior_kind", ["none", "prior+sigma"])
def test_exact_ranges_min_subset_3(estimator, prior_kind):
    # With 3-subsets the mirror root is chosen by the seed: the all-anchor fix without a prior,
    # or a prior whose sigma makes triples with the prior near their plane degenerate.
    rng = np.random.default_rng(11)
    host = rng.uniform(-100.0, 100.0, 3)
    anchors = formation(rng, host, 9)
    ranges = np.linalg.norm(anchors - host, axis=1)
    kwargs = {} if prior_kind == "none" else {"prior": host + [4.0, -3.0, 2.0], "prior_sigma": 5.0}
    res = estimator(anchors, ranges, min_subset=3, **kwargs)
    np.testing.assert_allclose(res.position, host, rtol=0, atol=ATOL_EXACT_M)


def test_trilaterate_exact_and_three_anchor_roots():
    rng = np.random.default_rng(3)
    host = np.array([5.0, -7.0, 120.0])
    anchors = formation(rng, host, 6)
    ranges = np.linalg.norm(anchors - host, axis=1)
    pos, residual_m2 = trilaterate(anchors, ranges)
    np.testing.assert_allclose(pos, host, rtol=0, atol=ATOL_EXACT_M)
    assert residual_m2 < 1e-12  # (1 um)^2
    # Three anchors: the root on the prior's side of their plane, and its mirror image.
    a3, r3 = anchors[:3], ranges[:3]
    normal = np.cross(a3[1] - a3[0], a3[2] - a3[0])
    normal /= np.linalg.norm(normal)
    mirror = host - 2.0 * np.dot(host - a3[0], normal) * normal
    np.testing.assert_allclose(
        trilaterate(a3, r3, prior=host + 1.0)[0], host, rtol=0, atol=ATOL_EXACT_M
    )
    np.testing.assert_allclose(trilaterate(a3, r3, x0=mirror)[0], mirror, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="coplanar"):
        trilaterate(a3, r3)


def test_trilaterate_coplanar_anchors_need_a_seed():
    # A flat formation (all wingmen at one height): the host and its mirror image fit equally;
    # the low-level helper accepts a seed on the right side, the estimators refuse the input.
    rng = np.random.default_rng(12)
    az = rng.uniform(0.0, 2.0 * np.pi, 6)
    anchors = np.stack([150.0 * np.cos(az), 150.0 * np.sin(az), np.full(6, 80.0)], axis=1)
    host = np.array([10.0, -20.0, 130.0])
    ranges = np.linalg.norm(anchors - host, axis=1)
    pos, _ = trilaterate(anchors, ranges, prior=host + [3.0, 3.0, 10.0])
    np.testing.assert_allclose(pos, host, rtol=0, atol=ATOL_EXACT_M)
    with pytest.raises(ValueError, match="coplanar"):
        trilaterate(anchors, ranges)
    with pytest.raises(ValueError, match="coplanar"):
        improved_rwgh(anchors, ranges, prior=host)


# ------------------------------------------------------------------------------------------------
# NLOS suppression (3 of 9 ranges biased by 40-60 m)
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def biased_errors():
    """3D errors [m] over 40 seeded epochs for the all-range fix and the RWGH variants."""
    errors = {k: [] for k in ("ls", "classic", "improved", "improved_s3", "improved_prior")}
    for ss in np.random.SeedSequence(2024).spawn(40):
        host, anchors, ranges, _, prior = biased_epoch(np.random.default_rng(ss))
        fixes = {
            "ls": trilaterate(anchors, ranges)[0],
            "classic": rwgh(anchors, ranges).position,
            "improved": improved_rwgh(anchors, ranges).position,
            "improved_s3": improved_rwgh(anchors, ranges, min_subset=3).position,
            "improved_prior": improved_rwgh(anchors, ranges, prior, 6.0).position,
        }
        for k, x in fixes.items():
            errors[k].append(np.linalg.norm(x - host))
    return {k: np.array(v) for k, v in errors.items()}


def test_improved_rwgh_suppresses_nlos(biased_errors):
    med = {k: np.median(v) for k, v in biased_errors.items()}
    assert med["ls"] > 20.0  # the biased all-range fix is tens of metres off
    assert med["improved"] < 1.0  # a few UWB sigmas times GDOP
    assert med["improved"] < med["ls"] / 5.0


def test_classic_rwgh_suppresses_nlos_but_weaker(biased_errors):
    med = {k: np.median(v) for k, v in biased_errors.items()}
    assert med["classic"] < 2.0
    assert med["classic"] < med["ls"] / 5.0


def test_prior_gate_removes_mirror_failures(biased_errors):
    # Without a prior a few per cent of epochs fail by tens of metres (an NLOS 4-subset at the
    # mirror point of one of its triples); the prior gate (prior N(host, 3^2), sigma 6 m) rejects
    # them, so even the RMS stays at the noise level.
    rms_prior = np.sqrt(np.mean(biased_errors["improved_prior"] ** 2))
    assert rms_prior < 1.5
    assert np.max(biased_errors["improved_prior"]) < 5.0


def test_min_subset_3_is_arbitrary_in_3d(biased_errors):
    # DESIGN.md item 6: triples fit exactly, so the "minimum residual triple" is arbitrary.
    assert np.median(biased_errors["improved_s3"]) > 10.0 * np.median(biased_errors["improved"])


def test_triples_fit_exactly_whatever_the_ranges():
    _, anchors, ranges, _, _ = biased_epoch(np.random.default_rng(5))
    res = rwgh(anchors, ranges, min_subset=3)
    triples = np.array([len(s) == 3 for s in res.subsets])
    r3 = res.subset_residuals[triples]
    r3 = r3[np.isfinite(r3)]
    assert r3.size > 40 and np.all(r3 < 1e-12)  # (1 um)^2: exact fits, even with NLOS ranges


# ------------------------------------------------------------------------------------------------
# Counts and result contents
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n", "s", "classic", "improved"), [(9, 3, 466, 105), (9, 4, 382, 141), (7, 4, 64, 41)]
)
def test_n_solves(n, s, classic, improved):
    _, anchors, ranges, _, _ = biased_epoch(np.random.default_rng(n), n=n, n_nlos=2)
    rc = rwgh(anchors, ranges, min_subset=s)
    ri = improved_rwgh(anchors, ranges, min_subset=s)
    assert rc.n_solves == classic == len(rc.subsets) == rc.weights.size
    assert ri.n_solves == improved
    assert len(ri.subsets) == n - s + 1  # one recorded set per size s..n
    assert [len(x) for x in ri.subsets] == list(range(s, n + 1))
    for a, b in zip(ri.subsets[:-1], ri.subsets[1:], strict=True):
        assert set(a) < set(b)  # greedy growth by one anchor


def test_nan_range_is_dropped():
    rng = np.random.default_rng(8)
    host = rng.uniform(-100.0, 100.0, 3)
    anchors = formation(rng, host, 10)
    ranges = np.linalg.norm(anchors - host, axis=1)
    ranges[4] = np.nan
    anchors[4] = np.nan  # a missing wingman may have no position either
    for est, count in ((rwgh, 382), (improved_rwgh, 141)):
        res = est(anchors, ranges)
        np.testing.assert_allclose(res.position, host, rtol=0, atol=ATOL_EXACT_M)
        assert res.n_solves == count  # counted over the 9 valid ranges
        assert np.isnan(res.corrected_ranges[4]) and not res.valid[4]
        assert all(4 not in s for s in res.subsets)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_result_contents(estimator):
    _, anchors, ranges, _, _ = biased_epoch(np.random.default_rng(21))
    res = estimator(anchors, ranges)
    assert isinstance(res, RwghResult)
    assert res.position.shape == (3,)
    np.testing.assert_allclose(
        res.corrected_ranges, np.linalg.norm(anchors - res.position, axis=1), rtol=0, atol=1e-12
    )
    k = len(res.subsets)
    assert res.subset_positions.shape == (k, 3)
    for a in (res.subset_residuals, res.subset_gdop, res.weights, res.subset_gated):
        assert a.shape == (k,)
    assert res.weights.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.all(res.weights[~np.isfinite(res.subset_residuals)] == 0.0)
    np.testing.assert_allclose(
        res.position, res.weights @ np.nan_to_num(res.subset_positions), rtol=0, atol=1e-9
    )
    with pytest.raises(ValueError):
        res.position[0] = 0.0  # read-only arrays in a frozen result


@pytest.mark.parametrize("exponent", [10, 40])
def test_log_domain_weights_do_not_overflow(exponent):
    # UWB noise of 1 cm gives R ~ 1e-4 m^2, and R^-10 = 1e40 (R^-40 = 1e160); exact ranges give
    # R ~ 1e-30 m^2 (floored): the log-domain weights stay finite and sum to one.
    rng = np.random.default_rng(4)
    host = rng.uniform(-100.0, 100.0, 3)
    anchors = formation(rng, host, 9)
    true = np.linalg.norm(anchors - host, axis=1)
    for ranges in (true + rng.normal(0.0, 0.01, 9), true):
        with np.errstate(all="raise"):
            res = improved_rwgh(anchors, ranges, exponent=exponent)
        finite_r = res.subset_residuals[np.isfinite(res.subset_residuals)]
        assert np.all(np.isfinite(res.weights)) and np.all(np.isfinite(res.position))
        assert res.weights.sum() == pytest.approx(1.0, abs=1e-12)
        assert finite_r.max() < 1e-3
        assert np.linalg.norm(res.position - host) < 0.1  # 10 sigma of 1 cm noise x GDOP


# ------------------------------------------------------------------------------------------------
# Invariance properties
# ------------------------------------------------------------------------------------------------
quaternions = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
translations = st.lists(st.floats(-1e4, 1e4), min_size=3, max_size=3)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    quat=quaternions,
    shift=translations,
    min_subset=st.sampled_from([3, 4]),
    use_prior=st.booleans(),
)
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_rigid_motion_equivariance(estimator, seed, quat, shift, min_subset, use_prior):
    host, anchors, ranges, _, prior = biased_epoch(np.random.default_rng(seed))
    R_ba = Rotation.from_quat(quat).as_matrix()  # frame a -> frame b
    t_b = np.asarray(shift)
    kw = {"prior": prior, "prior_sigma": 6.0} if use_prior else {}
    kw_b = {"prior": R_ba @ prior + t_b, "prior_sigma": 6.0} if use_prior else {}
    res_a = estimator(anchors, ranges, min_subset=min_subset, **kw)
    res_b = estimator(anchors @ R_ba.T + t_b, ranges, min_subset=min_subset, **kw_b)
    np.testing.assert_allclose(
        res_b.position, R_ba @ res_a.position + t_b, rtol=0, atol=ATOL_INVARIANT_M
    )
    assert res_a.n_solves == res_b.n_solves


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    perm=st.permutations(range(9)),
    min_subset=st.sampled_from([3, 4]),
)
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_permutation_invariance(estimator, seed, perm, min_subset):
    # Also with min_subset = 3, where every triple ties at the residual floor: ties are broken by
    # frame-invariant anchor data, not by input index.
    _, anchors, ranges, _, _ = biased_epoch(np.random.default_rng(seed))
    perm = np.asarray(perm)
    res = estimator(anchors, ranges, min_subset=min_subset)
    res_p = estimator(anchors[perm], ranges[perm], min_subset=min_subset)
    np.testing.assert_allclose(res_p.position, res.position, rtol=0, atol=ATOL_INVARIANT_M)
    np.testing.assert_allclose(
        res_p.corrected_ranges, res.corrected_ranges[perm], rtol=0, atol=ATOL_INVARIANT_M
    )
    # Same subsets, relabelled.
    relabel = {tuple(sorted(int(perm[i]) for i in s)) for s in res_p.subsets}
    assert relabel == set(res.subsets)


def test_ecef_sized_coordinates_keep_precision():
    # Anchors ~6.4e6 m from the origin (ECEF): the solver works about the anchors' centroid.
    rng = np.random.default_rng(9)
    host = rng.uniform(-100.0, 100.0, 3)
    anchors = formation(rng, host, 9)
    ranges = np.linalg.norm(anchors - host, axis=1)
    offset_e = np.array([4.0e6, 3.0e6, 3.7e6])
    res = improved_rwgh(anchors + offset_e, ranges)
    np.testing.assert_allclose(res.position, host + offset_e, rtol=0, atol=1e-5)  # 10 um


# ------------------------------------------------------------------------------------------------
# Degenerate input
# ------------------------------------------------------------------------------------------------
@pytest.fixture
def good_epoch():
    host = np.array([0.0, 0.0, 100.0])
    anchors = formation(np.random.default_rng(1), host, 9)
    return host, anchors, np.linalg.norm(anchors - host, axis=1)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_degenerate_input_raises(estimator, good_epoch):
    host, anchors, ranges = good_epoch
    flat = anchors.copy()
    flat[:, 2] = 100.0
    with pytest.raises(ValueError, match="coplanar"):
        estimator(flat, np.linalg.norm(flat - host, axis=1))
    line = np.outer(np.arange(1.0, 10.0), [10.0, 5.0, 2.0])
    with pytest.raises(ValueError, match="collinear"):
        estimator(line, np.linalg.norm(line - host, axis=1))
    few = ranges.copy()
    few[3:] = np.nan
    with pytest.raises(ValueError, match="at least 4 valid ranges"):
        estimator(anchors, few)
    with pytest.raises(ValueError, match="shape"):
        estimator(anchors, ranges[:-1])
    with pytest.raises(ValueError, match="shape"):
        estimator(anchors[:, :2], ranges)
    neg = ranges.copy()
    neg[2] = -1.0
    with pytest.raises(ValueError, match="negative at indices \\[2\\]"):
        estimator(anchors, neg)
    inf = ranges.copy()
    inf[1] = np.inf
    with pytest.raises(ValueError, match="infinite"):
        estimator(anchors, inf)
    bad = anchors.copy()
    bad[0, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite at indices \\[0\\]"):
        estimator(bad, ranges)
    with pytest.raises(ValueError, match="prior_sigma was given without a prior"):
        estimator(anchors, ranges, prior_sigma=3.0)
    with pytest.raises(ValueError, match="prior"):
        estimator(anchors, ranges, prior=[1.0, 2.0])
    with pytest.raises(ValueError, match="min_subset"):
        estimator(anchors, ranges, min_subset=2)
    with pytest.raises(ValueError, match="fewer than min_subset"):
        estimator(anchors[:5], ranges[:5], min_subset=6)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_weak_geometry_raises(estimator):
    # Anchors within +-1 deg of the host's horizontal plane: not coplanar (they pass the
    # singular-value test) but the vertical GDOP is ~60 > max_gdop at the fix.
    rng = np.random.default_rng(2)
    host = np.zeros(3)
    az = np.linspace(0.0, 2.0 * np.pi, 9, endpoint=False)
    el = np.radians(np.where(np.arange(9) % 2, 1.0, -1.0))
    anchors = 100.0 * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    ranges = np.linalg.norm(anchors - host, axis=1) + rng.normal(0.0, UWB_SD_M, 9)
    assert gdop(anchors, host) > 10.0
    with pytest.raises(ValueError, match="geometry too weak"):
        estimator(anchors, ranges)
    # A looser threshold is the caller's explicit choice.
    res = estimator(anchors, ranges, max_gdop=1e3)
    assert np.all(np.isfinite(res.position))


def test_improved_rejects_bad_exponent(good_epoch):
    _, anchors, ranges = good_epoch
    for p in (0.0, -1.0, np.inf):
        with pytest.raises(ValueError, match="exponent"):
            improved_rwgh(anchors, ranges, exponent=p)
