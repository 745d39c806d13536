"""Thesis-baseline EKF: tightly coupled GNSS/INS per UAV and the cooperative host filter.

See :mod:`fgnav.ekf.filter` (pipelines and configuration), :mod:`fgnav.ekf.epoch` (the filter
trace and the range-processor hook), :mod:`fgnav.ekf.model` (the 20-state error model and its
discretisation), :mod:`fgnav.ekf.rows` (the measurement models), :mod:`fgnav.ekf.noise`
(process noise, initial covariance) and :mod:`fgnav.ekf.kernels` (the filter loop).
"""

from fgnav.ekf.epoch import FilterTrace, RangeProcessor, UwbEpoch, raw_ranges
from fgnav.ekf.filter import (
    EkfConfig,
    run_cooperative,
    run_tc,
    run_wingmen,
    trace_cooperative,
    trace_tc,
)
from fgnav.ekf.model import (
    ATT,
    BA_MARKOV,
    BG_CONST,
    BG_MARKOV,
    CLK,
    CLK_BIAS,
    CLK_DRIFT,
    N_STATES,
    POS,
    STATE_NAMES,
    VEL,
)
from fgnav.ekf.rows import (
    gnss_rows,
    pseudorange_model,
    pseudorange_rate_model,
    range_model,
    range_rows,
)

__all__ = [
    "EkfConfig",
    "FilterTrace",
    "RangeProcessor",
    "UwbEpoch",
    "raw_ranges",
    "run_cooperative",
    "run_tc",
    "run_wingmen",
    "trace_cooperative",
    "trace_tc",
    "ATT",
    "VEL",
    "POS",
    "BG_CONST",
    "BG_MARKOV",
    "BA_MARKOV",
    "CLK",
    "CLK_BIAS",
    "CLK_DRIFT",
    "N_STATES",
    "STATE_NAMES",
    "gnss_rows",
    "pseudorange_model",
    "pseudorange_rate_model",
    "range_model",
    "range_rows",
]
