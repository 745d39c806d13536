"""Wingman points conditioned on the graph's pseudorange corrections (host-centric graph,
``graph.wingman_corrections``): with the corrections distributed as the wingman's filter
believes, the conditioned point and its chain reproduce the filter's joint distribution."""

import gtsam
import numpy as np
import pytest

from fgnav.graph import factors_gnss_error as FGE
from fgnav.graph import factors_uwb as FU
from fgnav.graph import keys as K
from fgnav.graph import model

ORIGIN = np.array([0.61, 2.03, 120.0])  # lat, lon [rad], h [m]


def _joint(n, rng, scale=1.0):
    """A covariance of (position (3), n errors): the position mostly driven by the errors."""
    B = rng.normal(size=(3 + n, 3 + n)) * 0.1
    B[:3, 3:] = rng.normal(size=(3, n))
    return scale * (B @ B.T + 0.05 * np.eye(3 + n))


def _gaussian_prior(keys, mean, cov):
    """A joint Gaussian prior on double keys (a linear factor L^-1 (g - mean))."""
    L_inv = np.linalg.inv(np.linalg.cholesky(cov))
    terms = [(k, L_inv[:, j : j + 1]) for j, k in enumerate(keys)]
    lin = gtsam.Values()
    for k in keys:
        lin.insert(k, 0.0)
    gc = gtsam.GaussianConditional(terms, 1, L_inv @ mean, gtsam.noiseModel.Unit.Create(len(keys)))
    return gtsam.LinearContainerFactor(gtsam.JacobianFactor(gc), lin)


def _point(frame, k, p_e, S, e_hat, prev, sats, tau_s=60.0):
    g_keys = [K.gnss_error_key(s, k) for s in sats]
    cond = FU.conditioning(p_e, S[:3, :3], e_hat, S[:3, 3:], S[3:, 3:], g_keys, frame)
    wp = FU.wingman_point(1, k, frame.to_t(p_e), S[:3, :3], prev, R_et=frame.R_et,
                          kf_dt_s=1.0, tau_s=tau_s, max_gap_kf=10**9, cond=cond)
    return wp, g_keys


def test_a_conditioned_point_with_the_filters_corrections_is_the_filters_joint():
    rng = np.random.default_rng(4)
    frame = model.TangentFrame(ORIGIN)
    n, sats = 4, [3, 7, 11, 20]
    S = _joint(n, rng)
    p_e = frame.r0_e + np.array([40.0, -25.0, 12.0])
    e_hat = rng.normal(size=n) * 2.0
    wp, g_keys = _point(frame, 5, p_e, S, e_hat, None, sats)
    assert wp.kind == "wingman" and wp.end.cond is not None
    graph = gtsam.NonlinearFactorGraph()
    graph.add(wp.factor)
    graph.add(_gaussian_prior(g_keys, -e_hat, S[3:, 3:]))  # g = -e
    vals = gtsam.Values()
    vals.insert(wp.key, wp.value + 3.0)
    for k in g_keys:
        vals.insert(k, 0.0)
    est = gtsam.GaussNewtonOptimizer(graph, vals).optimize()
    assert est.atPoint3(wp.key) == pytest.approx(frame.to_t(p_e), abs=1e-6)  # 1 um
    R = frame.R_et
    J = gtsam.Marginals(graph, est).jointMarginalCovariance([wp.key, *g_keys]).fullMatrix()
    assert J[:3, :3] == pytest.approx(R.T @ S[:3, :3] @ R, abs=1e-6)  # the filter's P
    assert J[:3, 3:] == pytest.approx(-R.T @ S[:3, 3:], abs=1e-6)  # and its cross-covariance


def test_a_chain_mixing_plain_and_conditioned_points_keeps_every_marginal():
    """plain (k = 0) -> conditioned (k = 1) -> conditioned (k = 4, a gap): with each keyframe's
    corrections at the filter's belief, every point's marginal is the shared covariance and
    the normalised errors of the linked points correlate by phi^n."""
    rng = np.random.default_rng(9)
    frame = model.TangentFrame(ORIGIN)
    R = frame.R_et
    graph, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    end, shared, L_inv = None, {}, {}
    for k, sats in ((0, None), (1, [2, 5, 9]), (4, [2, 5, 9, 14])):
        p_e = frame.r0_e + rng.normal(size=3) * 30.0
        if sats is None:
            P = _joint(0, rng, 2.0)
            wp = FU.wingman_point(1, k, frame.to_t(p_e), P, end, R_et=R, kf_dt_s=1.0,
                                  tau_s=60.0, max_gap_kf=10**9)
            L = R.T @ np.linalg.cholesky(P + 1e-8 * np.eye(3))
        else:
            S = _joint(len(sats), rng)
            e_hat = rng.normal(size=len(sats))
            wp, g_keys = _point(frame, k, p_e, S, e_hat, end, sats)
            graph.add(_gaussian_prior(g_keys, -e_hat, S[3:, 3:]))
            for key in g_keys:
                vals.insert(key, 0.0)
            P = S[:3, :3]
            C = P - S[:3, 3:] @ np.linalg.solve(S[3:, 3:], S[3:, :3])
            L = R.T @ np.linalg.cholesky(C + 1e-8 * np.eye(3))
        graph.add(wp.factor)
        vals.insert(wp.key, wp.value)
        shared[k], L_inv[k], end = P, np.linalg.inv(L), wp.end
    marg = gtsam.Marginals(graph, vals)
    for k, P in shared.items():
        assert marg.marginalCovariance(K.point_key(1, k)) == pytest.approx(
            R.T @ (P + 1e-8 * np.eye(3)) @ R, rel=1e-5)
    # plain -> conditioned: the conditioned point's z = L^-1 (l + A g - m) has g independent
    # of the earlier plain point, so cov(z_1, z_0) = cov(L_1^-1 l_1, L_0^-1 l_0)
    J = marg.jointMarginalCovariance([K.point_key(1, 0), K.point_key(1, 1)]).fullMatrix()
    phi = np.exp(-1.0 / 60.0)
    assert L_inv[1] @ J[3:, :3] @ L_inv[0].T == pytest.approx(phi * np.eye(3), abs=1e-6)


def test_conditioning_refuses_an_inconsistent_share():
    rng = np.random.default_rng(2)
    frame = model.TangentFrame(ORIGIN)
    S = _joint(3, rng)
    keys = [K.gnss_error_key(s, 0) for s in range(3)]
    p_e = frame.r0_e
    ok = FU.conditioning(p_e, S[:3, :3], np.zeros(3), S[:3, 3:], S[3:, 3:], keys, frame)
    assert ok is not None and ok.A_t.shape == (3, 3)
    # a position covariance smaller than what the errors alone imply: not positive definite
    assert FU.conditioning(p_e, 0.01 * S[:3, :3], np.zeros(3), S[:3, 3:], S[3:, 3:], keys,
                           frame) is None
    nan = S[3:, 3:].copy()
    nan[0, 0] = np.nan
    assert FU.conditioning(p_e, S[:3, :3], np.zeros(3), S[:3, 3:], nan, keys, frame) is None


def test_a_chain_fed_with_a_filters_information_increments_has_the_filters_marginal():
    """A Kalman filter on two Gauss-Markov errors with correlated measurements; its marginals'
    increments as factors on a graph chain with the same model (g = -e): the chain's marginal
    at every epoch, given the factors up to it, is the filter's."""
    rng = np.random.default_rng(5)
    sd, phi, n, K_ep = 3.0, 0.97, 2, 6
    em = FGE.gnss_error_model(sd, -1.0 / np.log(phi), 0.5, 1.0)
    e_true = rng.normal(size=n) * sd
    x, P = np.zeros(n), np.eye(n) * sd**2
    shares = []
    for _ in range(K_ep):
        if shares:
            x, P = phi * x, phi**2 * P + (1 - phi**2) * sd**2 * np.eye(n)
        H, R = rng.normal(size=(3, n)), np.diag(rng.uniform(0.5, 2.0, 3))
        z = H @ e_true + rng.multivariate_normal(np.zeros(3), R)
        Kg = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        x, P = x + Kg @ (z - H @ x), (np.eye(n) - Kg @ H) @ P
        shares.append((x.copy(), P.copy()))
    graph, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    prev = None
    for k, (x_k, P_k) in enumerate(shares):
        keys = [K.gnss_error_key(s, k) for s in range(n)]
        for s, key in enumerate(keys):
            vals.insert(key, 0.0)
            graph.add(FGE.chain_start_prior(s, k, em) if k == 0
                      else FGE.chain_link(s, k - 1, k, em, vals))
        Y, y = FGE.error_information(x_k, P_k, *(prev or (None, None)), sd, phi)
        graph.add(FGE.information_factor(keys, Y, y))
        prev = (x_k, P_k)
        est = gtsam.GaussNewtonOptimizer(graph, vals).optimize()
        cov = gtsam.Marginals(graph, est).jointMarginalCovariance(keys).fullMatrix()
        assert cov == pytest.approx(P_k, rel=1e-6)
        assert [est.atDouble(key) for key in keys] == pytest.approx(-x_k, abs=1e-6)  # 1 um
    assert FGE.information_factor(keys, np.zeros((n, n)), np.zeros(n)) is None
