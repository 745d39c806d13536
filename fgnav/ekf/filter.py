"""Thesis-baseline estimators: tightly coupled GNSS/INS EKF per UAV and the cooperative host.

Pipelines
---------
* :func:`run_tc` -- one UAV's closed-loop, tightly coupled GNSS/INS error-state EKF (thesis
  sec. 3.3 with the 20-state model of :mod:`fgnav.ekf.model`): INS mechanization at the IMU rate
  on bias-corrected samples, covariance propagation at ``EkfConfig.cov_rate_hz``, and at every
  GNSS epoch a sequential (Joseph-form) update with each tracked pseudorange and pseudorange
  rate, fed back into the INS, the bias estimates and the clock.
* :func:`run_wingmen` -- :func:`run_tc` for every wingman (run once per dataset; the solutions
  are what the host uses, shared at the UWB epochs).
* :func:`run_cooperative` -- the host's TC filter plus, at every UWB epoch, the
  distance-difference update of thesis secs. 4.1-4.3 with the wingmen's solutions.

Every pipeline returns a :class:`fgnav.solution.Solution` at the UWB epochs ``ds.t_uwb_s`` (the
state *after* any update at that time), ``mode = "causal"``: the estimate at t_m uses data up to
t_m only (the wingman solutions the host uses at t_m are themselves causal).

Order of updates at one epoch
-----------------------------
When a GNSS epoch and a UWB epoch fall on the same IMU sample (every 10th UWB epoch at 1 Hz /
10 Hz) the GNSS update is applied first, then the UWB update, each linearised at the state left
by the previous one. The range processor therefore sees the post-GNSS, pre-UWB host state.

Estimators never read truth: only ``imu_*``, ``t_*``, ``gnss_sat_*``, ``gnss_pr_m``,
``gnss_prr_mps``, ``uwb_range_m``, ``init_*`` and the sensor description ``ds.spec`` are used.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from fgnav import geodesy
from fgnav.config import EkfConfig
from fgnav.constants import C_M_PER_S
from fgnav.ekf import kernels as _k
from fgnav.ekf import model as _m
from fgnav.ekf.epoch import FilterTrace, RangeProcessor, UwbEpoch, raw_ranges
from fgnav.ekf.noise import initial_covariance, process_noise
from fgnav.measurements import Dataset
from fgnav.rotations import quat_wxyz_to_dcm
from fgnav.solution import SharedCorrections, Solution

__all__ = [
    "EkfConfig",
    "trace_tc",
    "run_tc",
    "run_wingmen",
    "trace_cooperative",
    "run_cooperative",
]


# ---- setup -----------------------------------------------------------------------------------
@dataclass
class _Run:
    """Arrays of one filter run (nominal state, covariance, inputs, outputs)."""

    lla: np.ndarray
    v_n: np.ndarray
    C_nb: np.ndarray
    bias: np.ndarray
    clk: np.ndarray
    P: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    q_c: np.ndarray
    prm: np.ndarray
    counts: np.ndarray
    gnss_idx: np.ndarray
    sat_e: np.ndarray
    sat_v: np.ndarray
    pr: np.ndarray
    prr: np.ndarray
    out_idx: np.ndarray
    out: tuple
    sat_cols: np.ndarray  # dataset satellite column of each column of sat_e / pr / prr
    err_out: tuple  # at the GNSS epochs: output row (-1: none), P_pos,err, P_err,err


def _cov_steps(ds: Dataset, cfg: EkfConfig) -> int:
    rate = ds.spec.imu_rate_hz
    if cfg.cov_rate_hz == 0.0:
        return 1
    if not (cfg.cov_rate_hz > 0 and cfg.cov_rate_hz <= rate):
        raise ValueError(
            f"EkfConfig.cov_rate_hz must be in (0, imu.rate_hz = {rate:g}], got {cfg.cov_rate_hz}"
        )
    n = rate / cfg.cov_rate_hz
    if abs(n - round(n)) > 1e-9:
        raise ValueError(
            f"imu.rate_hz / cov_rate_hz = {n:g} must be an integer (cov_rate_hz={cfg.cov_rate_hz})"
        )
    return int(round(n))


def _setup(ds: Dataset, uav: int, cfg: EkfConfig) -> _Run:
    spec = ds.spec
    if not 0 <= uav < ds.n_uavs:
        raise ValueError(f"uav must be in 0..{ds.n_uavs - 1}, got {uav}")
    gyro = np.ascontiguousarray(ds.imu_gyro_radps[uav], dtype=float)
    accel = np.ascontiguousarray(ds.imu_accel_mps2[uav], dtype=float)
    bad = ~(np.isfinite(gyro).all(axis=1) & np.isfinite(accel).all(axis=1))
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(
            f"UAV {uav}: IMU sample {k} (t = {ds.t_imu_s[k]:.3f} s) is not finite (NaN or inf);"
            f" {int(bad.sum())} bad samples in total. The EKF cannot mechanize them: repair or"
            " cut the IMU data first."
        )
    dt = ds.dt_imu
    prm = np.zeros(_k.N_PRM)
    prm[_k.PRM_DT] = dt
    prm[_k.PRM_NCOV] = _cov_steps(ds, cfg)
    prm[_k.PRM_INV_TAU_G] = 1.0 / spec.imu_gyro_markov_tau_s
    prm[_k.PRM_INV_TAU_A] = 1.0 / spec.imu_accel_markov_tau_s
    prm[_k.PRM_DECAY_G] = math.exp(-dt / spec.imu_gyro_markov_tau_s)
    prm[_k.PRM_DECAY_A] = math.exp(-dt / spec.imu_accel_markov_tau_s)
    # With error states the filter carries one per satellite column this UAV ever tracks;
    # the GNSS arrays are cut to those columns (untracked columns are skipped either way).
    err_sd = cfg.correlated_sd_m(spec.gnss_pr_sd_m)
    if cfg.gnss_error_states:
        cols = np.flatnonzero(np.isfinite(ds.gnss_pr_m[uav]).any(axis=0)
                              | np.isfinite(ds.gnss_prr_mps[uav]).any(axis=0))
        sel, n_err = cols, cols.size
        prm[_k.PRM_VAR_PR] = cfg.gnss_white_sd_m**2
        prm[_k.PRM_DECAY_E] = math.exp(-dt / cfg.gnss_error_tau_s)
        prm[_k.PRM_VAR_E] = err_sd**2
    else:
        cols, sel, n_err = np.arange(ds.gnss_pr_m.shape[2]), slice(None), 0
        prm[_k.PRM_VAR_PR] = spec.gnss_pr_sd_m**2
    prm[_k.PRM_VAR_PRR] = spec.gnss_prr_sd_mps**2
    prm[_k.PRM_USE_PRR] = 1.0 if cfg.use_prr else 0.0
    sig_uwb = spec.uwb_range_sd_m if cfg.uwb_sigma_m == 0.0 else float(cfg.uwb_sigma_m)
    prm[_k.PRM_VAR_UWB] = sig_uwb**2
    prm[_k.PRM_INFLATE] = 1.0 if cfg.inflate_wingman_cov else 0.0
    lla0 = np.array(ds.init_lla[uav], dtype=float)
    M = ds.t_uwb_s.size
    out = (
        np.empty((M, 3)),  # lla
        np.empty((M, 3)),  # v
        np.empty((M, 3, 3)),  # C
        np.empty((M, 9)),  # bias
        np.empty((M, 2 + n_err)),  # clock, pseudorange errors
        np.empty((M, 3, 3)),  # P_pos
        np.empty((M, _m.N_STATES + n_err)),  # P diag
    )
    return _Run(
        lla=lla0,
        v_n=np.array(ds.init_vel_enu_mps[uav], dtype=float),
        C_nb=np.ascontiguousarray(quat_wxyz_to_dcm(ds.init_quat_nb[uav])),
        bias=np.zeros(9),
        clk=np.concatenate([
            [ds.init_clock_bias_s[uav] * C_M_PER_S, ds.init_clock_drift_s_per_s[uav] * C_M_PER_S],
            np.zeros(n_err)]),
        P=initial_covariance(spec, lla0, n_err, err_sd),
        gyro=gyro,
        accel=accel,
        q_c=process_noise(spec),
        prm=prm,
        counts=np.zeros(_k.N_CNT, dtype=np.int64),
        gnss_idx=np.ascontiguousarray(ds.gnss_imu_index, dtype=np.int64),
        sat_e=np.ascontiguousarray(ds.gnss_sat_ecef_m[:, sel], dtype=float),
        sat_v=np.ascontiguousarray(ds.gnss_sat_vel_ecef_mps[:, sel], dtype=float),
        pr=np.ascontiguousarray(ds.gnss_pr_m[uav][:, sel], dtype=float),
        prr=np.ascontiguousarray(ds.gnss_prr_mps[uav][:, sel], dtype=float),
        out_idx=np.ascontiguousarray(ds.uwb_imu_index, dtype=np.int64),
        out=out,
        sat_cols=cols,
        err_out=(np.full(ds.gnss_imu_index.shape[0], -1, dtype=np.int64),
                 np.zeros((ds.gnss_imu_index.shape[0], 3, n_err)),
                 np.zeros((ds.gnss_imu_index.shape[0], n_err, n_err))),
    )


def _info(r: _Run, ds: Dataset, cfg: EkfConfig, runtime_s: float, kind: str) -> dict:
    c = r.counts
    info = {
        "estimator": "ekf",
        "pipeline": kind,
        "n_gnss_epochs": int(c[_k.CNT_GNSS_EPOCHS]),
        "n_pr": int(c[_k.CNT_PR]),
        "n_prr": int(c[_k.CNT_PRR]),
        "n_rejected": int(c[_k.CNT_REJECTED]),
        "n_cov_steps": int(c[_k.CNT_COV_STEPS]),
        "cov_rate_hz": float(ds.spec.imu_rate_hz / r.prm[_k.PRM_NCOV]),
        "use_prr": bool(cfg.use_prr),
        "gnss_error_states": bool(cfg.gnss_error_states),
        "runtime_s": float(runtime_s),
    }
    if cfg.gnss_error_states:
        info.update(gnss_error_sd_m=float(math.sqrt(r.prm[_k.PRM_VAR_E])),
                    gnss_error_tau_s=float(cfg.gnss_error_tau_s),
                    gnss_white_sd_m=float(cfg.gnss_white_sd_m))
    if kind == "cooperative":
        info.update(
            n_uwb_used=int(c[_k.CNT_UWB_USED]),
            n_uwb_skipped=int(c[_k.CNT_UWB_SKIPPED]),
            inflate_wingman_cov=bool(cfg.inflate_wingman_cov),
            wingman_error_tau_s=float(cfg.wingman_error_tau_s),
            uwb_sigma_m=float(math.sqrt(r.prm[_k.PRM_VAR_UWB])),
        )
    return info


def _corrections(r: _Run, cfg: EkfConfig) -> SharedCorrections | None:
    """The error-state estimates and covariances at the GNSS epochs on output rows."""
    rows, P_pe, P_ee = r.err_out
    n_err = P_ee.shape[1]
    held = np.flatnonzero(rows >= 0)
    if n_err == 0 or held.size == 0:
        return None
    lla, clk = r.out[0], r.out[4]
    m = rows[held]
    J = geodesy.jacobian_ecef_wrt_lla(lla[m])
    return SharedCorrections(gnss_epoch=held, row=m, sats=r.sat_cols[:n_err].copy(),
                             error_m=clk[m, 2:].copy(), cross_ecef_m2=J @ P_pe[held],
                             cov_m2=P_ee[held].copy(), sd_m=math.sqrt(r.prm[_k.PRM_VAR_E]),
                             tau_s=float(cfg.gnss_error_tau_s))


def _trace(r: _Run, ds: Dataset, uav: int, info: dict, cfg: EkfConfig) -> FilterTrace:
    lla, v, C, b, clk, P_pos, P_diag = r.out
    return FilterTrace(
        t=np.asarray(ds.t_uwb_s, dtype=float).copy(),
        lla=lla,
        vel_enu=v,
        C_nb=C,
        gyro_bias_const_rad_s=b[:, 0:3],
        gyro_bias_markov_rad_s=b[:, 3:6],
        accel_bias_markov_m_s2=b[:, 6:9],
        clock_bias_m=clk[:, 0],
        clock_drift_mps=clk[:, 1],
        gnss_error_m=clk[:, 2:],
        gnss_error_sats=r.sat_cols[: clk.shape[1] - 2].copy(),
        P_pos=P_pos,
        P_diag=P_diag,
        uav=uav,
        info=info,
        corrections=_corrections(r, cfg),
    )


# ---- tightly coupled filter ------------------------------------------------------------------
def trace_tc(ds: Dataset, uav: int, cfg: EkfConfig = EkfConfig()) -> FilterTrace:
    """Run the tightly coupled GNSS/INS EKF of one UAV; full :class:`FilterTrace`.

    See :func:`run_tc`.
    """
    r = _setup(ds, uav, cfg)
    t0 = time.perf_counter()
    _k.run_tc(r.lla, r.v_n, r.C_nb, r.bias, r.clk, r.P, r.gyro, r.accel, r.q_c, r.prm, r.counts,
              r.gnss_idx, r.sat_e, r.sat_v, r.pr, r.prr, r.out_idx, *r.out, *r.err_out)
    return _trace(r, ds, uav, _info(r, ds, cfg, time.perf_counter() - t0, "tc"), cfg)


def run_tc(ds: Dataset, uav: int, cfg: EkfConfig = EkfConfig()) -> Solution:
    """Tightly coupled GNSS/INS EKF of one UAV (thesis sec. 3.3), no cooperation.

    Parameters
    ----------
    ds : Dataset
        Only measurements, ``init_*`` and ``ds.spec`` are read.
    uav : int
        UAV index (0 = host).
    cfg : EkfConfig

    Returns
    -------
    Solution
        At ``ds.t_uwb_s`` (after any GNSS update at that time), mode "causal"; ``info`` holds
        the update counters (``n_pr``, ``n_prr``, ``n_gnss_epochs``, ``n_rejected``,
        ``n_cov_steps``) and ``runtime_s``.

    Raises
    ------
    ValueError
        Non-finite IMU samples, a bad ``uav`` index or ``cov_rate_hz``.
    """
    return trace_tc(ds, uav, cfg).solution()


def run_wingmen(ds: Dataset, cfg: EkfConfig = EkfConfig(), *, workers: int | None = None
                ) -> list[Solution]:
    """:func:`run_tc` for every wingman (UAVs 1..W), in parallel threads.

    The numba kernels release the GIL, so ``workers`` (default: the CPU count) filters run at
    once. Run this once per dataset and hand the list to every host pipeline.

    Returns
    -------
    list of Solution
        Index i holds UAV i + 1.
    """
    uavs = list(range(1, ds.n_uavs))
    if not uavs:
        return []
    n = max(1, min(len(uavs), workers or os.cpu_count() or 1))
    if n == 1:
        return [run_tc(ds, u, cfg) for u in uavs]
    with ThreadPoolExecutor(max_workers=n) as pool:
        return list(pool.map(lambda u: run_tc(ds, u, cfg), uavs))


# ---- cooperative host ------------------------------------------------------------------------
def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.flags.writeable = False
    return a


def trace_cooperative(
    ds: Dataset,
    wingmen: list[Solution],
    cfg: EkfConfig = EkfConfig(),
    range_processor: RangeProcessor | None = None,
    *,
    ranges: np.ndarray | None = None,
) -> FilterTrace:
    """The cooperative host filter with its full :class:`FilterTrace`; see
    :func:`run_cooperative`."""
    W, M = ds.n_wingmen, ds.t_uwb_s.size
    if len(wingmen) != W:
        raise ValueError(f"need {W} wingman solutions (UAVs 1..{W}), got {len(wingmen)}")
    for i, sol in enumerate(wingmen):
        if sol.uav != i + 1:
            raise ValueError(f"wingmen[{i}] is the solution of UAV {sol.uav}, expected {i + 1}")
        if sol.t.shape != ds.t_uwb_s.shape or np.any(np.abs(sol.t - ds.t_uwb_s) > 1e-6):
            raise ValueError(f"wingmen[{i}] is not sampled at ds.t_uwb_s (the UWB epochs)")
        if sol.mode != "causal":
            raise ValueError(f"wingmen[{i}] is a {sol.mode!r} solution; the host needs causal ones")
    raw = ds.uwb_range_m if ranges is None else np.asarray(ranges, dtype=float)
    if raw.shape != (W, M):
        raise ValueError(f"ranges must have shape (W, M) = {(W, M)}, got {raw.shape}")
    proc = raw_ranges if range_processor is None else range_processor

    r = _setup(ds, 0, cfg)
    sigma_uwb = math.sqrt(r.prm[_k.PRM_VAR_UWB])
    wing_e = _readonly(np.stack([w.ecef for w in wingmen], axis=1))  # (M, W, 3)
    wing_cov = _readonly(np.stack([w.cov_ecef for w in wingmen], axis=1))  # (M, W, 3, 3)
    wing_v = _readonly(np.stack([w.vel_enu for w in wingmen], axis=1))  # (M, W, 3)
    raw_t = _readonly(raw.T)  # (M, W)
    t_uwb = ds.t_uwb_s
    tau = float(cfg.wingman_error_tau_s)
    n_c = 3 * W if (cfg.inflate_wingman_cov and tau > 0.0) else 0
    Pxc = np.zeros((r.P.shape[0], n_c))
    Pcc = np.zeros((n_c, n_c))
    nan3 = np.full(3, np.nan)
    nan3.flags.writeable = False
    prev_e, prev_v, prev_t = nan3, nan3, math.nan
    r_pred = np.empty(3)
    cov_pred = np.empty((3, 3))
    zeros_w = np.zeros(W)
    t_proc = 0.0
    t0 = time.perf_counter()
    k, g = 0, 0
    for m in range(M):
        km = int(r.out_idx[m])
        g = _k.advance(r.lla, r.v_n, r.C_nb, r.bias, r.clk, r.P, Pxc, Pcc, r.gyro, r.accel,
                       r.q_c, r.prm, r.counts, k, km, g, r.gnss_idx, r.sat_e, r.sat_v, r.pr, r.prr)
        k = km
        if n_c:
            a = 0.0 if m == 0 else math.exp(-(t_uwb[m] - t_uwb[m - 1]) / tau)
            _k.consider_transition(Pxc, Pcc, wing_cov[m], a)
        _m._pos_cov_ecef(r.lla, r.P, r_pred, cov_pred)
        host_e = r_pred.copy()
        host_v = r.v_n.copy()
        host_c = cov_pred.copy()
        for a in (host_e, host_v, host_c):
            a.flags.writeable = False
        ctx = UwbEpoch(
            m=m,
            t_s=float(t_uwb[m]),
            ranges_m=raw_t[m],
            wing_ecef_m=wing_e[m],
            wing_cov_ecef_m2=wing_cov[m],
            wing_vel_enu_mps=wing_v[m],
            host_ecef_pred_m=host_e,
            host_vel_enu_pred_mps=host_v,
            host_cov_ecef_pred_m2=host_c,
            host_prev_ecef_m=prev_e,
            host_prev_vel_enu_mps=prev_v,
            host_prev_t_s=prev_t,
            n_sats=int(r.counts[_k.CNT_LAST_NSAT]),
            uwb_sigma_m=sigma_uwb,
        )
        tp = time.perf_counter()
        use, extra = proc(ctx)
        t_proc += time.perf_counter() - tp
        use = np.array(use, dtype=float)  # writable, whatever the processor returned
        extra = zeros_w if extra is None else np.ascontiguousarray(extra, dtype=float)
        if use.shape != (W,) or extra.shape != (W,):
            raise ValueError(
                f"range processor returned shapes {use.shape}, {extra.shape} at epoch {m};"
                f" expected ({W},), ({W},)"
            )
        if np.any(np.isfinite(use) & ~(extra >= 0.0)):
            raise ValueError(
                f"range processor returned a negative or NaN extra variance at epoch {m}"
            )
        _k.range_update(r.lla, r.v_n, r.C_nb, r.bias, r.clk, r.P, Pxc, Pcc, wing_e[m],
                        wing_cov[m], use, extra, r.prm, r.counts)
        _k.record(m, r.lla, r.v_n, r.C_nb, r.bias, r.clk, r.P, *r.out)
        prev_e = np.empty(3)
        _m._lla_to_ecef(r.lla, prev_e)
        prev_v = r.v_n.copy()
        prev_e.flags.writeable = False
        prev_v.flags.writeable = False
        prev_t = float(t_uwb[m])
    info = _info(r, ds, cfg, time.perf_counter() - t0, "cooperative")
    info["range_processor_s"] = float(t_proc)
    info["range_processor"] = getattr(proc, "__name__", type(proc).__name__)
    return _trace(r, ds, 0, info, cfg)


def run_cooperative(
    ds: Dataset,
    wingmen: list[Solution],
    cfg: EkfConfig = EkfConfig(),
    range_processor: RangeProcessor | None = None,
    *,
    ranges: np.ndarray | None = None,
) -> Solution:
    """Cooperative host filter: TC GNSS/INS plus the distance-difference UWB update.

    At each UWB epoch m (``ds.t_uwb_s``, on IMU samples ``ds.uwb_imu_index``), after any GNSS update
    at that sample, the range processor gets a :class:`UwbEpoch` and returns the ranges to use
    and extra variances; for each wingman i with a usable range (thesis secs. 4.1-4.3)::

        z_i = rho_hat_i - rho_i,   rho_hat_i = |r_host_INS - r_wing_i|   (ECEF)
        H_i = e_i^T J(lla_host) on the position-error states,  e_i = (r_host - r_wing_i)/rho_hat_i
        R_i = sigma_UWB^2 + e_i^T P_i e_i (if cfg.inflate_wingman_cov) + extra_var_i

    with ``r_wing_i``, ``P_i`` the wingman's solution (ECEF position and covariance) at t_m.
    With ``cfg.wingman_error_tau_s > 0`` (default 60 s) the ``e_i^T P_i e_i`` term enters
    through Schmidt-Kalman consider states for the wingmen's position errors instead (the
    innovation variance is the same at a first use, and the filter also keeps the correlation
    that re-using the same wingman errors at 10 Hz builds up; docs/design.md D10); ``0`` is the
    thesis' formula at every epoch.

    Parameters
    ----------
    ds : Dataset
    wingmen : list of Solution
        ``run_wingmen(ds, ...)``: UAVs 1..W at ``ds.t_uwb_s``, causal.
    cfg : EkfConfig
    range_processor : callable, optional
        :data:`RangeProcessor`; default :func:`raw_ranges`.
    ranges : ndarray, shape (W, M), optional
        Replaces ``ds.uwb_range_m`` as the raw ranges handed to the processor (e.g. the oracle
        pipeline's ranges with NaN where the true NLOS mask is set).

    Returns
    -------
    Solution
        Host (uav 0) at ``ds.t_uwb_s``, mode "causal"; ``info`` adds ``n_uwb_used``,
        ``n_uwb_skipped``, ``range_processor_s`` to the TC counters.
    """
    return trace_cooperative(ds, wingmen, cfg, range_processor, ranges=ranges).solution()
