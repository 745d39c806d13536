"""GTSAM factor graphs of the swarm, solved incrementally (iSAM2, fixed-lag) and in batch (LM,
GNC). See :func:`run_graph`.

Graph per UAV u (keyframes k at ``GraphConfig.keyframe_hz``, GNSS epochs on keyframes):

* ``CombinedImuFactor`` x(u,k-1), v, b -> x(u,k), v, b from the 100 Hz IMU (:mod:`.model`),
  or with ``imu_bias_model = "gauss-markov"`` an ``ImuFactor`` and a linear bias transition;
* per tracked satellite ``PseudorangeFactorArm`` on x(u,k), c(u,k) and ``DopplerFactorArm`` on
  x(u,k), v(u,k), d(u,k), c(u,k) (pseudorange rate in m/s: wavelength -1), with
  ``ecef_T_nav``;
* clock (``GraphConfig.clock_model = "drift"``): the two-state clock [b_k, d_k] carried by the
  bias key c(u,k) = b_k and the back key d(u,k) = b_k - T d_k (T the keyframe interval), so
  the Doppler factor's (c - d) / T is the drift at t_k; a prior on [b_0, d_0] and the exact
  transition [b_k, d_k] = F [b_{k-1}, d_{k-1}] + w, w ~ N(0, Q) as linear factors
  (:func:`.model.clock_process_noise`, :func:`.model.clock_gaussian_factor`). The former
  ``"second-difference"`` model (drift implicit in consecutive biases, Doppler sigma inflated,
  clock sigma floored) is kept for comparison;
* initial priors from the dataset's initial solution and the scenario's ``init`` sigmas.

Cooperation:

* ``host`` (thesis-equivalent): at each keyframe, for each wingman with a usable range, a
  ``Point3`` l(i,k) at the wingman's own causal solution and ``RangeFactor3D`` x(0,k) ->
  l(i,k). The points of a wingman form its solution-error chain (``_Builder._wingman_point``):
  a ``PriorFactorPoint3`` (the shared mean and covariance) where a chain starts, a linear
  Gauss-Markov link to the previous point after it, so each point's marginal is the shared
  covariance and marginalising it adds e^T P_i e to the range variance: thesis sec. 4.3
  without hand-written inflation;
* ``swarm``: every UAV in one graph, ``RangeFactorPose3`` x(0,k) -> x(i,k).

UWB epochs between keyframes (rule): every UWB sample j in (t_{k-1}, t_k] becomes its own range
factor at keyframe k, its range moved to t_k by the predicted change of the distance,
``r_j + (d_hat(t_k) - d_hat(t_j))``, with ``d_hat`` from the IMU prediction of the host (and of
the wingman in the swarm graph, or its shared solution in the host graph: along the arc it
followed before its own update at t_k, ``_Builder._wing_arc_end``; the sample at t_k is not
moved). With a robust kernel
(and for GNC, which weighs each factor) each such sample is its own range factor, so the kernel
acts on every UWB sample. With Gaussian ranges (raw, cleaned, flagged, oracle) the samples of one
link at one keyframe share one measurement function, and their inverse-variance mean is added as
a single factor: exactly the same cost up to a constant, with a tenth of the factors (the NLOS
processing has already seen every sample).

Failures: an ``IndeterminantLinearSystemException`` (a ``RuntimeError`` in Python) or a
diverging update (position jump > ``max_jump_m`` from the IMU prediction) is recorded with its
time and keys, and iSAM2 is rebuilt from the full graph with QR factorisation (relinearised at
its own solution; fixed-lag: the lag window, wingman chains it cuts restarted); if that fails
too the keyframe's GNSS and UWB factors are dropped and the rebuild retried; a third failure
raises :class:`GraphFailure` (the pipeline layer records it). ``Solution.info["failures"]``
lists every event.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgnav import geodesy
from fgnav.measurements import Dataset
from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.solution import Solution

__all__ = ["GraphConfig", "GraphFailure", "GraphRun", "run_graph"]


@dataclass(frozen=True)
class GraphConfig:
    """Settings of the graph estimators.

    Attributes
    ----------
    keyframe_hz : float
        Keyframe rate [Hz]; a multiple of the GNSS rate and a divisor of the UWB rate.
    solver : str
        ``"isam2"`` (full history), ``"fixedlag"`` (``IncrementalFixedLagSmoother``),
        ``"sliding"`` (iSAM2 over a sliding window re-anchored on a marginal prior, see
        ``_Builder._slide``) or ``"batch"`` (iSAM2 causal pass, then LM or GNC over
        everything).
    batch_optimizer : str
        ``"lm"`` or ``"gnc"`` (``GncLMOptimizer``; UWB factors Gaussian, the others known
        inliers).
    fixed_lag_s : float
        Lag of the fixed-lag smoother [s]; for ``"sliding"`` the history kept at a re-anchoring.
    window_s : float
        ``"sliding"``: period of the anchors [s] (the iSAM2 history then spans between
        ``fixed_lag_s`` and ``fixed_lag_s + window_s``).
    factorization : str
        ``"CHOLESKY"`` (fast) or ``"QR"``; failures are retried with QR anyway.
    relinearize_skip, relinearize_threshold, wildfire : iSAM2 settings.
        Threshold 1.0 (0 selects a per-type map, :func:`_threshold_map`) and wildfire 0.01:
        measured on 900 s of thesis_8sats, the update time stays ~2 ms instead of growing to
        6-11 ms with 0.1 / 0.001, at equal RMSE (0.254 m causal, 0.23 m smoothed). Over an hour
        with a 1-satellite host the stale linearisation shows: thesis_1sat seed 2,
        isam2:irwgh causal 0.6851 m with 1.0 against 0.6815 m with 0.1 (the EKF: 0.6830 m),
        at 14.2 instead of 5.9 ms per update (scenario key ``graph.relinearize_threshold``).
    integration_cov : float
        Preintegration's integration covariance [m^2/s]: 1e-6 regularises long IMU chains
        (below 1e-7 Cholesky reported indeterminant systems on GNSS-only chains, measured).
    kernel, kernel_width : str or None, float
        Robust kernel of the UWB range factors (:data:`.model.KERNELS`); width in sigmas,
        0 = the kernel's default.
    use_doppler : bool
    max_jump_m : float
        An update that moves the newest position more than this from its IMU prediction is
        treated as diverging.
    covariance : bool
        Read each keyframe's position covariances (one joint marginal over the newest poses).
    clock_model : str
        ``"drift"`` (default): the exact two-state clock with a drift carried by the back key
        (module docstring), Doppler at its own sigma. Measured against ``"second-difference"``
        on 600 s runs (seeds 1-3), GNSS only, host with 8 satellites: causal 3D RMSE
        0.436 / 1.348 / 0.922 m against 0.682 / 1.461 / 1.273 m, equal to the TC EKF's
        0.435 / 1.362 / 0.919 m; no Cholesky failure with the exact sigmas.
        ``"second-difference"``: b_k - 2 b_{k-1} + b_{k-2} factors (sigma
        :func:`.model.clock_second_difference_sd_s`, floored by ``clock_sd_floor_s``) and
        Doppler on (c(k-1), c(k)) with :func:`.model.doppler_sigma_mps`. That model loses
        information twice: the Doppler's mean-drift error is common to all satellites but is
        counted as independent per satellite, and the floor (3 m) lets the drift wander.
    clock_sd_floor_s : float
        ``"second-difference"`` only: floor of the clock second-difference sigma [s]. That
        model's own sigma (6.8e-10 s, 0.2 m, for the default TCXO) next to the pseudoranges'
        c / sigma = 1e8 s^-1 Jacobians spans more than 1e16 in information and Cholesky
        reports an indeterminant system (measured at the third keyframe); 1e-8 s (3 m)
        removes the failures. 0 with factorization "QR" keeps that model exact.
    wingman_error_tau_s : float
        Correlation time [s] of the wingmen's solution errors in the host-centric graph (see
        ``_Builder._wingman_point``); 0 = the thesis' independent priors.
    imu_bias_model : str
        ``"random-walk"`` (default): ``CombinedImuFactor``, biases as random walks
        (:func:`.model.imu_params`). ``"gauss-markov"``: ``ImuFactor`` and a linear
        transition factor per keyframe with the accelerometer bias' exact first-order
        Gauss-Markov model, as in the EKF (:func:`.model.bias_transition`). Measured on
        thesis_1sat, 600 s, seeds 1-3 (isam2:irwgh causal): 0.368 / 0.771 / 0.551 m against
        0.367 / 0.770 / 0.550 m with random walks.
    """

    keyframe_hz: float = 1.0
    solver: str = "isam2"
    batch_optimizer: str = "lm"
    fixed_lag_s: float = 10.0
    window_s: float = 30.0
    factorization: str = "CHOLESKY"
    relinearize_skip: int = 10
    relinearize_threshold: float = 1.0
    wildfire: float = 1e-2
    integration_cov: float = 1e-6
    kernel: str | None = None
    kernel_width: float = 0.0
    use_doppler: bool = True
    max_jump_m: float = 500.0
    covariance: bool = True
    clock_sd_floor_s: float = 1e-8
    wingman_error_tau_s: float = 60.0
    clock_model: str = "drift"
    imu_bias_model: str = "random-walk"

    def __post_init__(self):
        for name, allowed in (("solver", SOLVERS), ("batch_optimizer", BATCH_OPTIMIZERS),
                              ("factorization", ("CHOLESKY", "QR")),
                              ("clock_model", ("drift", "second-difference")),
                              ("imu_bias_model", IMU_BIAS_MODELS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"GraphConfig.{name} must be one of {list(allowed)}, got"
                                 f" {getattr(self, name)!r}")
        if self.kernel is not None and self.kernel not in model.KERNELS:
            raise ValueError(f"GraphConfig.kernel must be None or one of"
                             f" {list(model.KERNELS)}, got {self.kernel!r}")
        for name in ("keyframe_hz", "fixed_lag_s", "window_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GraphConfig.{name} must be > 0, got {getattr(self, name)!r}")


RANGE_VAR_FLOOR_M2 = 1e-6
"""Floor of a range factor's variance [m^2] (sigma 1 mm): keeps noise-free ranges finite."""


SOLVERS = ("isam2", "fixedlag", "sliding", "batch")
IMU_BIAS_MODELS = ("random-walk", "gauss-markov")
BATCH_OPTIMIZERS = ("lm", "gnc")


class GraphFailure(RuntimeError):
    """The graph could not be solved even after the documented recovery steps."""


@dataclass
class GraphRun:
    """Outputs of :func:`run_graph`."""

    causal: list[Solution]
    smoothed: list[Solution] | None
    info: dict = field(default_factory=dict)


def _key_from_message(msg: str) -> str:
    m = re.search(r"near variable\s+(\d+)", msg)
    if not m:
        return "?"
    try:
        return K.describe_key(int(m.group(1)))
    except Exception:  # noqa: BLE001 - a key we cannot decode is still reported raw
        return m.group(1)


class _Builder:
    """Incremental construction and solution of the graph (one object per run)."""

    def __init__(self, ds: Dataset, cfg: GraphConfig, mode: str, uavs: list[int],
                 wingmen: list[Solution] | None, ranges, extra_var):
        self.ds, self.cfg, self.mode, self.uavs = ds, cfg, mode, uavs
        self.s = ds.scenario
        self.frame = model.TangentFrame(np.asarray(ds.origin_lla, dtype=float))
        self.ecef_T_nav = self.frame.ecef_T_nav
        self.omega_t = self.frame.omega_t
        self.wingmen = wingmen
        self.ranges = ranges
        self.extra_var = extra_var
        imu_rate = 1.0 / ds.dt_imu
        step = imu_rate / cfg.keyframe_hz
        if abs(step - round(step)) > 1e-9:
            raise ValueError(f"IMU rate {imu_rate:g} Hz is not a multiple of keyframe_hz")
        self.kf_idx = np.arange(0, ds.t_imu_s.size, int(round(step)))
        self.kf_dt = float(round(step)) * ds.dt_imu
        gnss_at = {int(i): e for e, i in enumerate(ds.gnss_imu_index)}
        self.kf_gnss = [gnss_at.get(int(i)) for i in self.kf_idx]
        n_gnss = cfg.keyframe_hz / self.s.gnss.rate_hz
        if (n_gnss < 1.0 - 1e-9 or abs(n_gnss - round(n_gnss)) > 1e-9
                or any(g is None for g in self.kf_gnss[:: int(round(n_gnss))])):
            raise ValueError(f"keyframe_hz ({cfg.keyframe_hz:g} Hz) must be a multiple of the"
                             f" GNSS rate ({self.s.gnss.rate_hz:g} Hz)")
        n_uwb = self.s.uwb.rate_hz / cfg.keyframe_hz
        if ranges is not None and (n_uwb < 1.0 - 1e-9 or abs(n_uwb - round(n_uwb)) > 1e-9):
            raise ValueError(f"keyframe_hz ({cfg.keyframe_hz:g} Hz) must divide the UWB rate"
                             f" ({self.s.uwb.rate_hz:g} Hz): every keyframe needs a UWB epoch")
        # UWB epochs assigned to keyframes: (t_{k-1}, t_k].
        self.uwb_idx = ds.uwb_imu_index
        self.kf_uwb = np.searchsorted(self.kf_idx, self.uwb_idx, side="left")
        # Wingmen's shared positions in the tangent frame, once.
        self.wing_t = (None if wingmen is None
                       else [self.frame.to_t(w.ecef) for w in wingmen])
        self.sigma_pr = self.s.gnss.pr_sigma_m
        self.sigma_dop = model.doppler_sigma_mps(self.s, self.kf_dt)
        self.sigma_uwb = self.s.uwb.sigma_m
        self.pr_noise = gtsam.noiseModel.Isotropic.Sigma(1, max(self.sigma_pr, 1e-3))
        self.clk2_sd = max(model.clock_second_difference_sd_s(self.s, self.kf_dt),
                           cfg.clock_sd_floor_s)
        self.drift_clock = cfg.clock_model == "drift"
        if self.drift_clock:
            self.sigma_dop = self.s.gnss.prr_sigma_mps
            self.clk_M = model.clock_state_matrix(self.kf_dt)
            F = np.array([[1.0, self.kf_dt], [0.0, 1.0]])
            self.clk_FM = F @ self.clk_M
            self.clk_Q = model.clock_process_noise(self.s, self.kf_dt)
        self.dop_noise = gtsam.noiseModel.Isotropic.Sigma(1, max(self.sigma_dop, 1e-4))
        self.gm_bias = cfg.imu_bias_model == "gauss-markov"
        self.bias_phi, self.bias_sd = model.bias_transition(self.s, self.kf_dt)
        self.lever = np.zeros(3)
        self.zero3 = np.zeros(3)
        self.factors_by_kf: list[list] = []
        self.values = gtsam.Values()  # initial guesses of the values a rebuild may need
        self.failures: list[dict] = []
        self.est = {}  # uav -> (pose, vel, bias, clk)
        self.newest_pose = {}  # uav -> pose of the newest keyframe, after its update
        self.solver = None
        self.factorization = cfg.factorization  # QR after a failure
        self.n_factors = 0
        self.n_uwb_samples = 0
        # Gaussian ranges merge (module docstring); GNC weighs each sample, so it keeps them.
        self.merge_ranges = cfg.kernel is None and not (cfg.solver == "batch"
                                                        and cfg.batch_optimizer == "gnc")
        self.t_update = []
        self.t_cov = []
        self.timestamps = {}
        self._noise_cache = {}
        self.last_point = {}  # wingman uav -> (keyframe, shared position, L^-1) of its last point
        # Sliding window: marginal priors taken at anchor keyframes, waiting to be used.
        self.anchor = None  # (keyframe a, prior factors) the current iSAM2 starts from
        self.pending = {}  # anchor keyframe -> prior factors
        self.n_reanchors = 0
        self.period_kf = max(1, int(round(cfg.window_s / self.kf_dt)))
        self.lag_kf = max(1, int(round(cfg.fixed_lag_s / self.kf_dt)))
        # Longest gap (keyframes) a wingman's error chain bridges: its last point must still be
        # a variable of the fixed-lag smoother / the sliding window's boundary.
        # Full-history solvers keep every point, so their chains bridge any gap.
        self.max_gap_kf = (max(1, self.lag_kf - 1) if cfg.solver in ("fixedlag", "sliding")
                           else np.iinfo(np.int64).max)
        self.chain_start_prior = {}  # chained point key -> the prior it would start a chain with
        self.n_wingman_invalid = 0  # shared wingman solutions with NaN or non-PD covariance

    # -- solver --------------------------------------------------------------------------------
    def _params(self, factorization=None):
        p = gtsam.ISAM2Params()
        p.relinearizeSkip = self.cfg.relinearize_skip
        if self.cfg.relinearize_threshold > 0:
            p.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        else:
            p.setRelinearizeThreshold(_threshold_map())
        p.setFactorization(factorization or self.cfg.factorization)
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(self.cfg.wildfire))
        return p

    def _new_solver(self, factorization=None):
        """A new iSAM2 / fixed-lag smoother; ``factorization`` defaults to the one in use
        (``cfg.factorization`` until a failure switched to QR)."""
        factorization = factorization or self.factorization
        if self.cfg.solver == "fixedlag":
            return gtsam.IncrementalFixedLagSmoother(self.cfg.fixed_lag_s,
                                                     self._params(factorization))
        return gtsam.ISAM2(self._params(factorization))

    def _update(self, graph, values, stamps):
        if self.cfg.solver == "fixedlag":
            self.solver.update(graph, values, stamps)
        else:
            self.solver.update(graph, values)

    def _forget_before(self, k: int) -> None:
        """Fixed-lag: drop the Python copies of factors and values older than twice the lag
        (a rebuild only needs the window), so memory stays bounded over long runs."""
        n_keep = int(np.ceil(2.0 * self.cfg.fixed_lag_s / self.kf_dt)) + 2
        old = k - n_keep
        if old < 0 or self.factors_by_kf[old] is None:
            return
        self.factors_by_kf[old] = None
        for u in self.uavs:
            for key in (K.pose_key(u, old), K.vel_key(u, old), K.bias_key(u, old),
                        K.clock_key(u, old), K.clock_back_key(u, old),
                        K.point_key(u, old)):
                if self.values.exists(key):
                    self.values.erase(key)
                self.timestamps.pop(key, None)
        for w in range(1, self.ds.n_uavs):
            key = K.point_key(w, old)
            if self.values.exists(key):
                self.values.erase(key)
            self.timestamps.pop(key, None)
            self.chain_start_prior.pop(key, None)

    def _estimate(self, getter: str, key):
        return getattr(self.solver, getter)(key)

    # -- sliding window ------------------------------------------------------------------
    def _boundary_keys(self, a: int) -> list[int]:
        """The variables that factors after keyframe ``a`` share with those up to ``a``: every
        UAV's pose, velocity, IMU bias and clock keys at ``a`` (with the second-difference
        clock model the clock bias at ``a - 1`` too) and each wingman's newest point if its
        error chain may continue after ``a`` (:meth:`_wingman_point`)."""
        keys = []
        for u in self.uavs:
            keys += [K.pose_key(u, a), K.vel_key(u, a), K.bias_key(u, a), K.clock_key(u, a)]
            if self.drift_clock:
                keys.append(K.clock_back_key(u, a))
            elif a >= 1:
                keys.append(K.clock_key(u, a - 1))
        keys += [K.point_key(w, a_w) for w, (a_w, *_) in self.last_point.items()
                 if a - self.max_gap_kf <= a_w <= a]
        return keys

    def _slide(self, k: int) -> bool:
        """Sliding-window iSAM2 (``solver = "sliding"``), called after the update at ``k``.

        Every ``window_s`` the joint marginal of the boundary variables at the newest keyframe
        ``a = k`` is taken from the Bayes tree (``ISAM2.joint``): right after the update at
        ``a`` it holds exactly the information of the factors up to ``a``, linearised at the
        current linearisation point. ``fixed_lag_s`` later (at ``k = a + lag``) a fresh iSAM2
        is started from that marginal (``LinearContainerFactor`` s, linearisation points
        fixed) and the factors after ``a``, so the history stays between ``fixed_lag_s`` and
        ``fixed_lag_s + window_s`` and no factor is counted twice. Causal estimates are those
        read after each update, as for ``isam2``; the next keyframe's prediction starts from
        the re-anchored solver (returns True when it re-anchored). The fresh solver
        relinearises the window at the current estimate while the marginal keeps the point it
        was taken at, so the newest estimate can move at a re-anchoring (measured: 2-23 cm for
        the host, up to 0.6 m for a wingman early in a run, < 0.4 mm in a well-initialised
        run). A marginal gtsam cannot compute is skipped (the window grows until the next
        anchor).
        """
        if k > 0 and k % self.period_kf == 0:
            keys = self._boundary_keys(k)
            try:
                joint = self.solver.joint(keys)
            except RuntimeError as exc:
                self.failures.append({"t_s": float(self.ds.t_imu_s[self.kf_idx[k]]),
                                      "kind": "anchor marginal",
                                      "key": _key_from_message(str(exc)),
                                      "message": " ".join(str(exc).split())[:300],
                                      "recovery": "anchor skipped"})
            else:
                theta = _subset_values(self.solver.getLinearizationPoint(), keys)
                self.pending[k] = [gtsam.LinearContainerFactor(joint.at(i), theta)
                                   for i in range(joint.size()) if joint.at(i) is not None]
        a = k - self.lag_kf
        if a in self.pending:
            return self._reanchor(k, a, self.pending.pop(a))
        return False

    def _reanchor(self, k: int, a: int, prior: list) -> bool:
        """Replace the solver by a fresh iSAM2 on the marginal ``prior`` of keyframe ``a`` and
        the factors after it (see :meth:`_slide`); if gtsam fails on it, with the current
        factorization and then with QR, the old solver is kept (recorded in ``failures``)."""
        graph = gtsam.NonlinearFactorGraph()
        for f in prior:
            graph.add(f)
        for kk in range(a + 1, k + 1):
            for f, _ in self.factors_by_kf[kk]:
                graph.add(f)
        vals = _subset_values(self.solver.calculateEstimate(), graph.keyVector())
        for factorization in dict.fromkeys((self.factorization, "QR")):
            solver = self._new_solver(factorization)
            try:
                solver.update(graph, vals)
            except RuntimeError as exc:
                self.failures.append({"t_s": float(self.ds.t_imu_s[self.kf_idx[k]]),
                                      "kind": "re-anchoring", "key": _key_from_message(str(exc)),
                                      "message": " ".join(str(exc).split())[:300],
                                      "recovery": f"{factorization} failed"})
                continue
            self.factorization = factorization
            break
        else:
            self.failures[-1]["recovery"] = "anchor skipped, old solver kept"
            return False
        self.solver = solver
        self.anchor = (a, prior)
        self.n_reanchors += 1
        # The Python copies before the anchor are no longer needed, even by a rebuild.
        for kk in range(a + 1):
            self.factors_by_kf[kk] = None
        drop = [key for key in self.values.keys()
                if gtsam.LabeledSymbol(key).index() < a - 1 - self.max_gap_kf]
        for key in drop:
            self.values.erase(key)
        return True

    def _position_covariances(self, k: int, out_cov) -> None:
        """Tangent-frame position covariance of every UAV's newest pose into ``out_cov[:, k]``
        (NaN where gtsam cannot compute it).

        One ``jointMarginalCovariance`` over all the UAVs' newest poses costs about a quarter
        of one ``marginalCovariance`` per UAV in the 10-UAV swarm (14.7 vs 55.8 ms per keyframe,
        120 s of thesis_8sats, identical values); the diagonal blocks are the marginals.
        """
        keys = [K.pose_key(u, k) for u in self.uavs]
        isam = self.solver.getISAM2() if self.cfg.solver == "fixedlag" else self.solver
        blocks: list = [None] * len(keys)
        try:
            if len(keys) == 1:
                blocks[0] = isam.marginalCovariance(keys[0])
            else:
                jm = isam.jointMarginalCovariance(keys)
                blocks = [jm.at(key, key) for key in keys]
        except RuntimeError:
            for j, key in enumerate(keys):
                try:
                    blocks[j] = isam.marginalCovariance(key)
                except RuntimeError:
                    pass
        for j, (u, P) in enumerate(zip(self.uavs, blocks, strict=True)):
            if P is not None:
                R = self.est[u][0].rotation().matrix()
                out_cov[j, k] = R @ P[3:, 3:] @ R.T

    def _rebuild(self, k: int, drop_measurements: bool):
        """A fresh QR solver fed with the whole history (fixed-lag: the lag window)."""
        self.solver = self._new_solver("QR")
        self.factorization = "QR"
        graph = gtsam.NonlinearFactorGraph()
        t_min = self.ds.t_imu_s[self.kf_idx[k]] - (self.cfg.fixed_lag_s if self.cfg.solver
                                                 == "fixedlag" else np.inf)
        stamps = {}
        first = 0
        if self.anchor is not None:  # sliding: the anchor's prior and the factors after it
            first = self.anchor[0] + 1
            for f in self.anchor[1]:
                graph.add(f)
        window = [kk for kk, fl in enumerate(self.factors_by_kf)
                  if fl is not None and kk >= first
                  and self.ds.t_imu_s[self.kf_idx[kk]] >= t_min - self.kf_dt]
        for kk in window:
            for f, kind in self.factors_by_kf[kk]:
                if drop_measurements and kk == k and kind in ("gnss", "uwb"):
                    continue
                if (kind == "wingman chain" and self.cfg.solver == "fixedlag"
                        and gtsam.LabeledSymbol(f.keys()[0]).index() < window[0]):
                    # the fixed-lag window starts after this chain's previous point: the
                    # chain starts here again, with the prior its point would have had
                    f = self.chain_start_prior[f.keys()[1]]
                graph.add(f)
        keys = graph.keyVector()
        vals = _subset_values(self.values, keys)
        if self.cfg.solver == "fixedlag":
            stamps = {key: self.timestamps[key] for key in keys if key in self.timestamps}
        self._update(graph, vals, stamps)
        if self.cfg.solver != "fixedlag":
            # The rebuild is linearised at the initial guesses: relinearise at its solution.
            for _ in range(2):
                self.solver.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None,
                                   None, None, True)

    # -- construction ----------------------------------------------------------------------
    def run(self) -> GraphRun:
        ds = self.ds
        U = len(self.uavs)
        nk = self.kf_idx.size
        out_pos = np.full((U, nk, 3), np.nan)
        out_vel = np.full((U, nk, 3), np.nan)
        out_cov = np.full((U, nk, 3, 3), np.nan)
        self.solver = self._new_solver()
        t_start = time.perf_counter()
        for k in range(nk):
            graph, vals, kinds, pred = self._build_keyframe(k)
            stamps = {}
            if self.cfg.solver == "fixedlag":
                tk = float(ds.t_imu_s[self.kf_idx[k]])
                for key in vals.keys():
                    stamps[key] = tk
                    self.timestamps[key] = tk
            self.factors_by_kf.append(list(zip([graph.at(i) for i in range(graph.size())],
                                               kinds, strict=True)))
            if self.cfg.solver == "fixedlag":
                self._forget_before(k)
            t0 = time.perf_counter()
            self._solve_keyframe(k, graph, vals, stamps, pred)
            self.t_update.append(time.perf_counter() - t0)
            self._read_estimates(k)
            for j, u in enumerate(self.uavs):
                out_pos[j, k] = self.est[u][0].translation()
                out_vel[j, k] = self.est[u][1]
            if self.cfg.covariance:
                t0 = time.perf_counter()
                self._position_covariances(k, out_cov)
                self.t_cov.append(time.perf_counter() - t0)
            if self.cfg.solver == "sliding":
                t0 = time.perf_counter()
                if self._slide(k):  # the next prediction starts from the re-anchored solver
                    self._read_poses(k)
                    self._read_estimates(k)
                self.t_update[-1] += time.perf_counter() - t0
        runtime = time.perf_counter() - t_start
        t_kf = ds.t_imu_s[self.kf_idx]
        causal = [self._solution(u, t_kf, out_pos[j], out_vel[j], out_cov[j], "causal")
                  for j, u in enumerate(self.uavs)]
        info = {
            "keyframes": int(nk),
            "factors": int(self.n_factors),
            "uwb_samples": int(self.n_uwb_samples),
            "wingman_solutions_invalid": int(self.n_wingman_invalid),
            "runtime_s": runtime,
            "update_ms_mean": 1e3 * float(np.mean(self.t_update)),
            "update_ms_p95": 1e3 * float(np.percentile(self.t_update, 95)),
            "covariance_ms_mean": 1e3 * float(np.mean(self.t_cov)) if self.t_cov else 0.0,
            "failures": self.failures,
        }
        smoothed = None
        if self.cfg.solver == "sliding":
            info["reanchors"] = self.n_reanchors
        if self.cfg.solver in ("isam2", "batch"):
            smoothed = self._smoothed(t_kf)
        for s in causal + (smoothed or []):
            s.info.update(info)
        return GraphRun(causal=causal, smoothed=smoothed, info=info)

    def _read_estimates(self, k: int) -> None:
        """``self.est[u]`` = (pose, velocity, bias, clock) of keyframe ``k`` for every UAV, the
        poses from ``self.newest_pose`` (read by the divergence check)."""
        for u in self.uavs:
            vel = self._estimate("calculateEstimateVector", K.vel_key(u, k))
            bias = self._estimate("calculateEstimateConstantBias", K.bias_key(u, k))
            clk = self._estimate("calculateEstimateDouble", K.clock_key(u, k))
            if self.drift_clock:
                clk = (clk, self._estimate("calculateEstimateDouble", K.clock_back_key(u, k)))
            self.est[u] = (self.newest_pose[u], vel, bias, clk)

    def _solution(self, u, t, pos_t, vel_t, cov_t, mode):
        R_et = self.frame.R_et
        ecef = self.frame.to_e(pos_t)
        cov_e = R_et @ cov_t @ R_et.T
        lla = geodesy.ecef_to_lla(ecef)
        R_nt = np.swapaxes(self.frame.R_tn(lla), -1, -2)
        vel_n = np.einsum("nij,nj->ni", R_nt, vel_t)
        return Solution(t=t.copy(), ecef=ecef, cov_ecef=cov_e, vel_enu=vel_n, uav=u, mode=mode,
                        info={})

    def _smoothed(self, t_kf):
        nk = t_kf.size
        if self.cfg.solver == "isam2":
            est = self.solver.calculateEstimate()
        else:
            est = self._batch()
        sols = []
        for u in self.uavs:
            pos = np.array([est.atPose3(K.pose_key(u, k)).translation() for k in range(nk)])
            vel = np.array([est.atVector(K.vel_key(u, k)) for k in range(nk)])
            cov = np.full((nk, 3, 3), np.nan)  # smoothed marginals are not computed (cost)
            sols.append(self._solution(u, t_kf, pos, vel, cov, "smoothed"))
        return sols

    def _batch(self):
        graph = gtsam.NonlinearFactorGraph()
        inliers = []
        for fl in self.factors_by_kf:
            for f, kind in fl:
                if kind != "uwb":
                    inliers.append(graph.size())
                graph.add(f)
        init = self.solver.calculateEstimate()
        t0 = time.perf_counter()
        if self.cfg.batch_optimizer == "gnc":
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(20)
            gp = gtsam.GncLMParams(lm)
            gp.setKnownInliers(inliers)
            # The clock factors are LinearContainerFactors (no noise model); they are known
            # inliers anyway, so GNC may carry them unweighted.
            gp.setAllowNonNoiseModelFactors(True)
            gp.setMaxIterations(20)
            opt = gtsam.GncLMOptimizer(graph, init, gp)
            result = opt.optimize()
        else:
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(30)
            lm.setLinearSolverType("MULTIFRONTAL_CHOLESKY")
            result = gtsam.LevenbergMarquardtOptimizer(graph, init, lm).optimize()
        self.batch_runtime_s = time.perf_counter() - t0
        return result

    def _solve_keyframe(self, k, graph, vals, stamps, pred):
        tk = float(self.ds.t_imu_s[self.kf_idx[k]])
        try:
            self._update(graph, vals, stamps)
            jump = self._jump(k, pred)
            if jump > self.cfg.max_jump_m:
                raise _Diverged(f"position moved {jump:.1f} m from its IMU prediction")
            return
        except (RuntimeError, _Diverged) as exc:
            kind = "diverged" if isinstance(exc, _Diverged) else "indeterminant"
            self.failures.append({"t_s": tk, "kind": kind, "key": _key_from_message(str(exc)),
                                  "message": " ".join(str(exc).split())[:300],
                                  "recovery": "rebuild with QR"})
        for drop in (False, True):
            try:
                self._rebuild(k, drop_measurements=drop)
                if self._jump(k, pred) <= self.cfg.max_jump_m or drop:
                    if drop:
                        self.failures[-1]["recovery"] = "rebuild with QR without this" \
                                                        " keyframe's GNSS/UWB factors"
                        # ... for good: later rebuilds and re-anchorings leave them out too.
                        self.factors_by_kf[k] = [(f, kind) for f, kind in self.factors_by_kf[k]
                                                 if kind not in ("gnss", "uwb")]
                    return
            except RuntimeError as exc:
                self.failures.append({"t_s": tk, "kind": "rebuild failed",
                                      "key": _key_from_message(str(exc)),
                                      "message": " ".join(str(exc).split())[:300]})
        raise GraphFailure(f"graph unsolvable at t = {tk:.1f} s after recovery: "
                           f"{self.failures[-1]['message']}")

    def _read_poses(self, k: int) -> None:
        """``self.newest_pose[u]``: every UAV's pose estimate of keyframe ``k``."""
        for u in self.uavs:
            self.newest_pose[u] = self._estimate("calculateEstimatePose3", K.pose_key(u, k))

    def _jump(self, k, pred) -> float:
        """Largest distance of a newest position from its IMU prediction [m], after reading
        the poses (:meth:`_read_poses`; the run uses them, read once per keyframe)."""
        self._read_poses(k)
        return max(float(np.linalg.norm(self.newest_pose[u].translation() - pred[u].position()))
                   for u in self.uavs)

    def _build_keyframe(self, k):
        ds, cfg, s = self.ds, self.cfg, self.s
        graph = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        kinds = []

        def add(f, kind):
            graph.add(f)
            kinds.append(kind)

        ik = int(self.kf_idx[k])
        pred = {}
        host_track = {}  # uav -> {imu index: predicted tangent position}
        clock = []  # makers of this keyframe's clock factors, given a Values with their keys
        linear = []  # and of its bias transition factors (imu_bias_model "gauss-markov")
        uwb_here = np.flatnonzero(self.kf_uwb == k)
        uwb_idx = set(int(self.uwb_idx[j]) for j in uwb_here)
        for u in self.uavs:
            xk, vk, bk, ck = (K.pose_key(u, k), K.vel_key(u, k), K.bias_key(u, k),
                              K.clock_key(u, k))
            if k == 0:
                st = self.frame.init_state(ds, u)
                pred[u] = st
                add(gtsam.PriorFactorPose3(xk, st.pose(), self._pose_prior_noise(st)), "prior")
                add(gtsam.PriorFactorVector(vk, st.velocity(), gtsam.noiseModel.Isotropic.Sigma(
                    3, max(s.init.vel_sd_mps, 1e-4))), "prior")
                add(gtsam.PriorFactorConstantBias(bk, gtsam.imuBias.ConstantBias(),
                                                  gtsam.noiseModel.Diagonal.Sigmas(
                                                      model.bias_prior_sigmas(s))), "prior")
                if not self.drift_clock:  # the drift model's prior on [b0, d0] holds b0
                    add(gtsam.PriorFactorDouble(ck, float(ds.init_clock_bias_s[u]),
                                                gtsam.noiseModel.Isotropic.Sigma(
                                                    1, max(s.gnss.clock_bias_init_sd_s, 1e-12))),
                        "prior")
                vals.insert(xk, st.pose())
                vals.insert(vk, st.velocity())
                vals.insert(bk, gtsam.imuBias.ConstantBias())
                vals.insert(ck, float(ds.init_clock_bias_s[u]))
                if self.drift_clock:
                    g = s.gnss
                    b0, d0 = float(ds.init_clock_bias_s[u]), float(ds.init_clock_drift_s_per_s[u])
                    add(model.clock_gaussian_factor(
                        [ck, K.clock_back_key(u, k)], list(self.clk_M.T), [b0, d0],
                        np.diag([max(g.clock_bias_init_sd_s, 1e-12) ** 2,
                                 max(g.clock_drift_init_sd, 1e-13) ** 2]),
                        at=[b0, b0 - self.kf_dt * d0]), "prior")
                    vals.insert(K.clock_back_key(u, k), b0 - self.kf_dt * d0)
                host_track[u] = {ik: st.position()}
            else:
                pose, vel, bias, clk = self.est[u]
                st0 = gtsam.NavState(pose, vel)
                params = model.imu_params(s, self.frame.n_gravity(pose.translation()),
                                          self.omega_t, cfg.integration_cov,
                                          combined=not self.gm_bias)
                pim = (gtsam.PreintegratedImuMeasurements if self.gm_bias
                       else gtsam.PreintegratedCombinedMeasurements)(params, bias)
                i0 = int(self.kf_idx[k - 1])
                g, a = ds.imu_gyro_radps[u], ds.imu_accel_mps2[u]
                dt = ds.dt_imu
                track = {}
                for i in range(i0, ik):
                    pim.integrateMeasurement(a[i], g[i], dt)
                    if (i + 1) in uwb_idx and (i + 1) != ik:
                        track[i + 1] = pim.predict(st0, bias).position()
                nxt = pim.predict(st0, bias)
                track[ik] = nxt.position()
                host_track[u] = track
                pred[u] = nxt
                if self.gm_bias:
                    add(gtsam.ImuFactor(K.pose_key(u, k - 1), K.vel_key(u, k - 1), xk, vk,
                                        K.bias_key(u, k - 1), pim), "imu")
                    bk1 = K.bias_key(u, k - 1)
                    linear.append(lambda lin, b1=bk1, b2=bk: (
                        model.bias_transition_factor(b1, b2, self.bias_phi, self.bias_sd, lin)))
                    bv = self.bias_phi * bias.vector()
                    bias = gtsam.imuBias.ConstantBias(bv[:3], bv[3:])
                else:
                    add(gtsam.CombinedImuFactor(K.pose_key(u, k - 1), K.vel_key(u, k - 1), xk,
                                                vk, K.bias_key(u, k - 1), bk, pim), "imu")
                ck1 = K.clock_key(u, k - 1)
                if self.drift_clock:
                    c1, q1 = clk
                    clk_pred = c1 + (c1 - q1)  # b_k = b_{k-1} + T d_{k-1}
                    keys4 = [ck1, K.clock_back_key(u, k - 1), ck, K.clock_back_key(u, k)]
                    blocks = list(-self.clk_FM.T) + list(self.clk_M.T)
                    clock.append(lambda lin, keys4=keys4, blocks=blocks: (
                        model.clock_gaussian_factor(keys4, blocks, np.zeros(2), self.clk_Q,
                                                    at=lin)))
                    vals.insert(K.clock_back_key(u, k), float(c1))
                elif k == 1:
                    clock.append(_linear_clock([ck1, ck], [-1.0, 1.0],
                                               max(s.gnss.clock_drift_init_sd, 1e-12)
                                               * self.kf_dt))
                    clk_pred = clk
                else:
                    clock.append(_linear_clock([K.clock_key(u, k - 2), ck1, ck],
                                               [1.0, -2.0, 1.0], self.clk2_sd))
                    clk_pred = 2 * clk - self.est_prev_clk.get(u, clk)
                vals.insert(xk, nxt.pose())
                vals.insert(vk, nxt.velocity())
                vals.insert(bk, bias)
                vals.insert(ck, float(clk_pred))
            self._gnss_factors(u, k, pred[u], add)
        if k > 0 and not self.drift_clock:
            self.est_prev_clk = {u: self.est[u][3] for u in self.uavs}
        else:
            self.est_prev_clk = {}
        self._uwb_factors(k, uwb_here, host_track, pred, add, vals)
        self.values.insert(vals)
        for make in clock:  # linearised at the values they hold (no Python floats inserted)
            add(make(self.values), "clock")
        for make in linear:
            add(make(self.values), "bias")
        self.n_factors += graph.size()
        return graph, vals, kinds, pred

    def _range_noise(self, var: float):
        """Range noise model for a variance, cached (most ranges share sigma_UWB^2)."""
        key = round(var, 12)
        nm = self._noise_cache.get(key)
        if nm is None:
            nm = model.range_noise(np.sqrt(var), self.cfg.kernel,
                                   self.cfg.kernel_width)
            if len(self._noise_cache) < 4096:
                self._noise_cache[key] = nm
        return nm

    def _wingman_point(self, w_uav, k, p_w_t, cov_e, add, vals):
        """The wingman's position variable l(w, k) with its factors (host-centric graph).

        ``wingman_error_tau_s = 0`` (the thesis' sec. 4.3): an independent prior N(p_w, P_w)
        at every keyframe. ``> 0`` (default): the wingman's solution error e_k = l_k - p_w,k
        follows the EKF's consider-state model: with P_k = L_k L_k^T (L_k the Cholesky factor
        of the shared ECEF covariance, rotated to the tangent frame), the normalised error
        L_k^-1 e_k is first-order Gauss-Markov with phi = exp(-dt / tau)
        (:func:`.model.wingman_error_factor`), starting from a prior N(p_w, P_w) at the start
        of each chain. Keyframes without a usable range of that wingman (NLOS dropped) add no
        point: the next point links to the last one with phi^n over the n keyframes between
        (the same Gauss-Markov model, intermediate points marginalised), for gaps up to
        ``max_gap_kf`` keyframes (fixed-lag and sliding: fixed_lag_s less one keyframe, at
        least one, so the last point is still a variable; isam2 and batch: any gap); a longer
        gap restarts the chain. (A restart at every gap would take the wingman's
        still-correlated error for fresh information after every NLOS event.) The marginal of
        e_k is then exactly the wingman's P_k at every keyframe, also while its filter
        converges; a chain e_k = phi e_{k-1} + w with var(w) = (1 - phi^2) P_k instead keeps a
        share phi^2 of the earlier, larger covariances, and the graph then believes the
        wingmen's start-up errors persist for tau (measured, thesis_1sat without NLOS, 600 s,
        seed 1: host 0.432 m with tau 60 s and 2.39 m with tau 300 s, against 0.32 m for the
        EKF at either). Repeated keyframes cannot count the same slowly varying wingman error
        as fresh information.
        """
        lk = K.point_key(w_uav, k)
        cov_e = np.asarray(cov_e, dtype=float) + np.eye(3) * 1e-8
        if not (np.all(np.isfinite(p_w_t)) and np.all(np.isfinite(cov_e))):
            self.n_wingman_invalid += 1
            return None
        try:
            # A square root of the tangent-frame covariance from the ECEF Cholesky factor, so
            # the chain is the EKF's (a Cholesky factor is not rotation-equivariant).
            L_t = self.frame.R_et.T @ np.linalg.cholesky(0.5 * (cov_e + cov_e.T))
        except np.linalg.LinAlgError:  # not positive definite
            self.n_wingman_invalid += 1
            return None
        L_inv = np.linalg.inv(L_t)

        def prior():
            return gtsam.PriorFactorPoint3(lk, p_w_t,
                                           gtsam.noiseModel.Gaussian.Covariance(L_t @ L_t.T))

        tau = self.cfg.wingman_error_tau_s
        prev = self.last_point.get(w_uav)
        gap = k - prev[0] if prev is not None else 0
        if tau > 0 and 1 <= gap <= self.max_gap_kf:
            phi = float(np.exp(-gap * self.kf_dt / tau))
            add(model.wingman_error_factor(K.point_key(w_uav, prev[0]), lk, prev[1], p_w_t,
                                           prev[2], L_inv, phi), "wingman chain")
            if self.cfg.solver == "fixedlag":  # in case a rebuild's window cuts the chain
                self.chain_start_prior[lk] = prior()
        else:
            add(prior(), "wingman")
        vals.insert(lk, p_w_t)
        self.last_point[w_uav] = (k, p_w_t, L_inv)
        return lk

    def _pose_prior_noise(self, st):
        s = self.s
        sd_t = np.array(s.init.att_sd_rad)  # ENU tilt sigmas, resolved in the tangent frame
        R_bt = st.attitude().matrix().T
        cov_rot = R_bt @ np.diag(np.maximum(sd_t, 1e-6) ** 2) @ R_bt.T
        cov = np.zeros((6, 6))
        cov[:3, :3] = cov_rot
        cov[3:, 3:] = np.eye(3) * max(s.init.pos_sd_m, 1e-3) ** 2
        return gtsam.noiseModel.Gaussian.Covariance(cov)

    def _gnss_factors(self, u, k, st, add):
        e = self.kf_gnss[k]
        if e is None:
            return
        ds = self.ds
        pr = ds.gnss_pr_m[u, e]
        vis = np.flatnonzero(np.isfinite(pr))
        if vis.size == 0:
            return
        r_rx = self.frame.to_e(st.position())
        v_rx = self.frame.R_et @ st.velocity()
        sat = ds.gnss_sat_ecef_m[e]
        satv = ds.gnss_sat_vel_ecef_mps[e]
        prr = ds.gnss_prr_mps[u, e]
        xk, ck = K.pose_key(u, k), K.clock_key(u, k)
        for si in vis:
            meas = float(pr[si] + model.sagnac_m(sat[si], r_rx))
            add(gtsam.PseudorangeFactorArm(xk, ck, meas, sat[si], self.lever, self.ecef_T_nav,
                                           0.0, self.pr_noise), "gnss")
            if self.cfg.use_doppler and (k > 0 or self.drift_clock) and np.isfinite(prr[si]):
                rate = float(prr[si] + model.sagnac_rate_mps(sat[si], satv[si], r_rx, v_rx))
                ckp = (K.clock_back_key(u, k) if self.drift_clock else K.clock_key(u, k - 1))
                add(gtsam.DopplerFactorArm(xk, K.vel_key(u, k), ckp, ck, rate,
                                           -1.0, sat[si], satv[si], r_rx, self.lever,
                                           self.ecef_T_nav, self.zero3, self.kf_dt, 0.0,
                                           self.dop_noise), "gnss")

    def _uwb_factors(self, k, uwb_here, track, pred, add, vals):
        if self.ranges is None or uwb_here.size == 0:
            return
        ds = self.ds
        ik = int(self.kf_idx[k])
        W = ds.n_wingmen
        for i in range(W):
            w_uav = i + 1
            r = self.ranges[i, uwb_here]
            ok = np.isfinite(r)
            if not ok.any():
                continue  # the error chain bridges the gap (_wingman_point)
            if self.mode == "host":
                sol = self.wingmen[i]
                wt = self.wing_t[i]
                m_k = int(np.searchsorted(self.uwb_idx, ik))
                if m_k >= self.uwb_idx.size or self.uwb_idx[m_k] != ik:
                    continue  # no shared wingman solution at this keyframe
                p_w_k = wt[m_k]
                other_key = self._wingman_point(w_uav, k, p_w_k, sol.cov_ecef[m_k], add, vals)
                if other_key is None:
                    continue  # no usable shared solution (counted in info)
                p_w_fold = self._wing_arc_end(wt, m_k, k)

                def wing_pos(m, wt=wt):
                    return wt[m]
            else:
                other_key = K.pose_key(w_uav, k)
                p_w_k = pred[w_uav].position()
                p_w_fold = p_w_k

                def wing_pos(m, w_uav=w_uav):
                    return track[w_uav][int(self.uwb_idx[m])]
            p_h_k = pred[0].position()
            d_fold = float(np.linalg.norm(p_h_k - p_w_fold))
            r_c, var = [], []
            for jj in np.flatnonzero(ok):
                m = int(uwb_here[jj])
                im = int(self.uwb_idx[m])
                if im == ik:
                    r_c.append(float(r[jj]))
                else:
                    d_j = float(np.linalg.norm(track[0].get(im, p_h_k) - wing_pos(m)))
                    r_c.append(float(r[jj]) + (d_fold - d_j))
                var.append(max(self.sigma_uwb**2 + (0.0 if self.extra_var is None
                                                    else float(self.extra_var[i, m])),
                               RANGE_VAR_FLOOR_M2))
            self.n_uwb_samples += len(r_c)
            if self.merge_ranges and len(r_c) > 1:
                # Gaussian ranges sharing one measurement function: their sum of squares is
                # that of the inverse-variance mean with variance 1 / sum(1 / var_j), plus a
                # constant -- one factor, the same solution, a tenth of the factors.
                w = 1.0 / np.asarray(var)
                r_c, var = [float(np.dot(w, r_c) / w.sum())], [float(1.0 / w.sum())]
            for r_j, var_j in zip(r_c, var, strict=True):
                noise = self._range_noise(var_j)
                if self.mode == "host":
                    add(gtsam.RangeFactor3D(K.pose_key(0, k), other_key, r_j, noise), "uwb")
                else:
                    add(gtsam.RangeFactorPose3(K.pose_key(0, k), other_key, r_j, noise), "uwb")


    def _wing_arc_end(self, wt, m_k: int, k: int):
        """Where the wingman's shared solution (tangent positions ``wt`` at the UWB epochs) was
        heading at keyframe ``k`` before its own update there: the quadratic (or lower)
        extrapolation to t_k of its last samples in [t_{k-1}, t_k).

        Between its GNSS updates a wingman's solution is its INS propagation, so the samples
        in (t_{k-1}, t_k) carry the error it had after its update at t_{k-1}, and the sample at
        t_k the error after the update at t_k. Moving a range measured at t_j to t_k by the
        change of the predicted distance along that arc leaves it with the error of the
        wingman's true motion only; moving it with the shared position at t_k would add the
        wingman's update jump e_k - e_{k-1} (~7 cm estimated, more than the averaged UWB noise
        of a keyframe) to every sample, common to all of them.
        """
        if k == 0:
            return wt[m_k]
        t0 = self.kf_idx[k - 1]
        arc = [m for m in (m_k - 1, m_k - 2, m_k - 3) if m >= 0 and self.uwb_idx[m] >= t0]
        if not arc:
            return wt[m_k]
        t = self.uwb_idx[arc].astype(float)
        tk = float(self.uwb_idx[m_k])
        out = np.zeros(3)
        for a, m in enumerate(arc):  # Lagrange extrapolation to t_k
            wgt = 1.0
            for b, _ in enumerate(arc):
                if b != a:
                    wgt *= (tk - t[b]) / (t[a] - t[b])
            out += wgt * wt[m]
        return out


class _Diverged(Exception):
    pass


def _linear_clock(keys, coeffs, sd):
    return lambda lin: model.linear_clock_factor(keys, coeffs, sd, lin)


def _threshold_map():
    """Per-type relinearisation thresholds (every key letter covered, DESIGN.md): poses 0.01 rad
    / 0.5 m, velocities 0.5 m/s, biases 1e-3, clocks 1e-7 s (30 m), wingman points 1 m."""
    tm = gtsam.ISAM2ThresholdMap()
    tm.insert(("x", np.array([0.01, 0.01, 0.01, 0.5, 0.5, 0.5])))
    tm.insert(("v", np.full(3, 0.5)))
    tm.insert(("b", np.full(6, 1e-3)))
    tm.insert(("c", np.array([1e-7])))
    tm.insert(("d", np.array([1e-7])))
    tm.insert(("l", np.full(3, 1.0)))
    return tm


def _subset_values(values: gtsam.Values, keys) -> gtsam.Values:
    """The values of ``keys`` (Values has no generic per-key copy in Python: filter a copy)."""
    full = gtsam.Values(values)
    keep = set(int(k) for k in keys)
    all_keys = full.keys()
    for key in all_keys:
        if int(key) not in keep:
            full.erase(key)
    return full


def run_graph(ds: Dataset, cfg: GraphConfig, mode: str, *, wingmen: list[Solution] | None = None,
              ranges=None, extra_var=None) -> GraphRun:
    """Build and solve the graph of ``mode`` (``"host"`` or ``"swarm"``) on ``ds``.

    Parameters
    ----------
    ds : Dataset
    cfg : GraphConfig
    mode : str
        ``"host"``: host only, wingmen as Point3 with priors from ``wingmen`` (thesis-
        equivalent); ``"swarm"``: all UAVs jointly, pose-to-pose ranges.
    wingmen : list of Solution
        Causal wingman solutions at ``ds.t_uwb_s`` (host mode).
    ranges : ndarray (W, M), optional
        Ranges to use (NaN = drop), e.g. cleaned by an NLOS method; None = no UWB.
    extra_var : ndarray (W, M), optional
        Variance added to each range's sigma_UWB^2 [m^2].

    Returns
    -------
    GraphRun
        ``causal``: one Solution per UAV in the graph (estimate of keyframe k read right after
        the update at k); ``smoothed``: the final iSAM2 estimate (isam2) or the batch optimum
        (batch), None for fixed-lag.
    """
    if mode not in ("host", "swarm"):
        raise ValueError(f"mode must be 'host' or 'swarm', got {mode!r}")
    if mode == "host" and ranges is not None and wingmen is None:
        raise ValueError("the host-centric graph needs the wingmen's solutions")
    uavs = [0] if mode == "host" else list(range(ds.n_uavs))
    b = _Builder(ds, cfg, mode, uavs, wingmen, ranges, extra_var)
    run = b.run()
    if cfg.solver == "batch":
        run.info["batch_runtime_s"] = getattr(b, "batch_runtime_s", float("nan"))
    return run
