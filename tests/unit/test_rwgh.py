"""Trilateration and residual weighting (fgnav.nlos.trilateration, fgnav.nlos.residual_weighting).

Tiers: closed forms (GDOP, solve counts, chi-square gate constant), noise-free exactness, NLOS
suppression statistics over seeded trials, invariance properties (hypothesis), degenerate input,
and an independent reference: the batched numpy implementation that the numba kernels replaced.
"""

from __future__ import annotations

import importlib
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from fgnav.nlos.residual_weighting import (
    DEFAULT_MAX_GDOP,
    RwghResult,
    classic_solve_count,
    improved_rwgh,
    improved_solve_count,
    rwgh,
)
from fgnav.nlos.trilateration import gdop, trilaterate

# The module objects, for private helpers and constants.
tri_module = importlib.import_module("fgnav.nlos.trilateration")
kernels = importlib.import_module("fgnav.nlos._rwgh_kernels")

ATOL_EXACT_M = 1e-6  # 1 um: noise-free ranges must give the exact fix, far below UWB noise
ATOL_INVARIANT_M = 1e-6  # 1 um: a rigid motion / relabelling changes only rounding (~1e-9 m)
UWB_SD_M = 0.15  # thesis Table 4.1 (docs/design.md D3)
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
    assert kernels._PRIOR_GATE_CHI2 == pytest.approx(chi2.ppf(1.0 - 1e-4, 3), rel=1e-6)


@pytest.mark.parametrize(
    ("m", "s", "classic", "improved"),
    [(9, 3, 466, 105), (9, 4, 382, 141), (7, 4, 64, 41), (6, 5, 7, 7), (4, 4, 1, 1)],
)
def test_solve_count_formulas(m, s, classic, improved):
    # docs/design.md D7: 466 / 105 (s = 3) and 382 / 141 (s = 4) for 9 anchors.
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
    # docs/design.md D6: triples fit exactly, so the "minimum residual triple" is arbitrary.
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


# ------------------------------------------------------------------------------------------------
# Independent reference: the batched numpy implementation that the numba kernels replaced
# ------------------------------------------------------------------------------------------------
# A transcription of fgnav.nlos.trilateration as of commit a24d9df (before the numba kernels):
# the subsets of one size are solved at once with numpy array operations. It shares only input
# validation and canonical ordering (_prepare) and the constants with the package. The kernels
# must reproduce its discrete choices exactly and its fixes to rounding (test below).


def _ref_adjugate(N):
    a00, a01, a02 = N[:, 0, 0], N[:, 0, 1], N[:, 0, 2]
    a11, a12, a22 = N[:, 1, 1], N[:, 1, 2], N[:, 2, 2]
    c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
    c11, c12, c22 = a00 * a22 - a02 * a02, a01 * a02 - a00 * a12, a00 * a11 - a01 * a01
    return (c00, c01, c02, c11, c12, c22), a00 * c00 + a01 * c01 + a02 * c02


def _ref_gdop(N):
    (c00, _, _, c11, _, c22), det = _ref_adjugate(N)
    tr_adj = c00 + c11 + c22
    with np.errstate(divide="ignore", invalid="ignore"):
        g2 = tr_adj / det
    ok = np.isfinite(g2) & (det > 1e-15 * np.maximum(tr_adj, 1e-300) ** 1.5) & (g2 > 0.0)
    return np.where(ok, np.sqrt(np.where(ok, g2, 1.0)), np.inf)


def _ref_los(X, Ps):
    diff = X[:, None, :] - Ps
    rho = np.sqrt(np.einsum("bki,bki->bk", diff, diff))
    return rho, diff / np.maximum(rho, 1e-12)[..., None]


def _ref_normal(U):
    return np.matmul(np.swapaxes(U, 1, 2), U)


def _ref_linear_init(Ps, ds):
    Pc = Ps - Ps.mean(axis=1)[:, None, :]
    sq = np.einsum("bki,bki->bk", Ps, Ps)
    d2 = ds * ds
    rhs_k = (sq - sq.mean(axis=1, keepdims=True)) - (d2 - d2.mean(axis=1, keepdims=True))
    S = np.matmul(np.swapaxes(Pc, 1, 2), Pc)
    b = 0.5 * np.einsum("bki,bk->bi", Pc, rhs_k)
    (c00, c01, c02, c11, c12, c22), det = _ref_adjugate(S)
    X = np.stack(
        [
            c00 * b[:, 0] + c01 * b[:, 1] + c02 * b[:, 2],
            c01 * b[:, 0] + c11 * b[:, 1] + c12 * b[:, 2],
            c02 * b[:, 0] + c12 * b[:, 1] + c22 * b[:, 2],
        ],
        axis=1,
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        X = X / det[:, None]
    scale = (np.trace(S, axis1=1, axis2=2) / 3.0) ** 3
    X[~(det > 1e-14 * scale)] = 0.0
    return X, det > kernels._LINEAR_INIT_REL_TOL * scale


def _ref_gauss_newton(Ps, ds, X, max_iter):
    B, k = ds.shape
    X_out, rss_out, N_out = np.array(X, dtype=float), np.full(B, np.inf), np.zeros((B, 3, 3))
    converged, diverged = np.zeros(B, dtype=bool), np.zeros(B, dtype=bool)
    reach = ds.max() + math.sqrt(np.einsum("bki,bki->bk", Ps, Ps).max())
    lim = k * (kernels._GN_DIVERGED_FACTOR * reach) ** 2
    load = kernels._GN_DAMPING_REL * k * np.eye(3)
    tol_abs2, tol_rel2 = kernels._GN_STEP_TOL_M**2, kernels._GN_STEP_TOL_REL**2 / k
    active, Pa, da, Xa = np.arange(B), Ps, ds, X_out
    step2 = prev2 = None
    for it in range(max_iter + 1):
        rho, U = _ref_los(Xa, Pa)
        e = da - rho
        ee = np.einsum("bk,bk->b", e, e)
        N = _ref_normal(U)
        lost = ~(ee <= lim)
        if it == 0:
            leave = done = lost & False
        else:
            tol2 = tol_abs2 + tol_rel2 * ee
            if prev2 is None:
                done = step2 <= tol2
            else:
                c2 = step2 / prev2
                r = 1.0 - np.sqrt(c2)
                done = (step2 <= tol_abs2) | ((r > 0.0) & (step2 * c2 <= tol2 * (r * r)))
            done &= ~lost
            leave = done | lost
        if it == max_iter:
            leave = lost | True
        if leave.any():
            ids = active[leave]
            X_out[ids], rss_out[ids], N_out[ids] = Xa[leave], ee[leave], N[leave]
            converged[ids], diverged[ids] = done[leave], lost[leave]
            keep = ~leave
            if not keep.any():
                break
            active, Pa, da, Xa = active[keep], Pa[keep], da[keep], Xa[keep]
            U, e, N = U[keep], e[keep], N[keep]
            if step2 is not None:
                step2 = step2[keep]
        g = np.einsum("bki,bk->bi", U, e)
        dX = np.linalg.solve(N + load, g[..., None])[..., 0]
        Xa = Xa + dX
        prev2, step2 = step2, np.einsum("bi,bi->b", dX, dX)
    return X_out, rss_out, N_out, converged, diverged


def _ref_side_ok(normals, offsets, sigma):
    if sigma is None:
        return np.ones(offsets.shape, dtype=bool)
    sigma_n = np.sqrt(np.einsum("bi,bi->b", normals * sigma, normals * sigma))
    return np.abs(offsets) >= kernels._AMBIGUITY_SIGMAS * sigma_n


def _ref_three(Ps, ds, seed, sigma):
    P1, e1, e2 = Ps[:, 0], Ps[:, 1] - Ps[:, 0], Ps[:, 2] - Ps[:, 0]
    g11, g22 = np.einsum("bi,bi->b", e1, e1), np.einsum("bi,bi->b", e2, e2)
    g12 = np.einsum("bi,bi->b", e1, e2)
    nrm = np.cross(e1, e2)
    nn = np.sqrt(np.einsum("bi,bi->b", nrm, nrm))
    ok = nn > kernels._GEOM_REL_TOL * np.sqrt(g11 * g22)
    nn_safe = np.where(ok, nn, 1.0)
    normal = nrm / nn_safe[:, None]
    d1, d2, d3 = ds[:, 0], ds[:, 1], ds[:, 2]
    c1, c2 = 0.5 * (g11 + d1 * d1 - d2 * d2), 0.5 * (g22 + d1 * d1 - d3 * d3)
    gram = nn_safe * nn_safe
    a, b = (g22 * c1 - g12 * c2) / gram, (g11 * c2 - g12 * c1) / gram
    q = a[:, None] * e1 + b[:, None] * e2
    h2 = d1 * d1 - np.einsum("bi,bi->b", q, q)
    ok &= h2 >= 0.0
    foot = P1 + q
    offset = np.einsum("bi,bi->b", normal, seed - foot)
    side = np.where(offset >= 0.0, 1.0, -1.0)
    X = foot + (side * np.sqrt(np.maximum(h2, 0.0)))[:, None] * normal
    return X, ok & _ref_side_ok(normal, offset, sigma)


def _ref_seeded_start(Ps, seed, sigma):
    Pc = Ps - Ps.mean(axis=1, keepdims=True)
    normal = np.linalg.eigh(np.matmul(np.swapaxes(Pc, 1, 2), Pc))[1][:, :, 0]
    offset = np.einsum("bi,bi->b", normal, seed - Ps.mean(axis=1))
    return np.broadcast_to(seed, (Ps.shape[0], 3)).copy(), _ref_side_ok(normal, offset, sigma)


class _RefSolver:
    """Subset solves of one problem; ``seed`` is an array, None, or "lazy" (improved RWGH: the
    prior, else the all-anchor fix solved on first use)."""

    def __init__(self, pb, max_gdop, seed):
        self.pb, self.max_gdop, self.seed, self.full = pb, max_gdop, seed, None

    def seed_value(self):
        if not isinstance(self.seed, str):
            return self.seed
        if self.pb.prior is not None:
            return self.pb.prior
        if self.full is None:
            self.full = self.full_fix()
        return self.full[0][0]

    def full_fix(self, x_start=None):
        m = self.pb.P.shape[0]
        full = self.solve(np.arange(m)[None, :], x_start)
        if not np.isfinite(full[1][0]):
            raise ValueError("geometry too weak")
        return full

    def solve(self, idx, x_start=None):
        """Fixes (X, R, gdop, converged, gated) of the subsets ``idx`` (B, k)."""
        pb = self.pb
        Ps, ds = pb.P[idx], pb.d[idx]
        B, k = idx.shape
        if k == 3:
            X, ok = _ref_three(Ps, ds, self.seed_value(), pb.sigma)
            conv = np.ones(B, dtype=bool)
            rho, U = _ref_los(X, Ps)
            rss, N = np.einsum("bk,bk->b", ds - rho, ds - rho), _ref_normal(U)
        else:
            ok = np.ones(B, dtype=bool)
            if x_start is not None and np.all(np.isfinite(x_start)):
                X = np.broadcast_to(x_start, (B, 3))
            else:
                X, lin_ok = _ref_linear_init(Ps, ds)
                if self.seed is not None and not np.all(lin_ok):
                    bad = ~lin_ok
                    X[bad], ok[bad] = _ref_seeded_start(Ps[bad], self.seed_value(), pb.sigma)
            n_iter = kernels._GN_MAX_ITER_SINGLE if B == 1 else kernels._GN_MAX_ITER
            X, rss, N, conv, lost = _ref_gauss_newton(Ps, ds, X, n_iter)
            ok &= ~lost
        R = rss / k
        g = _ref_gdop(N)
        ok &= np.isfinite(R) & (g <= self.max_gdop)
        if pb.prior is not None and pb.sigma is not None:
            z = (X - pb.prior) / pb.sigma
            gated = np.einsum("bi,bi->b", z, z) > kernels._PRIOR_GATE_CHI2
        else:
            gated = np.zeros(B, dtype=bool)
        return X, np.where(ok, R, np.inf), g, conv, gated


def _ref_merit(fixes):
    return np.where(fixes[4], np.inf, np.maximum(fixes[1], kernels._RESIDUAL_FLOOR_M2))


def _ref_result(pb, fixes, subsets_local, exponent):
    """RwghResult-like namespace: log-domain weights, fallback flag, weighted position."""
    merit = _ref_merit(fixes)
    finite = np.isfinite(merit)
    weights = None
    if np.any(finite):
        logw = np.full(merit.shape, -np.inf)
        logw[finite] = -exponent * np.log(merit[finite])
        weights = np.exp(logw - logw.max())
        weights /= weights.sum()
    fallback = None
    if weights is None or not np.any(weights[:-1] > 0.0):
        weights = np.zeros(merit.shape)
        weights[-1] = 1.0
        fallback = "least_squares_all"
    X = fixes[0]
    return dict(
        position=weights @ np.where(weights[:, None] > 0.0, X, 0.0) + pb.origin,
        subset_positions=X + pb.origin,
        subset_residuals=fixes[1],
        subset_gdop=fixes[2],
        subset_converged=fixes[3],
        subset_gated=fixes[4],
        weights=weights,
        subsets=tuple(tuple(sorted(int(pb.order[j]) for j in s)) for s in subsets_local),
        n_solves=len(subsets_local),
        fallback=fallback,
    )


def _ref_combinations(m, k):
    return np.array(list(itertools.combinations(range(m), k)), dtype=np.intp).reshape(-1, k)


def ref_rwgh(
    anchors,
    ranges,
    prior=None,
    prior_sigma=None,
    *,
    min_subset=4,
    max_gdop=DEFAULT_MAX_GDOP,
):
    pb = tri_module._prepare(anchors, ranges, prior, prior_sigma, min_subset)
    m = pb.P.shape[0]
    full = _RefSolver(pb, max_gdop, pb.prior).full_fix()
    solver = _RefSolver(pb, max_gdop, pb.prior if pb.prior is not None else full[0][0])
    parts, subsets = [], []
    for k in range(min_subset, m):
        idx = _ref_combinations(m, k)
        parts.append(solver.solve(idx))
        subsets.extend(map(tuple, idx.tolist()))
    parts.append(full)
    subsets.append(tuple(range(m)))
    fixes = tuple(np.concatenate(a) for a in zip(*parts, strict=True))
    return _ref_result(pb, fixes, subsets, 1.0)


def ref_improved_rwgh(
    anchors,
    ranges,
    prior=None,
    prior_sigma=None,
    exponent=10,
    *,
    min_subset=4,
    max_gdop=DEFAULT_MAX_GDOP,
):
    pb = tri_module._prepare(anchors, ranges, prior, prior_sigma, min_subset)
    m = pb.P.shape[0]
    solver = _RefSolver(pb, max_gdop, "lazy")
    records, rec_sets, n_solves, current = [], [], 0, None
    for size in range(min_subset, m + 1):
        if size == m:
            cand = np.arange(m)[None, :]
            if solver.full is not None:
                fixes = solver.full
            else:
                fixes = solver.full_fix(records[-1][0][0] if records else None)
        elif current is None:
            cand = _ref_combinations(m, size)
            fixes = solver.solve(cand)
        else:
            members = current.tolist()
            cand = np.array(
                [sorted(members + [j]) for j in range(m) if j not in members], dtype=np.intp
            )
            fixes = solver.solve(cand, records[-1][0][0])
        n_solves += cand.shape[0]
        best = int(np.argmin(_ref_merit(fixes)))
        current = cand[best]
        records.append(tuple(a[best : best + 1] for a in fixes))
        rec_sets.append(tuple(current.tolist()))
    fixes = tuple(np.concatenate(a) for a in zip(*records, strict=True))
    out = _ref_result(pb, fixes, rec_sets, float(exponent))
    out["n_solves"] = n_solves
    return out


def ref_trilaterate(anchors, ranges, x0=None, prior=None, prior_sigma=None):
    pb = tri_module._prepare(anchors, ranges, prior, prior_sigma, 3, need_full_rank=False)
    m = pb.P.shape[0]
    seed = np.asarray(x0, dtype=float) - pb.origin if x0 is not None else pb.prior
    kind, message = tri_module._geometry_problem(pb.P)
    if kind in ("coincident", "collinear") or (kind == "coplanar" and seed is None):
        raise ValueError(message)
    Ps, ds = pb.P[None], pb.d[None]
    if m == 3:
        X, ok = _ref_three(Ps, ds, seed, pb.sigma)
        if not ok[0]:
            raise ValueError("the three spheres do not meet")
    else:
        if x0 is not None:
            X = seed[None].copy()
        else:
            X, ok = _ref_linear_init(Ps, ds)
            if not ok[0] and seed is not None:
                X, ok = _ref_seeded_start(Ps, seed, pb.sigma)
                if not ok[0]:
                    raise ValueError("the seed is too close to the anchors' plane")
        X, _, _, conv, _ = _ref_gauss_newton(Ps, ds, X, kernels._GN_MAX_ITER_TRILATERATE)
        if not conv[0]:
            raise ValueError("Gauss-Newton did not converge")
    rho, _ = _ref_los(X, Ps)
    return X[0] + pb.origin, float(np.sum((ds - rho) ** 2) / m)


def random_problem(rng: np.random.Generator):
    """A random epoch covering the solver's branches, and keyword arguments for the estimators.

    5-10 anchors (GDOP <= 8 at the host); 0-4 ranges biased by U(5, 60) m; sometimes a missing
    link; sometimes 4-5 anchors at one height (exactly coplanar subsets: seeded starts and
    GDOP-degenerate fixes) or a collinear triple; no prior, a prior alone, or a prior with sigma
    6 m or 1 m (the gate then rejects most fixes, often all: the fallback); min_subset 3, 4, 5.
    """
    n = int(rng.integers(5, 11))
    host = rng.uniform(-100.0, 100.0, 3)
    anchors = formation(rng, host, n, max_gdop=8.0)
    shape = rng.integers(0, 4)
    if shape == 1:  # a flat layer of 4-5 anchors
        j = rng.choice(n, min(n - 2, int(rng.integers(4, 6))), replace=False)
        anchors[j, 2] = host[2] + rng.choice([-1.0, 1.0]) * rng.uniform(10.0, 40.0)
    elif shape == 2:  # a collinear triple
        j = rng.choice(n, 3, replace=False)
        anchors[j[2]] = anchors[j[0]] + rng.uniform(0.3, 0.7) * (anchors[j[1]] - anchors[j[0]])
    ranges = np.linalg.norm(anchors - host, axis=1) + rng.normal(0.0, UWB_SD_M, n)
    nlos = rng.choice(n, int(rng.integers(0, 5)), replace=False)
    ranges[nlos] += rng.uniform(5.0, 60.0, nlos.size)
    if n >= 7 and rng.random() < 0.2:
        ranges[rng.integers(n)] = np.nan
    kw = {"min_subset": int(rng.choice([3, 4, 5]))}
    prior_kind = rng.integers(0, 4)
    if prior_kind >= 1:
        kw["prior"] = host + rng.normal(0.0, 3.0, 3)
    if prior_kind >= 2:
        kw["prior_sigma"] = 6.0 if prior_kind == 2 else 1.0
    return anchors, ranges, kw


ATOL_REF_M = 1e-9  # 1 nm: results differ by rounding only (observed <= 4e-11 m here, <= 7.4e-10 m
# over 4000 results on the bench_rwgh epochs: classic weights 1/R spread over fixes metres apart)
ATOL_REF_STOPPED_M = 1e-5  # 10 um: a subset stopped by the iteration cap (mostly NLOS subsets,
# Gauss-Newton still moving) keeps rounding differences amplified by its first, large steps
# (observed <= 4e-8 m here; <= 2.8e-6 m on the bench epochs, for a subset of weight <= 2e-10)


def assert_matches_reference(res, ref):
    """Same discrete outcome, same numbers to rounding.

    The kernels sum in a different order and solve the 3x3 normal equations without LAPACK, so
    fixes differ by rounding: converged fixes by ~1e-11 m. Rounding is amplified where Gauss-
    Newton is ill-conditioned or stopped early: subsets stopped by the iteration cap are compared
    to ``ATOL_REF_STOPPED_M``, and degenerate fixes (residual inf, zero weight; mostly GDOP
    1e2-1e4, where differences reach ~1e-4 m) only by being degenerate. The discrete choices
    could differ only for a decision within rounding of its threshold (a Gauss-Newton stopping
    test, the GDOP or gate bound, two residuals equal to ~1e-16); none occurs in these seeded
    epochs, nor on the bench_rwgh epochs.
    """
    assert res.n_solves == ref["n_solves"]
    assert res.subsets == ref["subsets"]
    assert res.fallback == ref["fallback"]
    good = np.isfinite(ref["subset_residuals"])
    np.testing.assert_array_equal(np.isfinite(res.subset_residuals), good)
    np.testing.assert_array_equal(res.subset_gated, ref["subset_gated"])
    np.testing.assert_array_equal(res.subset_converged, ref["subset_converged"])
    conv = ref["subset_converged"]
    np.testing.assert_allclose(
        res.subset_positions[good & conv],
        ref["subset_positions"][good & conv],
        rtol=0,
        atol=ATOL_REF_M,
    )
    np.testing.assert_allclose(
        res.subset_positions[good & ~conv],
        ref["subset_positions"][good & ~conv],
        rtol=0,
        atol=ATOL_REF_STOPPED_M,
    )
    # Exact fits (triples) have residuals of pure rounding noise, ~1e-27 m^2; they rank at the
    # residual floor.
    np.testing.assert_allclose(
        res.subset_residuals[good],
        ref["subset_residuals"][good],
        rtol=1e-6,
        atol=kernels._RESIDUAL_FLOOR_M2,
    )
    np.testing.assert_allclose(res.subset_gdop[good], ref["subset_gdop"][good], rtol=1e-6)
    np.testing.assert_allclose(res.weights, ref["weights"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.position, ref["position"], rtol=0, atol=ATOL_REF_M)


@pytest.mark.parametrize(
    ("estimator", "reference"),
    [
        pytest.param(rwgh, ref_rwgh, id="classic"),
        pytest.param(improved_rwgh, ref_improved_rwgh, id="improved"),
    ],
)
def test_kernels_match_numpy_reference(estimator, reference):
    n_checked = n_raised = 0
    for ss in np.random.SeedSequence(77).spawn(300):
        anchors, ranges, kw = random_problem(np.random.default_rng(ss))
        try:
            ref = reference(anchors, ranges, **kw)
        except ValueError:
            with pytest.raises(ValueError):
                estimator(anchors, ranges, **kw)
            n_raised += 1
            continue
        assert_matches_reference(estimator(anchors, ranges, **kw), ref)
        n_checked += 1
    assert n_checked > 250 and n_raised < 30


def test_trilaterate_matches_numpy_reference():
    n_three = 0
    for ss in np.random.SeedSequence(78).spawn(100):
        anchors, ranges, kw = random_problem(np.random.default_rng(ss))
        valid = np.flatnonzero(np.isfinite(ranges))
        # All ranges (linear start), from the prior, and three anchors (closed form, mirror root
        # on the side of a prior 50 m above them).
        three = valid[:3]
        cases = [
            (anchors, ranges, {}),
            (anchors, ranges, {"x0": kw.get("prior")}),
            (anchors[three], ranges[three], {"prior": anchors[three].mean(axis=0) + [0, 0, 50.0]}),
        ]
        for a, d, case_kw in cases:
            try:
                ref_pos, ref_res = ref_trilaterate(a, d, **case_kw)
            except ValueError:
                with pytest.raises(ValueError):
                    trilaterate(a, d, **case_kw)
                continue
            pos, res = trilaterate(a, d, **case_kw)
            np.testing.assert_allclose(pos, ref_pos, rtol=0, atol=ATOL_REF_M)
            assert res == pytest.approx(ref_res, rel=1e-9, abs=kernels._RESIDUAL_FLOOR_M2)
            n_three += a.shape[0] == 3
    assert n_three > 30


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_elongated_formation_without_prior(estimator):
    # Singular values of the centred anchors 522 : 13.7 : 1.25 m pass the coplanarity test, but
    # the all-anchor scatter is too thin for the linear start (det ratio 1e-7 < 1e-6) and there
    # is no prior to seed it: the linear start is kept (the numpy implementation's improved RWGH
    # asked the all-anchor fix for its own seed here and recursed without end).
    rng = np.random.default_rng(0)
    anchors = rng.normal(size=(9, 3)) * [150.0, 8.0, 0.9] + [0.0, 0.0, 60.0]
    host = np.zeros(3)
    ranges = np.linalg.norm(anchors - host, axis=1)
    res = estimator(anchors, ranges)
    np.testing.assert_allclose(res.position, host, rtol=0, atol=ATOL_EXACT_M)
