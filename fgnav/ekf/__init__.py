"""Thesis-baseline EKF: tightly coupled GNSS/INS per UAV and the cooperative host filter.

See :mod:`fgnav.ekf.filter` (pipelines, configuration, the range-processor hook) and
:mod:`fgnav.ekf.model` (the 20-state error model, its discretisation and the measurement models).
"""

from fgnav.ekf.filter import (
    EkfConfig,
    FilterTrace,
    RangeProcessor,
    UwbEpoch,
    raw_ranges,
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
