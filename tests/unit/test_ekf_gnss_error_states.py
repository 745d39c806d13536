"""Per-satellite pseudorange-error states of the EKF (ekf.gnss_error_states): the covariance
step against a dense computation, the estimator keys, and a noise-free case in which the states
recover known constant biases."""

import dataclasses

import numpy as np
import pytest

from fgnav.config import EkfConfig, EstimatorConfig, ScenarioError
from fgnav.ekf import model as M
from fgnav.ekf import trace_tc
from fgnav.scenario import load_scenario
from fgnav.sim.simulate import simulate


def _random_cov(n, rng):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_error_state_step_is_the_dense_gauss_markov_step():
    rng = np.random.default_rng(3)
    S, nc = 5, 6
    lla = np.array([0.6, 2.0, 300.0])
    C = np.eye(3)
    F = np.empty((M.N_STATES, M.N_STATES))
    M.error_dynamics(lla, np.array([3.0, -2.0, 0.5]), C, np.array([0.1, 0.2, 9.8]),
                     1 / 300.0, 1 / 500.0, F)
    Phi = np.empty_like(F)
    dt = 0.01
    M.transition(F, dt, Phi)
    P = _random_cov(M.N_STATES + S, rng) * 1e-3
    Pxc = rng.normal(size=(M.N_STATES + S, nc)) * 1e-3
    phi, var = np.exp(-dt / 1800.0), 4.0
    # dense: the full transition diag(Phi, phi I), process noise var (1 - phi^2) on the errors
    T = np.eye(M.N_STATES + S)
    T[:M.N_STATES, :M.N_STATES] = Phi
    T[M.N_STATES:, M.N_STATES:] *= phi
    Q = np.zeros_like(P)
    Q[M.N_STATES:, M.N_STATES:] = np.eye(S) * var * (1 - phi**2)
    want = T @ P @ T.T + Q
    want_xc = T[:, :M.N_STATES] @ Pxc[:M.N_STATES] + np.vstack(
        [np.zeros((M.N_STATES, nc)), phi * Pxc[M.N_STATES:]])
    got, got_xc = P.copy(), Pxc.copy()
    M.propagate_gnss_errors(got, got_xc, Phi, phi, var)
    M.propagate_cross(got_xc, Phi)  # the navigation rows (the kernels call both)
    # the navigation block is propagate_cov's (tested elsewhere); compare everything else
    np.testing.assert_allclose(got[:M.N_STATES, M.N_STATES:], want[:M.N_STATES, M.N_STATES:],
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got[M.N_STATES:, M.N_STATES:], want[M.N_STATES:, M.N_STATES:],
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(got, got.T)
    np.testing.assert_allclose(got_xc, want_xc, rtol=1e-12, atol=1e-15)


def test_estimator_keys_are_validated():
    cfg = EstimatorConfig.from_dict({"ekf": {"gnss_error_states": True,
                                             "gnss_error_tau_s": float("inf")}})
    assert cfg.ekf.gnss_error_states and cfg.ekf.gnss_error_tau_s == np.inf
    for key, value in (("gnss_white_sd_m", 0.0), ("gnss_error_tau_s", 0.0),
                       ("gnss_error_sd_m", -1.0), ("gnss_error_states", "yes")):
        with pytest.raises(ScenarioError, match=f"ekf.{key}"):
            EstimatorConfig.from_dict({"ekf": {key: value}})
    assert EkfConfig(gnss_white_sd_m=1.0).correlated_sd_m(3.0) == pytest.approx(np.sqrt(8.0))


@pytest.fixture(scope="module")
def biased_ds(make_biased_dataset):
    """A noise-free 60 s run with known constant pseudorange biases (conftest)."""
    return make_biased_dataset(60.0)


def _errors(ds, tr):
    k = np.searchsorted(ds.t_imu_s, tr.t)
    return np.linalg.norm(tr.solution().ecef - ds.truth.ecef_m[0, k], axis=-1)


def test_error_states_recover_constant_biases(biased_ds):
    ds, bias = biased_ds
    cfg = EkfConfig(gnss_error_states=True, gnss_error_sd_m=5.0, gnss_error_tau_s=np.inf,
                    gnss_white_sd_m=0.01)
    tr = trace_tc(ds, 0, cfg)
    tracked = np.flatnonzero(np.isfinite(ds.gnss_pr_m[0]).any(axis=0))
    np.testing.assert_array_equal(tr.gnss_error_sats, tracked)  # one state per tracked column
    assert tr.P_diag.shape[1] == M.N_STATES + tracked.size
    last = np.flatnonzero(np.isfinite(ds.gnss_pr_m[0, -1]))
    assert last.size == 8
    g = tr.gnss_error_m[-1, np.searchsorted(tracked, last)]
    b = bias[last]
    # a part common to all satellites is indistinguishable from the receiver clock
    np.testing.assert_allclose(g - g.mean(), b - b.mean(), atol=0.05)  # 5 cm
    # without the states, trusting the pseudoranges as much, the biases reach the position
    tight = dataclasses.replace(ds, spec=dataclasses.replace(ds.spec, gnss_pr_sd_m=0.01))
    err_on, err_off = _errors(ds, tr), _errors(tight, trace_tc(tight, 0, EkfConfig()))
    settled = tr.t > tr.t[0] + 5.0
    assert np.max(err_on[settled]) < 0.1  # 10 cm
    assert np.max(err_off[settled]) > 0.5


def test_default_filter_has_no_error_states(biased_ds):
    ds, _ = biased_ds
    tr = trace_tc(ds, 0, EkfConfig())
    assert tr.gnss_error_m.shape == (tr.t.size, 0) and tr.P_diag.shape[1] == M.N_STATES


def test_filter_shares_its_error_estimates_and_their_covariance_with_the_position():
    """``Solution.corrections``: at every GNSS epoch on a UWB row, the error estimates of the
    trace and a joint covariance of (ECEF position, errors) that is positive semi-definite.
    Started at the scenario's metre-level initial error, the position error is mostly the
    satellites' errors: the position covariance given them is below half the marginal one."""
    ds = simulate(load_scenario("quick", ["swarm.wingmen=1", "uwb.nlos_links=0",
                                          "gnss.error_model=realistic"], duration_s=30.0))
    tr = trace_tc(ds, 1, EkfConfig(gnss_error_states=True))
    sh = tr.solution().corrections
    on_rows = np.flatnonzero(np.isin(ds.gnss_imu_index, ds.uwb_imu_index))
    np.testing.assert_array_equal(sh.gnss_epoch, on_rows)  # every GNSS epoch on a UWB row
    np.testing.assert_array_equal(ds.uwb_imu_index[sh.row], ds.gnss_imu_index[sh.gnss_epoch])
    np.testing.assert_array_equal(sh.sats, tr.gnss_error_sats)
    np.testing.assert_array_equal(sh.error_m, tr.gnss_error_m[sh.row])
    for j in (1, sh.row.size // 2, sh.row.size - 1):
        P = tr.cov_ecef[sh.row[j]]
        joint = np.block([[P, sh.cross_ecef_m2[j]], [sh.cross_ecef_m2[j].T, sh.cov_m2[j]]])
        assert np.linalg.eigvalsh(joint).min() > -1e-9 * np.abs(joint).max()
        A = np.linalg.solve(sh.cov_m2[j], sh.cross_ecef_m2[j].T).T
        cond = P - A @ sh.cross_ecef_m2[j].T
        assert np.trace(cond) < 0.5 * np.trace(P)  # the errors explain most of it
        assert np.linalg.eigvalsh(cond).min() > 0.0
    assert trace_tc(ds, 1, EkfConfig()).solution().corrections is None
