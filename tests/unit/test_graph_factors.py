"""Factor builders of the graphs (pure functions) and the back-end factory, without a run."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgnav.graph import factors_gnss as FG
from fgnav.graph import factors_imu as FI
from fgnav.graph import factors_uwb as FU
from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.backend_sliding import SlidingWindowBackend
from fgnav.graph.backends import UNBOUNDED_GAP_KF, BatchBackend, FixedLagBackend, ISAM2Backend
from fgnav.graph.config import RANGE_VAR_FLOOR_M2, GraphConfig
from fgnav.graph.settings import sensor_settings
from fgnav.graph.solver import make_backend
from fgnav.graph.store import FactorStore
from fgnav.rotations import quat_wxyz_to_dcm
from fgnav.scenario import load_scenario
from fgnav.sim import simulate

NOISE_FREE = [
    "imu.noise_free=true", "gnss.pr_sigma_m=0", "gnss.prr_sigma_mps=0", "init.pos_sd_m=0",
    "init.vel_sd_mps=0", "init.att_sd_deg=[0, 0, 0]", "gnss.clock_h0=0", "gnss.clock_h_2=0",
    "uwb.sigma_m=0", "uwb.nlos_links=0", "uwb.clock_drift_ratio=0",
]


@pytest.fixture(scope="module")
def ds():
    return simulate(load_scenario("quick", NOISE_FREE, duration_s=12.0))


def _truth(ds, frame, u, i):
    return frame.nav_state(ds.truth.lla[u, i], ds.truth.vel_enu_mps[u, i],
                           quat_wxyz_to_dcm(ds.truth.quat_nb[u, i]))


def test_sensor_settings_are_the_scenario_noise_in_si(ds):
    s, sn = ds.scenario, sensor_settings(ds)
    assert sn.gyro_arw_rpsd == s.imu.gyro_arw_rpsd
    assert sn.accel_markov_sd_m_s2 == s.imu.accel_markov_sd_m_s2
    assert sn.clock_drift_rpsd == s.gnss.clock_drift_rpsd == 0.0
    assert sn.clock_drift_init_sd_s_per_s == s.gnss.clock_drift_init_sd
    assert sn.uwb_sigma_m == s.uwb.sigma_m and sn.uwb_rate_hz == s.uwb.rate_hz
    assert sn.init_att_sd_rad == pytest.approx(np.deg2rad(s.init.att_sd_deg))
    with pytest.raises(AttributeError):
        sn.pr_sigma_m = 1.0  # frozen


def test_gnss_imu_and_clock_builders_vanish_at_truth(ds):
    """The builders' pseudorange, Doppler (drift clock), IMU and clock factors between two
    true states of the noise-free dataset have ~0 residuals."""
    sn = sensor_settings(ds)
    frame = model.TangentFrame(ds.origin_lla)
    u, e, k = 0, 6, 1
    i0, i = int(ds.gnss_imu_index[e - 1]), int(ds.gnss_imu_index[e])
    st0, st = _truth(ds, frame, u, i0), _truth(ds, frame, u, i)
    T = (i - i0) * ds.dt_imu
    noise = FG.gnss_noise(sn, T, drift_clock=True, clock_sd_floor_s=0.0)
    b, d = ds.truth.clock_bias_s[u], ds.truth.clock_drift_s_per_s[u]
    vals = gtsam.Values()
    for kk, s_, ee in ((0, st0, e - 1), (1, st, e)):
        vals.insert(K.pose_key(u, kk), s_.pose())
        vals.insert(K.vel_key(u, kk), s_.velocity())
        vals.insert(K.bias_key(u, kk), gtsam.imuBias.ConstantBias())
        vals.insert(K.clock_key(u, kk), float(b[ee]))
        vals.insert(K.clock_back_key(u, kk), float(b[ee] - T * d[ee]))
    factors = FG.gnss_factors(ds, u, k, e, st, frame, noise, use_doppler=True)
    n_vis = int(np.isfinite(ds.gnss_pr_m[u, e]).sum())
    assert [kind for _, kind in factors] == ["gnss"] * (2 * n_vis) and n_vis == 8
    for f, _ in factors:
        assert abs(f.unwhitenedError(vals)[0]) < 1e-4  # 0.1 mm, 0.1 mm/s
    assert FG.gnss_factors(ds, u, k, None, st, frame, noise, use_doppler=True) == []
    step = FI.imu_step(u, k, ds.imu_accel_mps2[u], ds.imu_gyro_radps[u], ds.dt_imu, i0, i,
                       st0.pose(),
                       st0.velocity(), gtsam.imuBias.ConstantBias(), frame=frame, sensors=sn,
                       integration_cov=1e-6, gauss_markov=False,
                       bias_phi=np.ones(6), track_at={i0 + 50})
    err = step.factor.unwhitenedError(vals)
    assert np.all(np.abs(err[:3]) < 1e-6) and np.all(np.abs(err[3:9]) < 1e-3)
    assert sorted(step.track) == [i0 + 50, i]
    assert step.pred.position() == pytest.approx(st.position(), abs=1e-3)  # 1 mm
    tr = FG.clock_transition_factor(u, k, noise, vals)
    assert tr.error(vals) < 1e-6
    prior, back = FG.clock_state_prior(u, float(b[e - 1]), float(d[e - 1]), sn, noise)
    assert back == pytest.approx(b[e - 1] - T * d[e - 1], abs=1e-15)
    vals0 = gtsam.Values()
    vals0.insert(K.clock_key(u, 0), float(b[e - 1]))
    vals0.insert(K.clock_back_key(u, 0), back)
    assert prior.error(vals0) < 1e-12


def test_initial_priors_and_gauss_markov_bias_guess(ds):
    sn = sensor_settings(ds)
    frame = model.TangentFrame(ds.origin_lla)
    st = frame.init_state(ds, 0)
    priors = FI.initial_priors(0, st, sn)
    assert [f.keys()[0] for f, _ in priors] == [K.pose_key(0, 0), K.vel_key(0, 0),
                                                K.bias_key(0, 0)]
    bias = gtsam.imuBias.ConstantBias(np.full(3, 0.02), np.full(3, 1e-5))
    phi = np.r_[np.full(3, 0.5), np.ones(3)]
    step = FI.imu_step(0, 1, ds.imu_accel_mps2[0], ds.imu_gyro_radps[0], ds.dt_imu, 0, 100,
                       st.pose(),
                       st.velocity(), bias, frame=frame, sensors=sn, integration_cov=1e-6,
                       gauss_markov=True, bias_phi=phi, track_at=set())
    assert isinstance(step.factor, gtsam.ImuFactor)
    assert step.bias_guess.vector() == pytest.approx(phi * bias.vector(), rel=1e-15)


def test_link_ranges_are_moved_to_the_keyframe_and_merged():
    """Ranges measured along a relative motion, moved by the predicted change of the
    distance, all equal the distance at the keyframe; NaN samples are dropped; the merged
    range is the inverse-variance mean with the same cost up to a constant."""
    uwb_idx = np.arange(0, 101, 10)
    ik, epochs = 100, np.arange(1, 11)

    def p_h(i):
        return np.array([0.3 * i, 0.01 * i**2, 5.0])

    def p_w(i):
        return np.array([40.0 - 0.1 * i, 3.0, 0.02 * i])

    host_track = {int(uwb_idx[m]): p_h(uwb_idx[m]) for m in epochs}
    r = np.array([np.linalg.norm(p_h(uwb_idx[m]) - p_w(uwb_idx[m])) for m in epochs])
    r[3] = np.nan
    extra = np.zeros(uwb_idx.size)
    extra[5] = 0.04
    r_c, var = FU.link_ranges(r, epochs, uwb_idx, ik, host_track, p_h(ik), p_w(ik),
                              lambda m: p_w(uwb_idx[m]), 0.1, extra)
    d_k = np.linalg.norm(p_h(ik) - p_w(ik))
    assert len(r_c) == 9 and r_c == pytest.approx(np.full(9, d_k), abs=1e-9)
    assert var == pytest.approx([0.01] * 3 + [0.05] + [0.01] * 5)  # epoch 5: extra 0.04 m^2
    assert FU.link_ranges(r[:1], epochs[:1], uwb_idx, ik, host_track, p_h(ik), p_w(ik),
                          lambda m: p_w(uwb_idx[m]), 0.0)[1] == [RANGE_VAR_FLOOR_M2]
    rng = np.random.default_rng(1)
    rs, vs = list(10.0 + rng.standard_normal(5)), list(rng.uniform(0.01, 0.1, 5))
    (rm,), (vm,) = FU.merge_gaussian(rs, vs)

    def cost(x):
        return sum((x - a) ** 2 / v for a, v in zip(rs, vs, strict=True)) - (x - rm) ** 2 / vm

    assert cost(9.0) == pytest.approx(cost(11.5), rel=1e-9)
    assert FU.merge_gaussian([1.0], [0.5]) == ([1.0], [0.5])


def test_range_noise_is_cached_and_factor_types():
    rn = FU.RangeNoise("huber", 0.0)
    assert rn(0.0225) is rn(0.0225) and rn(0.0225) is not rn(0.04)
    f = FU.range_factor(3, K.point_key(1, 3), 50.0, rn(0.0225), to_point=True)
    assert isinstance(f, gtsam.RangeFactor3D)
    f = FU.range_factor(3, K.pose_key(1, 3), 50.0, rn(0.0225), to_point=False)
    assert isinstance(f, gtsam.RangeFactorPose3)


@pytest.mark.parametrize(("cfg", "cls", "gap", "weighs"), [
    (GraphConfig(), ISAM2Backend, UNBOUNDED_GAP_KF, False),
    (GraphConfig(solver="fixedlag", fixed_lag_s=5.0), FixedLagBackend, 4, False),
    (GraphConfig(solver="sliding", fixed_lag_s=5.0), SlidingWindowBackend, 4, False),
    (GraphConfig(solver="batch"), BatchBackend, UNBOUNDED_GAP_KF, False),
    (GraphConfig(solver="batch", batch_optimizer="gnc"), BatchBackend, UNBOUNDED_GAP_KF, True),
])
def test_backend_factory(cfg, cls, gap, weighs):
    b = make_backend(cfg, FactorStore(np.arange(3.0)), [], 1.0)
    assert type(b) is cls and b.max_gap_kf == gap and b.weighs_each_factor is weighs
    assert b.restarts_chains is (cls is FixedLagBackend)
    if cls is not BatchBackend:  # the windowed back-ends keep no full history
        assert (b.smoothed() is None) is (cls in (FixedLagBackend, SlidingWindowBackend))

