"""Settings of the graph estimators (:class:`GraphConfig`) and the outputs of a run
(:class:`GraphRun`). ``docs/graph.md`` explains the choices and the measured evidence."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from fgnav.config import GraphSection
from fgnav.graph import model
from fgnav.solution import Solution

__all__ = ["GraphConfig", "GraphRun", "SOLVERS", "BATCH_OPTIMIZERS",
           "RANGE_VAR_FLOOR_M2"]

SOLVERS = ("isam2", "fixedlag", "sliding", "batch")
BATCH_OPTIMIZERS = ("lm", "gnc")

RANGE_VAR_FLOOR_M2 = 1e-6
"""Floor of a range factor's variance [m^2] (sigma 1 mm): keeps noise-free ranges finite."""


@dataclass(frozen=True)
class GraphConfig(GraphSection):
    """Settings of one graph estimator: the ``[graph]`` section (:class:`GraphSection`, whose
    fields, defaults and limits it inherits) and what the pipeline chooses.

    Attributes (beyond :class:`GraphSection`)
    ----------------------------------------
    solver : str
        ``"isam2"`` (full history), ``"fixedlag"`` (``IncrementalFixedLagSmoother``),
        ``"sliding"`` (iSAM2 over a sliding window re-anchored on a marginal prior,
        :class:`fgnav.graph.backend_sliding.SlidingWindowBackend`) or ``"batch"`` (iSAM2 causal
        pass, then LM or GNC over everything).
    batch_optimizer : str
        ``"lm"`` or ``"gnc"`` (``GncLMOptimizer``; UWB factors Gaussian, the others known
        inliers).
    kernel : str or None
        Robust kernel of the UWB range factors (:data:`.model.KERNELS`); width
        ``kernel_width`` sigmas, 0 = the kernel's default.
    wildfire : float
        iSAM2 wildfire threshold.
    integration_cov : float
        Preintegration's integration covariance [m^2/s]; regularises long IMU chains.
    use_doppler : bool
        Add a Doppler factor per tracked satellite.
    max_jump_m : float
        An update that moves the newest position more than this [m] from its IMU prediction is
        treated as diverging.
    covariance : bool
        Read each keyframe's position covariances (one joint marginal over the newest poses).
    wingman_error_tau_s : float
        Correlation time [s] of the wingmen's solution errors in the host-centric graph
        (:func:`fgnav.graph.factors_uwb.wingman_point`); 0 = independent priors (the EKF's
        ``ekf.wingman_error_tau_s``).

    Notes
    -----
    ``relinearize_threshold = 0`` selects a per-type threshold map
    (:func:`fgnav.graph.backends.threshold_map`). ``clock_model = "drift"``: the two-state clock
    [b_k, d_k] carried by the bias key and the back key
    (:func:`fgnav.graph.factors_gnss.clock_transition_factor`), Doppler at its own sigma;
    ``"second-difference"``: b_k - 2 b_{k-1} + b_{k-2} factors (sigma
    :func:`.model.clock_second_difference_sd_s`, floored by ``clock_sd_floor_s``) and Doppler on
    (c(k-1), c(k)) with :func:`.model.doppler_sigma_mps`. ``imu_bias_model = "random-walk"``:
    ``CombinedImuFactor``; ``"gauss-markov"``: ``ImuFactor`` and a linear transition factor per
    keyframe with the accelerometer bias' exact first-order Gauss-Markov model
    (:func:`.model.bias_transition`). ``gnss_error_states``: per-satellite pseudorange
    corrections shared by the graph's UAVs, Gauss-Markov chains (:mod:`.factors_gnss_error`).
    """

    solver: str = "isam2"
    batch_optimizer: str = "lm"
    kernel: str | None = None
    wildfire: float = 1e-2
    integration_cov: float = 1e-6
    use_doppler: bool = True
    max_jump_m: float = 500.0
    covariance: bool = True
    wingman_error_tau_s: float = 60.0

    @classmethod
    def from_section(cls, section: GraphSection, **choices) -> GraphConfig:
        """The ``[graph]`` section's values with the pipeline's ``choices`` added."""
        return cls(**{f.name: getattr(section, f.name) for f in fields(GraphSection)},
                   **choices)

    def __post_init__(self):
        super().__post_init__()
        for name, allowed in (("solver", SOLVERS), ("batch_optimizer", BATCH_OPTIMIZERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"GraphConfig.{name} must be one of {list(allowed)}, got"
                                 f" {getattr(self, name)!r}")
        if self.kernel is not None and self.kernel not in model.KERNELS:
            raise ValueError(f"GraphConfig.kernel must be None or one of"
                             f" {list(model.KERNELS)}, got {self.kernel!r}")
        if not self.wingman_error_tau_s >= 0.0:
            raise ValueError(f"GraphConfig.wingman_error_tau_s must be >= 0, got"
                             f" {self.wingman_error_tau_s!r}")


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
