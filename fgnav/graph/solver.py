"""GTSAM factor graphs of the swarm, solved incrementally (iSAM2, fixed-lag, sliding window)
and in batch (LM, GNC): the keyframe loop, :func:`run_graph`.

Graph per UAV u (keyframes k at ``GraphConfig.keyframe_hz``, GNSS epochs on keyframes):

* IMU factors x(u,k-1), v, b -> x(u,k), v, b (:mod:`.factors_imu`);
* per tracked satellite a pseudorange and a Doppler factor, and the receiver clock's factors
  (:mod:`.factors_gnss`);
* initial priors from the dataset's initial solution and the sensor settings
  (:func:`.settings.sensor_settings`).

Cooperation (:mod:`.factors_uwb`): ``host`` (host-centric): each wingman as a ``Point3`` per
keyframe at its own causal solution, linked by its solution-error chain, and ``RangeFactor3D``
x(0,k) -> l(i,k); ``swarm``: every UAV in one graph, ``RangeFactorPose3`` x(0,k) -> x(i,k).

The solver back-end (:mod:`.backends`, :mod:`.backend_sliding`) is chosen by
``GraphConfig.solver``; failures are recovered as :mod:`.recovery` describes.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from fgnav import geodesy
from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.backend_sliding import SlidingWindowBackend
from fgnav.graph.backends import (
    Backend,
    BatchBackend,
    FixedLagBackend,
    ISAM2Backend,
    optimize_gnc,
    optimize_lm,
)
from fgnav.graph.config import GraphConfig, GraphRun
from fgnav.graph.keyframe import KeyframeBuilder, KeyframeLayout
from fgnav.graph.recovery import GraphFailure, solve_keyframe
from fgnav.graph.settings import sensor_settings
from fgnav.graph.store import FactorStore
from fgnav.measurements import Dataset
from fgnav.solution import Solution

__all__ = ["GraphConfig", "GraphFailure", "GraphRun", "run_graph", "make_backend"]


def make_backend(cfg: GraphConfig, store: FactorStore, failures: list,
                 kf_dt_s: float) -> Backend:
    """The back-end of ``cfg.solver`` on ``store``, appending failure events to
    ``failures``."""
    if cfg.solver == "batch":
        gnc = cfg.batch_optimizer == "gnc"
        return BatchBackend(cfg, store, failures, kf_dt_s,
                            optimize=optimize_gnc if gnc else optimize_lm,
                            weighs_each_factor=gnc)
    cls = {"isam2": ISAM2Backend, "fixedlag": FixedLagBackend,
           "sliding": SlidingWindowBackend}[cfg.solver]
    return cls(cfg, store, failures, kf_dt_s)


class _Reader:
    """The newest estimates of every UAV read from the back-end into the builder's ``est``."""

    def __init__(self, backend: Backend, builder: KeyframeBuilder, uavs: list[int],
                 drift_clock: bool):
        self.backend, self.builder, self.uavs, self.drift_clock = (backend, builder, uavs,
                                                                    drift_clock)
        self.newest_pose = {}  # uav -> pose of the newest keyframe, after its update

    def read_poses(self, k: int) -> None:
        for u in self.uavs:
            self.newest_pose[u] = self.backend.pose(K.pose_key(u, k))

    def jump(self, k: int, pred) -> float:
        """Largest distance of a newest position from its IMU prediction [m], after reading
        the poses (read once per keyframe)."""
        self.read_poses(k)
        return max(float(np.linalg.norm(self.newest_pose[u].translation() - pred[u].position()))
                   for u in self.uavs)

    def read_estimates(self, k: int) -> None:
        """``builder.est[u]`` = (pose, velocity, bias, clock) of keyframe ``k``, the poses as
        last read by :meth:`read_poses`."""
        b = self.backend
        for u in self.uavs:
            vel = b.vector(K.vel_key(u, k))
            bias = b.bias(K.bias_key(u, k))
            clk = b.scalar(K.clock_key(u, k))
            if self.drift_clock:
                clk = (clk, b.scalar(K.clock_back_key(u, k)))
            self.builder.est[u] = (self.newest_pose[u], vel, bias, clk)
        for s, key in self.builder.gnss_error_keys(k):
            self.builder.gnss_err_est[s] = b.scalar(key)


def _solution(frame: model.TangentFrame, u, t, pos_t, vel_t, cov_t, mode) -> Solution:
    R_et = frame.R_et
    ecef = frame.to_e(pos_t)
    cov_e = R_et @ cov_t @ R_et.T
    lla = geodesy.ecef_to_lla(ecef)
    R_nt = np.swapaxes(frame.R_tn(lla), -1, -2)
    vel_n = np.einsum("nij,nj->ni", R_nt, vel_t)
    return Solution(t=t.copy(), ecef=ecef, cov_ecef=cov_e, vel_enu=vel_n, uav=u, mode=mode,
                    info={})


def run_graph(ds: Dataset, cfg: GraphConfig, mode: str, *, wingmen: list[Solution] | None = None,
              ranges=None, extra_var=None,
              wrap_backend: Callable[[Backend], Backend] | None = None) -> GraphRun:
    """Build and solve the graph of ``mode`` (``"host"`` or ``"swarm"``) on ``ds``.

    Parameters
    ----------
    ds : Dataset
    cfg : GraphConfig
    mode : str
        ``"host"``: host only, wingmen as Point3 with priors from ``wingmen`` (host-centric);
        ``"swarm"``: all UAVs jointly, pose-to-pose ranges.
    wingmen : list of Solution
        Causal wingman solutions at ``ds.t_uwb_s`` (host mode).
    ranges : ndarray (W, M), optional
        Ranges to use (NaN = drop), e.g. cleaned by an NLOS method; None = no UWB.
    extra_var : ndarray (W, M), optional
        Variance added to each range's sigma_UWB^2 [m^2].
    wrap_backend : callable, optional
        Applied to the back-end before the run (instrumentation or a test double); it must
        honour the :class:`.backends.Backend` interface.

    Returns
    -------
    GraphRun
        ``causal``: one Solution per UAV in the graph (estimate of keyframe k read right after
        the update at k); ``smoothed``: the final estimate of the back-ends that keep the full
        history (isam2, batch), else None.

    Raises
    ------
    ValueError
        Unknown mode, host mode with ranges but no wingmen, or a keyframe rate that does not
        fit the IMU, GNSS and UWB rates.
    GraphFailure
        A keyframe could not be solved after recovery (:mod:`.recovery`).
    """
    if mode not in ("host", "swarm"):
        raise ValueError(f"mode must be 'host' or 'swarm', got {mode!r}")
    if mode == "host" and ranges is not None and wingmen is None:
        raise ValueError("the host-centric graph needs the wingmen's solutions")
    uavs = [0] if mode == "host" else list(range(ds.n_uavs))
    sensors = sensor_settings(ds)
    frame = model.TangentFrame(np.asarray(ds.origin_lla, dtype=float))
    layout = KeyframeLayout(ds, cfg.keyframe_hz, sensors, ranges is not None)
    t_kf = ds.t_imu_s[layout.kf_idx]
    store = FactorStore(t_kf)
    failures: list[dict] = []
    backend = make_backend(cfg, store, failures, layout.kf_dt_s)
    if wrap_backend is not None:
        backend = wrap_backend(backend)
    builder = KeyframeBuilder(
        ds, cfg, mode, uavs, wingmen, ranges, extra_var, sensors=sensors, layout=layout,
        frame=frame, store=store, max_gap_kf=backend.max_gap_kf,
        keep_start_priors=backend.restarts_chains,
        merge_ranges=cfg.kernel is None and not backend.weighs_each_factor)
    reader = _Reader(backend, builder, uavs, builder.drift_clock)

    U, nk = len(uavs), layout.kf_idx.size
    out_pos = np.full((U, nk, 3), np.nan)
    out_vel = np.full((U, nk, 3), np.nan)
    out_cov = np.full((U, nk, 3, 3), np.nan)
    t_update, t_cov = [], []
    t_start = time.perf_counter()
    for k in range(nk):
        t_k = float(t_kf[k])
        graph, vals, kinds, pred = builder.build(k)
        store.append(graph, kinds)
        stamps = backend.admit(k, t_k, vals)
        t0 = time.perf_counter()
        solve_keyframe(backend, store, failures, k, t_k, graph, vals, stamps,
                       lambda k=k, pred=pred: reader.jump(k, pred), cfg.max_jump_m)
        t_update.append(time.perf_counter() - t0)
        reader.read_estimates(k)
        for j, u in enumerate(uavs):
            out_pos[j, k] = builder.est[u][0].translation()
            out_vel[j, k] = builder.est[u][1]
        if cfg.covariance:
            t0 = time.perf_counter()
            keys = [K.pose_key(u, k) for u in uavs]
            for j, (u, P) in enumerate(zip(uavs, backend.marginal_covariances(keys),
                                           strict=True)):
                if P is not None:  # tangent-frame position block of the pose covariance
                    R = builder.est[u][0].rotation().matrix()
                    out_cov[j, k] = R @ P[3:, 3:] @ R.T
            t_cov.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        if backend.after_update(k, t_k, builder.boundary_keys):
            reader.read_poses(k)  # the next prediction starts from the new solver
            reader.read_estimates(k)
        t_update[-1] += time.perf_counter() - t0
    runtime = time.perf_counter() - t_start

    causal = [_solution(frame, u, t_kf, out_pos[j], out_vel[j], out_cov[j], "causal")
              for j, u in enumerate(uavs)]
    info = {
        "keyframes": int(nk),
        "factors": int(builder.n_factors),
        "uwb_samples": int(builder.n_uwb_samples),
        "wingman_solutions_invalid": int(builder.n_wingman_invalid),
        "wingman_points_conditioned": int(builder.n_wingman_conditioned),
        "wingman_correction_factors": int(builder.n_wingman_information),
        "runtime_s": runtime,
        "update_ms_mean": 1e3 * float(np.mean(t_update)),
        "update_ms_p95": 1e3 * float(np.percentile(t_update, 95)),
        "covariance_ms_mean": 1e3 * float(np.mean(t_cov)) if t_cov else 0.0,
        "failures": failures,
    }
    smoothed = None
    est = backend.smoothed()
    if est is not None:
        smoothed = []
        for u in uavs:
            pos = np.array([est.atPose3(K.pose_key(u, k)).translation() for k in range(nk)])
            vel = np.array([est.atVector(K.vel_key(u, k)) for k in range(nk)])
            cov = np.full((nk, 3, 3), np.nan)  # smoothed marginals are not computed (cost)
            smoothed.append(_solution(frame, u, t_kf, pos, vel, cov, "smoothed"))
    info.update(backend.info())
    for s in causal + (smoothed or []):
        s.info.update(info)
    return GraphRun(causal=causal, smoothed=smoothed, info=info)
