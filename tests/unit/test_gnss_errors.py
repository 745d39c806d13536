"""The correlated GNSS error model (fgnav.sim.gnss_errors): standard deviations, correlation
times, the common part's commonality, the rate errors, and the dataset's noise description."""

import numpy as np
import pytest

from fgnav.constants import C_M_PER_S, DEG
from fgnav.errors import DataError
from fgnav.measurements import load_dataset, save_dataset
from fgnav.scenario import GnssConfig, ScenarioError, load_scenario, scenario_from_dict
from fgnav.sim import gnss_errors as ge
from fgnav.sim.sensors import elevations
from fgnav.sim.simulate import simulate


def _lag1_tau_s(x: np.ndarray, dt_s: float) -> float:
    """Correlation time from the lag-1 autocorrelation of zero-mean series along axis 0."""
    rho = np.sum(x[1:] * x[:-1]) / np.sum(x[:-1] ** 2)
    return -dt_s / np.log(rho)


@pytest.mark.parametrize("name", ["sisre", "iono_zenith", "tropo_zenith"])
def test_common_processes_have_their_sd_and_correlation_time(name):
    cfg = GnssConfig()
    sd = getattr(cfg, f"{name}_sd_m")
    tau = getattr(cfg, {"sisre": "sisre_tau_s", "iono_zenith": "iono_tau_s",
                        "tropo_zenith": "tropo_tau_s"}[name])
    dt = tau / 20.0  # 20 samples per correlation time, 1000 correlation times per series
    common = ge.draw_common(cfg, 20000, 40, dt, np.random.default_rng(3))
    x = getattr(common, f"{name}_m")
    assert np.std(x) == pytest.approx(sd, rel=0.10)
    assert _lag1_tau_s(x, dt) == pytest.approx(tau, rel=0.20)


def _zero_common(n_epochs, n_sats):
    z = np.zeros((n_epochs + 1, n_sats))
    return ge.CommonErrors(sisre_m=z, iono_zenith_m=z, tropo_zenith_m=z[:, 0])


def test_multipath_has_its_elevation_dependent_sd_and_correlation_time():
    cfg = GnssConfig(receiver_noise_sd_m=0.0)
    dt, E, S = 1.0, 4000, 60
    elev = np.broadcast_to(np.linspace(5.0, 85.0, S) * DEG, (E, S))
    pr, _ = ge.receiver_errors(cfg, _zero_common(E, S), elev, dt, np.random.default_rng(4))
    want = ge.multipath_sd_m(cfg, elev[0])
    got = np.std(pr, axis=0)
    # each satellite's series is 200 correlation times long: its sample sd is within ~10 %
    assert np.median(np.abs(got / want - 1.0)) < 0.05
    assert np.all(np.abs(got / want - 1.0) < 0.20)
    assert _lag1_tau_s(pr / want, dt) == pytest.approx(cfg.multipath_tau_s, rel=0.20)
    # multipath grows toward the horizon: 0.13 m at 90 deg, 0.13 + 0.53 m at 0 deg
    assert ge.multipath_sd_m(cfg, np.array([np.pi / 2]))[0] == pytest.approx(0.13, abs=1e-3)
    assert ge.multipath_sd_m(cfg, np.array([0.0]))[0] == pytest.approx(0.66, abs=1e-9)


def test_receiver_noise_is_white_with_its_sd():
    cfg = GnssConfig(multipath_sd_m=0.0, multipath_low_elev_sd_m=0.0)
    E, S = 5000, 20
    pr, prr = ge.receiver_errors(cfg, _zero_common(E, S), np.full((E, S), 0.7), 1.0,
                                 np.random.default_rng(5))
    assert np.std(pr) == pytest.approx(cfg.receiver_noise_sd_m, rel=0.10)
    assert abs(np.sum(pr[1:] * pr[:-1]) / np.sum(pr**2)) < 0.05  # no lag-1 correlation
    assert np.std(prr) == pytest.approx(cfg.receiver_rate_noise_sd_mps, rel=0.10)


def test_common_part_is_common_and_cancels_between_receivers():
    cfg = GnssConfig()
    dt, E, S = 1.0, 3000, 30
    common = ge.draw_common(cfg, E, S, dt, np.random.default_rng(6))
    elev = np.broadcast_to(np.linspace(20.0, 85.0, S) * DEG, (E, S))
    # two receivers 200 m apart see a satellite ~20000 km away within ~1e-5 rad of elevation
    own0 = GnssConfig(multipath_sd_m=0.0, multipath_low_elev_sd_m=0.0, receiver_noise_sd_m=0.0)
    c_a, _ = ge.receiver_errors(own0, common, elev, dt, np.random.default_rng(7))
    c_b, _ = ge.receiver_errors(own0, common, elev + 1e-5, dt, np.random.default_rng(8))
    # zero-mean processes: the correlation over realisations (satellites, epochs), not over
    # one series much shorter than the correlation times
    corr = np.sum(c_a * c_b) / np.sqrt(np.sum(c_a * c_a) * np.sum(c_b * c_b))
    assert corr > 0.95
    # with each receiver's own multipath and noise, the difference keeps only those
    pr_a, _ = ge.receiver_errors(cfg, common, elev, dt, np.random.default_rng(7))
    pr_b, _ = ge.receiver_errors(cfg, common, elev + 1e-5, dt, np.random.default_rng(8))
    own_sd = np.sqrt(ge.multipath_sd_m(cfg, elev[0]) ** 2 + cfg.receiver_noise_sd_m**2)
    assert np.std(pr_a - pr_b, axis=0) == pytest.approx(np.sqrt(2.0) * own_sd, rel=0.15)


def test_rate_error_is_the_discrete_derivative_plus_white_noise():
    cfg = GnssConfig()
    dt, E, S = 1.0, 5000, 30
    common = ge.draw_common(cfg, E, S, dt, np.random.default_rng(9))
    elev = np.full((E, S), 40.0 * DEG)
    cfg0 = GnssConfig(receiver_noise_sd_m=0.0, receiver_rate_noise_sd_mps=0.0)
    pr, prr = ge.receiver_errors(cfg0, common, elev, dt, np.random.default_rng(10))
    # without white noise, the rate is exactly the backward difference of the range error
    np.testing.assert_allclose(prr[1:], np.diff(pr, axis=0) / dt, atol=1e-12)  # 1 pm/s
    _, prr = ge.receiver_errors(cfg, common, elev, dt, np.random.default_rng(10))
    _, sd_prr = ge.error_sd(cfg, np.array([40.0 * DEG]), dt)
    assert np.std(prr) == pytest.approx(sd_prr[0], rel=0.10)


def test_mapping_functions_at_zenith_and_low_elevation():
    # IS-GPS-200 obliquity: 1 + 16 (0.53 - 0.5)^3 at zenith, ~3 at 5 deg
    assert ge.iono_mapping(np.array([np.pi / 2]))[0] == pytest.approx(1.000432, abs=1e-6)
    assert 2.8 < ge.iono_mapping(np.array([5 * DEG]))[0] < 3.1
    assert ge.tropo_mapping(np.array([np.pi / 2]))[0] == pytest.approx(1.0, abs=2e-3)
    assert ge.tropo_mapping(np.array([30 * DEG]))[0] == pytest.approx(1.0 / 0.5, rel=0.01)


def test_spec_sd_is_the_rms_of_the_model_sd():
    cfg = GnssConfig()
    el = np.array([15.0, 45.0, 80.0]) * DEG
    sd, sd_rate = ge.spec_sd(cfg, el, 1.0)
    each, each_rate = ge.error_sd(cfg, el, 1.0)
    assert sd == pytest.approx(np.sqrt(np.mean(each**2)), rel=1e-12)
    assert sd_rate == pytest.approx(np.sqrt(np.mean(each_rate**2)), rel=1e-12)
    assert np.all(np.diff(each) < 0)  # errors shrink with elevation


def test_error_model_key_is_validated():
    with pytest.raises(ScenarioError, match="gnss.error_model"):
        scenario_from_dict({"gnss": {"error_model": "coloured"}})
    with pytest.raises(ScenarioError, match="gnss.multipath_tau_s"):
        scenario_from_dict({"gnss": {"error_model": "realistic", "multipath_tau_s": 0.0}})


# ---- in the simulator and the dataset -----------------------------------------------------------


@pytest.fixture(scope="module")
def small_datasets():
    """White and realistic 30 s runs of a host and two wingmen, same seed."""
    over = ["swarm.wingmen=2", "uwb.nlos_links=0"]
    white = simulate(load_scenario("quick", over, duration_s=30.0))
    real = simulate(load_scenario("quick", over + ["gnss.error_model=realistic"],
                                  duration_s=30.0))
    return white, real


def _measured_error(ds):
    t = ds.truth
    r = t.ecef_m[:, ds.gnss_imu_index]
    rho = np.linalg.norm(ds.gnss_sat_ecef_m[None] - r[:, :, None], axis=-1)
    return ds.gnss_pr_m - rho - C_M_PER_S * t.clock_bias_s[..., None]


def test_truth_records_the_pseudorange_error(small_datasets):
    for ds in small_datasets:
        e = ds.truth.gnss_pr_error_m
        np.testing.assert_array_equal(np.isfinite(e), np.isfinite(ds.gnss_pr_m))
        np.testing.assert_allclose(e, _measured_error(ds), atol=1e-6)  # 1 um


def test_realistic_keeps_the_other_streams_and_describes_its_total_sd(small_datasets):
    white, real = small_datasets
    # only the pseudorange (rate) errors change: trajectory, IMU, clocks, UWB are the same draws
    np.testing.assert_array_equal(white.imu_gyro_radps, real.imu_gyro_radps)
    np.testing.assert_array_equal(white.truth.clock_bias_s, real.truth.clock_bias_s)
    np.testing.assert_array_equal(white.uwb_range_m, real.uwb_range_m)
    assert white.spec.gnss_pr_sd_m == 3.0  # the white model's key
    el = []
    for u in range(real.n_uavs):
        r = real.truth.ecef_m[u, real.gnss_imu_index]
        el.append(elevations(real.gnss_sat_ecef_m, r)[np.isfinite(real.gnss_pr_m[u])])
    sd, sd_rate = ge.spec_sd(GnssConfig(), np.concatenate(el), 1.0)
    assert real.spec.gnss_pr_sd_m == pytest.approx(sd, rel=1e-12)
    assert real.spec.gnss_prr_sd_mps == pytest.approx(sd_rate, rel=1e-12)
    # the common part: the host's and a wingman's errors of the same satellite move together
    e = real.truth.gnss_pr_error_m
    both = np.isfinite(e[0]) & np.isfinite(e[1])
    assert both.sum() > 30
    d = e[0][both] - e[1][both]
    assert np.std(d) < 0.5 * np.sqrt(np.mean(e[0][both] ** 2))


def test_dataset_without_the_optional_truth_array_loads(small_datasets, tmp_path):
    _, real = small_datasets
    p = save_dataset(real, tmp_path / "r.npz")
    back = load_dataset(p)
    np.testing.assert_array_equal(back.truth.gnss_pr_error_m, real.truth.gnss_pr_error_m)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files if k != "truth_gnss_pr_error_m"}
    old = tmp_path / "old.npz"
    np.savez(old, **arrays)
    ds = load_dataset(old)
    assert ds.truth is not None and ds.truth.gnss_pr_error_m is None
    arrays.pop("truth_range_m")
    np.savez(old, **arrays)
    with pytest.raises(DataError, match="all or nothing"):
        load_dataset(old)
