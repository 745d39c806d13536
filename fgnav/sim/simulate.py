"""``simulate(scenario, seed) -> Dataset``: truth, IMU, GNSS and UWB of one swarm run."""

from __future__ import annotations

import dataclasses

import numpy as np

from fgnav import geodesy, ins
from fgnav.constants import C_M_PER_S, DEG
from fgnav.measurements import Dataset, SensorSpec, Truth
from fgnav.rotations import dcm_to_quat_wxyz, exp_so3, quat_wxyz_to_dcm
from fgnav.scenario import Scenario
from fgnav.sim import gnss_errors, sensors
from fgnav.sim.trajectory import make_swarm_path, truth_from_tangent

__all__ = ["simulate"]


def simulate(scenario: Scenario, seed: int | None = None, *, progress=None) -> Dataset:
    """Simulate one swarm run.

    Parameters
    ----------
    scenario : Scenario
        Validated scenario.
    seed : int, optional
        Overrides ``scenario.seed``. The same scenario and seed give identical datasets.
        Independent streams (trajectory, each UAV's IMU, GNSS, UWB, initial solution) are
        spawned from ``numpy.random.SeedSequence(seed)``, so changing one sensor's settings does
        not change the other sensors' draws.
    progress : callable(str), optional
        Called with a short message before each stage.

    Returns
    -------
    Dataset
    """
    if seed is not None:
        scenario = scenario.replace(seed=int(seed))
    say = progress or (lambda _msg: None)
    s = scenario
    U, W = s.n_uavs, s.swarm.wingmen
    ss = np.random.SeedSequence(s.seed)
    ss_path, ss_imu, ss_gnss, ss_uwb, ss_init = ss.spawn(5)
    rng_imu = [np.random.default_rng(x) for x in ss_imu.spawn(U)]
    rng_gnss = np.random.default_rng(ss_gnss)
    rng_uwb = np.random.default_rng(ss_uwb)
    rng_init = np.random.default_rng(ss_init)

    dt = s.imu.dt_s
    K = int(round(s.duration_s * s.imu.rate_hz)) + 1
    t_imu = np.arange(K) * dt

    say("trajectory")
    path = make_swarm_path(s, np.random.default_rng(ss_path))
    # One extra sample: IMU sample k covers [t_k, t_k + dt], the last one included.
    t_ext = np.arange(K + 1) * dt
    truth_gyro = np.empty((U, K, 3))
    truth_accel = np.empty((U, K, 3))
    truth_lla = np.empty((U, K, 3))
    truth_ecef = np.empty((U, K, 3))
    truth_vel = np.empty((U, K, 3))
    truth_quat = np.empty((U, K, 4))
    imu_gyro = np.empty((U, K, 3))
    imu_accel = np.empty((U, K, 3))
    gyro_bias = np.empty((U, K, 3))
    accel_bias = np.empty((U, K, 3))
    say("truth and inverse strapdown")
    # The closed-form path once for the swarm, then one UAV at a time (bounded memory).
    p_t, v_t, a_t = path.tangent_state(t_ext)
    for u in range(U):
        tr = truth_from_tangent(path.origin_lla, t_ext, p_t[u : u + 1], v_t[u : u + 1],
                                a_t[u : u + 1])
        g, a = ins.inverse(tr.lla[0], tr.vel_n[0], tr.C_nb[0], dt)
        truth_gyro[u], truth_accel[u] = g, a
        truth_lla[u] = tr.lla[0, :K]
        truth_ecef[u] = tr.ecef[0, :K]
        truth_vel[u] = tr.vel_n[0, :K]
        truth_quat[u] = dcm_to_quat_wxyz(tr.C_nb[0, :K])
    del p_t, v_t, a_t
    if not np.all(np.linalg.norm(truth_vel[..., :2], axis=-1) > 1.0):
        raise ValueError("trajectory has a horizontal speed below 1 m/s: attitude is undefined")

    say("IMU errors")
    for u in range(U):
        err = sensors.imu_errors(s.imu, K, rng_imu[u])
        gyro_bias[u] = err.gyro_bias
        accel_bias[u] = err.accel_bias
        imu_gyro[u] = truth_gyro[u] + err.gyro_bias + err.gyro_noise
        imu_accel[u] = truth_accel[u] + err.accel_bias + err.accel_noise

    say("GNSS")
    g = s.gnss
    step_g = int(round(s.imu.rate_hz / g.rate_hz))
    idx_g = np.arange(0, K, step_g)
    t_gnss = t_imu[idx_g]
    E = idx_g.size
    offset = rng_gnss.uniform(0.0, 12 * 3600.0)

    def sat_fn(t):
        return sensors.walker_constellation(g, t, offset)

    sat_e, sat_v = sensors.transmit_corrected(sat_fn, t_gnss, truth_ecef[0, idx_g])
    S = sat_e.shape[1]
    clk_b, clk_d = sensors.clock_states(g, U, E, 1.0 / g.rate_hz, rng_gnss)
    pr = np.full((U, E, S), np.nan)
    prr = np.full((U, E, S), np.nan)
    pr_err = np.full((U, E, S), np.nan)
    outage = (t_gnss >= g.outage_start_s) & (t_gnss < g.outage_start_s + g.outage_duration_s)
    realistic = g.error_model == "realistic"
    if realistic:  # a 6th child of the seed: the five streams above stay as they are
        ss_err = ss.spawn(1)[0]
        ss_common, *ss_rx = ss_err.spawn(1 + U)
        common = gnss_errors.draw_common(g, E, S, 1.0 / g.rate_hz, np.random.default_rng(ss_common))
        el_tracked = []
    for u in range(U):
        r_rx = truth_ecef[u, idx_g]
        elev = sensors.elevations(sat_e, r_rx)
        los = sat_e - r_rx[:, None, :]
        rng_m = np.linalg.norm(los, axis=-1)
        los /= rng_m[..., None]
        n_vis = g.host_visible if u == 0 else g.wingman_visible
        key = "gnss.host_visible" if u == 0 else "gnss.wingman_visible"
        vis = sensors.select_visible(elev, n_vis, g.elevation_mask_deg * DEG, key, los)
        vis[outage] = False
        v_rx_e = np.einsum("eij,ej->ei", geodesy.R_en_from_lla(truth_lla[u, idx_g]),
                           truth_vel[u, idx_g])
        rate = np.einsum("esk,esk->es", sat_v - v_rx_e[:, None, :], los)
        if realistic:
            n_pr, n_prr = gnss_errors.receiver_errors(g, common, elev, 1.0 / g.rate_hz,
                                                      np.random.default_rng(ss_rx[u]))
            el_tracked.append(elev[vis])
        else:
            n_pr = rng_gnss.standard_normal((E, S)) * g.pr_sigma_m
            n_prr = rng_gnss.standard_normal((E, S)) * g.prr_sigma_mps
        pr_u = rng_m + C_M_PER_S * clk_b[u][:, None] + n_pr
        prr_u = rate + C_M_PER_S * clk_d[u][:, None] + n_prr
        pr[u][vis] = pr_u[vis]
        pr_err[u][vis] = n_pr[vis]
        prr[u][vis] = prr_u[vis]

    say("UWB")
    w_cfg = s.uwb
    step_u = int(round(s.imu.rate_hz / w_cfg.rate_hz))
    idx_u = np.arange(0, K, step_u)
    t_uwb = t_imu[idx_u]
    M = idx_u.size
    truth_range = np.linalg.norm(truth_ecef[1:, idx_u] - truth_ecef[0, idx_u][None], axis=-1)
    k_drift = rng_uwb.uniform(-w_cfg.clock_drift_ratio, w_cfg.clock_drift_ratio, W)
    nlos, nlos_err, _ = sensors.nlos_episodes(w_cfg, t_uwb, W, rng_uwb)
    noise = rng_uwb.standard_normal((W, M)) * w_cfg.sigma_m
    uwb_range = truth_range * (1.0 + k_drift[:, None]) + noise + nlos_err

    say("initial solution")
    ini = s.init
    d_pos_n = rng_init.standard_normal((U, 3)) * ini.pos_sd_m
    R_en0 = geodesy.R_en_from_lla(truth_lla[:, 0])
    init_lla = geodesy.ecef_to_lla(truth_ecef[:, 0] + np.einsum("uij,uj->ui", R_en0, d_pos_n))
    init_vel = truth_vel[:, 0] + rng_init.standard_normal((U, 3)) * ini.vel_sd_mps
    phi = rng_init.standard_normal((U, 3)) * np.asarray(ini.att_sd_rad)
    C0 = quat_wxyz_to_dcm(truth_quat[:, 0])
    # Attitude error phi (ENU tilt): C_nb_est = exp(-[phi x]) C_nb_true (fgnav.ekf convention).
    init_quat = dcm_to_quat_wxyz(exp_so3(-phi) @ C0)

    spec = SensorSpec.from_scenario(s)
    if realistic:  # the model's total 1-sigma over the tracked measurements
        sd_pr, sd_prr = gnss_errors.spec_sd(g, np.concatenate(el_tracked), 1.0 / g.rate_hz)
        spec = dataclasses.replace(spec, gnss_pr_sd_m=sd_pr, gnss_prr_sd_mps=sd_prr)
    truth = Truth(
        gyro_radps=truth_gyro,
        accel_mps2=truth_accel,
        ecef_m=truth_ecef,
        lla=truth_lla,
        vel_enu_mps=truth_vel,
        quat_nb=truth_quat,
        gyro_bias_radps=gyro_bias,
        accel_bias_mps2=accel_bias,
        clock_bias_s=clk_b,
        clock_drift_s_per_s=clk_d,
        range_m=truth_range,
        uwb_nlos_error_m=nlos_err,
        uwb_nlos=nlos,
        uwb_clock_drift_ratio=k_drift,
        gnss_pr_error_m=pr_err,
    )
    return Dataset(
        t_imu_s=t_imu,
        imu_gyro_radps=imu_gyro,
        imu_accel_mps2=imu_accel,
        t_gnss_s=t_gnss,
        gnss_sat_ecef_m=sat_e,
        gnss_sat_vel_ecef_mps=sat_v,
        gnss_pr_m=pr,
        gnss_prr_mps=prr,
        t_uwb_s=t_uwb,
        uwb_range_m=uwb_range,
        origin_lla=np.asarray(s.origin.lla, dtype=float),
        init_lla=init_lla,
        init_vel_enu_mps=init_vel,
        init_quat_nb=init_quat,
        init_clock_bias_s=np.zeros(U),
        init_clock_drift_s_per_s=np.zeros(U),
        spec=spec,
        truth=truth,
        scenario=s,
    )
