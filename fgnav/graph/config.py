"""Settings of the graph estimators (:class:`GraphConfig`) and the outputs of a run
(:class:`GraphRun`). ``docs/graph.md`` explains the choices and the measured evidence."""

from __future__ import annotations

from dataclasses import dataclass, field

from fgnav.graph import model
from fgnav.solution import Solution

__all__ = ["GraphConfig", "GraphRun", "SOLVERS", "IMU_BIAS_MODELS", "BATCH_OPTIMIZERS",
           "RANGE_VAR_FLOOR_M2"]

SOLVERS = ("isam2", "fixedlag", "sliding", "batch")
IMU_BIAS_MODELS = ("random-walk", "gauss-markov")
BATCH_OPTIMIZERS = ("lm", "gnc")

RANGE_VAR_FLOOR_M2 = 1e-6
"""Floor of a range factor's variance [m^2] (sigma 1 mm): keeps noise-free ranges finite."""


@dataclass(frozen=True)
class GraphConfig:
    """Settings of the graph estimators.

    Attributes
    ----------
    keyframe_hz : float
        Keyframe rate [Hz]; a multiple of the GNSS rate and a divisor of the UWB rate.
    solver : str
        ``"isam2"`` (full history), ``"fixedlag"`` (``IncrementalFixedLagSmoother``),
        ``"sliding"`` (iSAM2 over a sliding window re-anchored on a marginal prior,
        :class:`fgnav.graph.backends.SlidingWindowBackend`) or ``"batch"`` (iSAM2 causal pass,
        then LM or GNC over everything).
    batch_optimizer : str
        ``"lm"`` or ``"gnc"`` (``GncLMOptimizer``; UWB factors Gaussian, the others known
        inliers).
    fixed_lag_s : float
        Lag of the fixed-lag smoother [s]; for ``"sliding"`` the history kept at a re-anchoring.
    window_s : float
        ``"sliding"``: period of the anchors [s] (the iSAM2 history then spans between
        ``fixed_lag_s`` and ``fixed_lag_s + window_s``).
    factorization : str
        ``"CHOLESKY"`` or ``"QR"``; failures are retried with QR anyway.
    relinearize_skip, relinearize_threshold, wildfire : iSAM2 settings.
        ``relinearize_threshold = 0`` selects a per-type threshold map
        (:func:`fgnav.graph.backends.threshold_map`).
    integration_cov : float
        Preintegration's integration covariance [m^2/s]; regularises long IMU chains.
    kernel, kernel_width : str or None, float
        Robust kernel of the UWB range factors (:data:`.model.KERNELS`); width in sigmas,
        0 = the kernel's default.
    use_doppler : bool
        Add a Doppler factor per tracked satellite.
    max_jump_m : float
        An update that moves the newest position more than this [m] from its IMU prediction is
        treated as diverging.
    covariance : bool
        Read each keyframe's position covariances (one joint marginal over the newest poses).
    clock_model : str
        ``"drift"``: the two-state clock [b_k, d_k] carried by the bias key and the back key
        (:func:`fgnav.graph.factors_gnss.clock_transition_factor`), Doppler at its own sigma.
        ``"second-difference"``: b_k - 2 b_{k-1} + b_{k-2} factors (sigma
        :func:`.model.clock_second_difference_sd_s`, floored by ``clock_sd_floor_s``) and
        Doppler on (c(k-1), c(k)) with :func:`.model.doppler_sigma_mps`.
    clock_sd_floor_s : float
        ``"second-difference"`` only: floor of the clock second-difference sigma [s];
        0 with ``factorization = "QR"`` keeps that model exact.
    wingman_error_tau_s : float
        Correlation time [s] of the wingmen's solution errors in the host-centric graph
        (:func:`fgnav.graph.factors_uwb.wingman_point`); 0 = independent priors.
    imu_bias_model : str
        ``"random-walk"``: ``CombinedImuFactor``, biases as random walks
        (:func:`.model.imu_params`). ``"gauss-markov"``: ``ImuFactor`` and a linear
        transition factor per keyframe with the accelerometer bias' exact first-order
        Gauss-Markov model (:func:`.model.bias_transition`).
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


@dataclass
class GraphRun:
    """Outputs of :func:`fgnav.graph.solver.run_graph`.

    Attributes
    ----------
    causal : list of Solution
        One per UAV in the graph: the estimate of keyframe k read right after the update at k.
    smoothed : list of Solution or None
        The final estimate over the whole run (``isam2``: iSAM2's, ``batch``: the LM/GNC
        optimum); None for the windowed back-ends.
    info : dict
        Counts, timings and ``failures`` (every recorded failure event).
    """

    causal: list[Solution]
    smoothed: list[Solution] | None
    info: dict = field(default_factory=dict)
