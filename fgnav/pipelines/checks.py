"""Checks that a set of pipelines can run on a dataset's shape, before any work.

:func:`check_fit` refuses, with a :class:`~fgnav.errors.ConfigError` naming the keys:

* a UWB rate that is not a multiple of the GNSS rate (the filters report at the UWB epochs and
  every row is scored at the GNSS epochs);
* a covariance rate ``ekf.cov_rate_hz`` that does not divide the IMU rate;
* graph pipelines whose keyframe rate the sensor rates cannot carry
  (:meth:`fgnav.config.GraphSection.check_rates`);
* RWGH pipelines whose smallest subset (``nlos.rwgh_min_subset``, at least 4 in 3D) exceeds
  the number of wingmen, or whose subset enumeration per epoch exceeds :data:`MAX_RWGH_SOLVES`
  (classic RWGH is exponential in the number of wingmen: 30 wingmen need ~1e9 solves per
  epoch);
* every pipeline when the swarm has no wingman to range to (except ``tc:none``).
"""

from __future__ import annotations

from dataclasses import dataclass

from fgnav.config import EstimatorConfig
from fgnav.errors import ConfigError
from fgnav.nlos.residual_weighting import classic_solve_count, improved_solve_count
from fgnav.pipelines import catalogue
from fgnav.pipelines.graph import GRAPH_ESTIMATORS

__all__ = ["RunShape", "check_fit", "drop_unfit", "MAX_RWGH_SOLVES"]

MAX_RWGH_SOLVES = 100_000
"""Largest number of RWGH subset solves per UWB epoch a run may ask for."""


@dataclass(frozen=True)
class RunShape:
    """What the checks need to know of a dataset (or of the scenario that will make one)."""

    n_wingmen: int
    imu_rate_hz: float
    gnss_rate_hz: float
    uwb_rate_hz: float


def check_fit(names: list[str], config: EstimatorConfig, shape: RunShape) -> None:
    """Refuse pipelines ``names`` that cannot run on ``shape`` with ``config`` (rules above)."""
    cat = catalogue()
    specs = [cat[n] for n in names]
    ratio = shape.uwb_rate_hz / shape.gnss_rate_hz
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-9:
        # EKF solutions are reported at the UWB epochs and every row is scored at the GNSS ones
        raise ConfigError("uwb.rate_hz", f"the UWB rate ({shape.uwb_rate_hz:g} Hz) must be a"
                          f" multiple of the GNSS rate ({shape.gnss_rate_hz:g} Hz, gnss.rate_hz):"
                          " the filters report at the UWB epochs and are scored at the GNSS ones")
    cov_hz = config.ekf.cov_rate_hz
    if cov_hz > 0.0:  # every pipeline runs an EKF (the host's, or the wingmen's shared ones)
        n = shape.imu_rate_hz / cov_hz
        if n < 1.0 - 1e-9 or abs(n - round(n)) > 1e-9:
            raise ConfigError("ekf.cov_rate_hz", f"{cov_hz:g} Hz must divide the IMU rate"
                              f" ({shape.imu_rate_hz:g} Hz, imu.rate_hz)")
    graphs = [s for s in specs if s.estimator in GRAPH_ESTIMATORS]
    if graphs:
        config.graph.check_rates(shape.imu_rate_hz, shape.gnss_rate_hz, shape.uwb_rate_hz)
    m = config.nlos.rwgh_min_subset
    for s in specs:
        if s.nlos not in ("rwgh", "irwgh"):
            continue
        need = max(m, 4)  # a 3D fix with a residual needs 4 ranges (docs/design.md D6)
        if need > shape.n_wingmen:
            raise ConfigError("nlos.rwgh_min_subset", f"'{s.name}' needs subsets of {need}"
                              f" ranges and the swarm has {shape.n_wingmen} wingmen: RWGH"
                              " cannot run (drop the RWGH pipelines, or fly more wingmen)")
        count = (classic_solve_count if s.nlos == "rwgh" else improved_solve_count)(
            shape.n_wingmen, max(m, 4))
        if count > MAX_RWGH_SOLVES:
            raise ConfigError("pipelines", f"'{s.name}' would solve {count:.3g} subsets per UWB"
                              f" epoch with {shape.n_wingmen} wingmen (at most"
                              f" {MAX_RWGH_SOLVES:.0e}); classic RWGH grows as 2^n: use"
                              " 'irwgh' or fewer wingmen")
    if shape.n_wingmen < 1:
        coop = [s.name for s in specs if s.name != "tc:none"]
        if coop:
            raise ConfigError("pipelines", f"{coop[0]} needs wingmen to range to; the swarm has"
                              " none")


def drop_unfit(names: list[str], config: EstimatorConfig, shape: RunShape
               ) -> tuple[list[str], dict[str, str]]:
    """``names`` without the pipelines the swarm's shape cannot run (RWGH with too few
    wingmen, or too many subsets); returns the kept names and ``{dropped name: reason}``. For a
    default set, where a user named nothing. A configuration that contradicts the sensors
    (rates) is still refused: it is a mistake, not a property of the data."""
    check_fit([n for n in names if catalogue()[n].nlos not in ("rwgh", "irwgh")], config,
              shape)
    kept, dropped = [], {}
    for n in names:
        try:
            check_fit([n], config, shape)
        except ConfigError as exc:
            dropped[n] = str(exc)
        else:
            kept.append(n)
    return kept, dropped
