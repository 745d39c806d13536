"""Validated configuration: the field machinery and the estimators' own sections.

Every configuration section is a frozen dataclass whose fields carry their documentation and
validity range in the field metadata (:func:`config_field`). :func:`build_section` validates a
nested dict (parsed TOML) into a section, naming the dotted key of any problem in a
:class:`ScenarioError`.

The estimator sections (:class:`EkfConfig` ``[ekf]``, :class:`NlosConfig` ``[nlos]``,
:class:`GraphSection` ``[graph]``) ARE the estimators' configurations: the scenario file and
``--set`` set them, the estimators take them as they are. They hold no sensor description
(sensor noise comes with the measurements, :mod:`fgnav.measurements`).

Range-valued keys accept either one number or an inclusive ``[min, max]`` pair and are stored as
a ``(min, max)`` tuple.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from fgnav.errors import ConfigError

__all__ = [
    "ScenarioError",
    "config_field",
    "build_section",
    "section_to_dict",
    "EkfConfig",
    "NlosConfig",
    "GraphSection",
    "ESTIMATOR_SECTIONS",
    "EstimatorConfig",
]


class ScenarioError(ConfigError):
    """A scenario (or estimator configuration) key is unknown, has the wrong type or an
    impossible value."""

    def __init__(self, key: str, reason: str):
        super().__init__(key, reason)
        self.args = (f"scenario key '{key}': {reason}",)

    def __str__(self) -> str:
        return self.args[0]


# ---- field helpers ---------------------------------------------------------------------------


def config_field(default, doc: str, *, lo=None, hi=None, lo_open=False, kind=None, choices=None,
                 allow_inf=False):
    """A dataclass field with its documentation and validity range in the metadata."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "kind": kind, "choices": choices,
            "allow_inf": allow_inf}
    if isinstance(default, list):
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def _check_number(key, value, meta, want_int):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(key, f"expected a number, got {type(value).__name__} {value!r}")
    if want_int and not (isinstance(value, int) or float(value).is_integer()):
        raise ScenarioError(key, f"expected an integer, got {value!r}")
    if not math.isfinite(value) and not (meta.get("allow_inf") and value == math.inf):
        raise ScenarioError(key, f"must be finite, got {value!r}")
    lo, hi = meta["lo"], meta["hi"]
    if lo is not None and (value <= lo if meta["lo_open"] else value < lo):
        rel = ">" if meta["lo_open"] else ">="
        raise ScenarioError(key, f"must be {rel} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ScenarioError(key, f"must be <= {hi}, got {value!r}")
    return int(value) if want_int else float(value)


def _coerce(key: str, value: Any, f: dataclasses.Field):
    meta = f.metadata
    kind = meta.get("kind")
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    if kind in ("range", "int_range"):
        want_int = kind == "int_range"
        if isinstance(value, (list, tuple)):
            if len(value) != 2:
                raise ScenarioError(key, f"expected a number or [min, max], got {value!r}")
            lo_v = _check_number(key, value[0], meta, want_int)
            hi_v = _check_number(key, value[1], meta, want_int)
            if lo_v > hi_v:
                raise ScenarioError(key, f"min {lo_v} is larger than max {hi_v}")
            return (lo_v, hi_v)
        v = _check_number(key, value, meta, want_int)
        return (v, v)
    if kind == "vec3":
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise ScenarioError(key, f"expected a list of 3 numbers, got {value!r}")
        return tuple(_check_number(key, v, meta, False) for v in value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScenarioError(key, f"expected true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ScenarioError(key, f"expected a string, got {value!r}")
        if meta.get("choices") and value not in meta["choices"]:
            raise ScenarioError(key, f"must be one of {list(meta['choices'])}, got {value!r}")
        return value
    if isinstance(default, int):
        return _check_number(key, value, meta, True)
    if isinstance(default, float):
        return _check_number(key, value, meta, False)
    raise AssertionError(f"unsupported field type for {key}")  # pragma: no cover


def build_section(cls, data: dict, prefix: str, sections: dict | None = None):
    """Validate ``data`` (a dict parsed from TOML) into the dataclass ``cls``.

    ``prefix`` is the dotted path of the section (``"graph."``) used in error messages;
    ``sections`` maps field names of ``cls`` that are themselves sections to their classes.
    """
    if not isinstance(data, dict):
        raise ScenarioError(prefix.rstrip("."), f"expected a table, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    sections = sections or {}
    kwargs = {}
    for key, value in data.items():
        full = prefix + key
        if key not in known:
            hint = ", ".join(sorted(known))
            raise ScenarioError(full, f"unknown key (known here: {hint})")
        if key in sections:
            kwargs[key] = build_section(sections[key], value, full + ".")
        else:
            kwargs[key] = _coerce(full, value, known[key])
    return cls(**kwargs)


def section_to_dict(section) -> dict:
    """Nested plain dict of a section (ranges as lists), the inverse of :func:`build_section`."""

    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(section)


# ---- estimator sections ----------------------------------------------------------------------


@dataclass(frozen=True)
class GnssErrorStateKeys:
    """Per-satellite correlated pseudorange-error states, the same four keys in ``[ekf]`` and
    ``[graph]``: each satellite's pseudorange is modelled as range + receiver clock + a
    first-order Gauss-Markov error (steady-state sd, correlation time) + white noise. The
    estimator's own assumptions: never read from the simulator's settings."""

    gnss_error_states: bool = config_field(
        False, "true: a Gauss-Markov pseudorange-error state per satellite (false: white"
        " pseudorange noise of the dataset's total sd)")
    gnss_error_sd_m: float = config_field(
        0.0, "steady-state 1-sigma of each satellite's correlated pseudorange error [m]"
        " (0: sqrt(gnss_pr_sd_m^2 - gnss_white_sd_m^2) of the dataset)", lo=0.0)
    gnss_error_tau_s: float = config_field(
        1800.0, "correlation time of the correlated pseudorange error [s]", lo=0.0,
        lo_open=True, allow_inf=True)
    gnss_white_sd_m: float = config_field(
        0.6, "pseudorange white-noise 1-sigma beside the error states [m]", lo=0.0,
        lo_open=True)

    def correlated_sd_m(self, total_sd_m: float) -> float:
        """Steady-state 1-sigma of the correlated error [m]: ``gnss_error_sd_m``, or for 0 the
        dataset's total pseudorange sd ``total_sd_m`` less the white part
        (``sqrt(total^2 - white^2)``), floored at 1 mm."""
        sd = self.gnss_error_sd_m
        if sd <= 0.0:
            sd = math.sqrt(max(total_sd_m**2 - self.gnss_white_sd_m**2, 0.0))
        return max(sd, 1e-3)


@dataclass(frozen=True)
class EkfConfig(GnssErrorStateKeys):
    """Settings of the thesis-baseline EKF (``[ekf]``); sensor noise comes from the dataset.

    The ``gnss_error_*`` keys (:class:`GnssErrorStateKeys`) add a Gauss-Markov
    pseudorange-error state per tracked satellite to every UAV's filter
    (:func:`fgnav.ekf.model.propagate_gnss_errors`)."""

    cov_rate_hz: float = config_field(
        0.0, "covariance propagation rate [Hz]; 0: every IMU sample. The IMU rate divided by it"
        " must be an integer; intervals are also cut at every UWB and GNSS epoch", lo=0.0)
    inflate_wingman_cov: bool = config_field(
        True, "add the wingman's position covariance along the line of sight to the UWB range"
        " variance (false: ablation)")
    uwb_sigma_m: float = config_field(
        0.0, "UWB LOS range 1-sigma the filter assumes [m]; 0: the dataset's noise description",
        lo=0.0)
    use_prr: bool = config_field(True, "use pseudorange rates")
    wingman_error_tau_s: float = config_field(
        60.0, "correlation time of a wingman's position error as the host models it [s];"
        " 0: white (the thesis' R_i every epoch), > 0 (inf allowed): Schmidt consider states",
        lo=0.0, allow_inf=True)

    def __post_init__(self):
        _check_instance(self, "ekf.")


@dataclass(frozen=True)
class NlosConfig:
    """NLOS detection and RWGH settings (``[nlos]``; fgnav.nlos)."""

    v_max_mps: float = config_field(
        2.0, "bound on the relative-velocity error of the range prediction [m/s]", lo=0.0)
    sigma_ins_m: float = config_field(
        0.5, "short-term error of the INS-predicted range [m]", lo=0.0)
    std_window: int = config_field(5, "samples of the standard-deviation test", lo=3, hi=100)
    std_factor: float = config_field(
        4.0, "std test threshold in units of sigma_LOS", lo=0.0, lo_open=True)
    max_hold_s: float = config_field(
        10.0, "re-baseline a link flagged NLOS longer than this [s]", lo=0.0, lo_open=True)
    ref_gain: float = config_field(
        0.2, "gain of the detector's LOS reference level per LOS sample", lo=0.0, lo_open=True,
        hi=1.0)
    rwgh_min_subset: int = config_field(
        4, "smallest RWGH subset (4: a 3D fix with a meaningful residual)", lo=3, hi=30)
    rwgh_exponent: float = config_field(
        10.0, "improved-RWGH weight exponent p (thesis: 10)", lo=0.0, lo_open=True)

    def __post_init__(self):
        _check_instance(self, "nlos.")

    def threshold_m(self, dT_s, sigma_uwb_m: float):
        """Lambda = 2 v_max dT + sigma_UWB + sigma_IMU [m] (thesis sec. 5.1)."""
        return 2.0 * self.v_max_mps * np.asarray(dT_s) + sigma_uwb_m + self.sigma_ins_m


@dataclass(frozen=True)
class GraphSection(GnssErrorStateKeys):
    """Factor-graph settings (``[graph]``; fgnav.graph)."""

    keyframe_hz: float = config_field(
        1.0, "keyframe rate [Hz] (multiple of the GNSS rate, divides the UWB rate)", lo=0.0,
        lo_open=True)
    kernel_width: float = config_field(
        0.0, "robust kernel width in sigmas (0: the kernel's default)", lo=0.0)
    fixed_lag_s: float = config_field(
        10.0, "fixed-lag smoother lag [s]; history kept by the sliding window at a"
        " re-anchoring; both bridge wingman-range gaps shorter than it", lo=0.0, lo_open=True)
    window_s: float = config_field(
        30.0, "sliding-window iSAM2: period of its anchors [s]", lo=0.0, lo_open=True)
    factorization: str = config_field(
        "CHOLESKY", "iSAM2 factorization", choices=("CHOLESKY", "QR"))
    relinearize_skip: int = config_field(10, "iSAM2 relinearizeSkip", lo=1)
    relinearize_threshold: float = config_field(
        1.0, "iSAM2 relinearizeThreshold (0: per-variable-type thresholds)", lo=0.0)
    clock_model: str = config_field(
        "drift", "receiver clock model: exact two-state ('drift') or drift implicit in"
        " consecutive biases ('second-difference')", choices=("drift", "second-difference"))
    clock_sd_floor_s: float = config_field(
        1e-8, "floor of the clock second-difference sigma [s] ('second-difference' only)",
        lo=0.0)
    imu_bias_model: str = config_field(
        "random-walk", "IMU biases: CombinedImuFactor random walks, or ImuFactor with the"
        " accelerometer's Gauss-Markov transition", choices=("random-walk", "gauss-markov"))
    wingman_corrections: bool = config_field(
        True, "host-centric graph with gnss_error_states: a wingman whose filter shares its"
        " pseudorange-error estimates enters conditioned on the graph's corrections of its"
        " satellites (false: as an error chain independent of them)")
    wingman_information: str = config_field(
        "intersection", "how the wingmen's information on the pseudorange errors is fused"
        " (with wingman_corrections): 'intersection' (covariance intersection, equal weights:"
        " consistent whatever their correlation) or 'full' (each counted in full, as if"
        " independent)", choices=("intersection", "full"))

    def __post_init__(self):
        _check_instance(self, "graph.")

    def check_rates(self, imu_rate_hz: float, gnss_rate_hz: float,
                    uwb_rate_hz: float | None) -> None:
        """Refuse a keyframe rate the sensors' rates cannot carry (:class:`ScenarioError`).

        The keyframe rate must divide the IMU rate, be a multiple of the GNSS rate (every GNSS
        epoch on a keyframe) and, when ranges are used (``uwb_rate_hz`` not None), divide the
        UWB rate (every keyframe has a UWB epoch).
        """
        kf = self.keyframe_hz

        def integer(x: float) -> bool:
            return x >= 1.0 - 1e-9 and abs(x - round(x)) <= 1e-9

        if not integer(imu_rate_hz / kf):
            raise ScenarioError("graph.keyframe_hz", f"{kf:g} Hz must divide the IMU rate"
                                f" ({imu_rate_hz:g} Hz, imu.rate_hz)")
        if not integer(kf / gnss_rate_hz):
            raise ScenarioError("graph.keyframe_hz", f"{kf:g} Hz must be a multiple of the GNSS"
                                f" rate ({gnss_rate_hz:g} Hz, gnss.rate_hz): set"
                                f" graph.keyframe_hz to {gnss_rate_hz:g} or a multiple")
        if uwb_rate_hz is not None and not integer(uwb_rate_hz / kf):
            raise ScenarioError("graph.keyframe_hz", f"{kf:g} Hz must divide the UWB rate"
                                f" ({uwb_rate_hz:g} Hz, uwb.rate_hz): every keyframe needs a"
                                " UWB epoch")


def _check_instance(section, prefix: str) -> None:
    """Validate a section built directly in Python (not through :func:`build_section`)."""
    for f in fields(section):
        if "doc" in f.metadata:  # subclasses may add fields that are not configuration keys
            _coerce(prefix + f.name, getattr(section, f.name), f)


ESTIMATOR_SECTIONS = {"ekf": EkfConfig, "nlos": NlosConfig, "graph": GraphSection}
"""Scenario sections that configure the estimators (``[ekf]``, ``[nlos]``, ``[graph]``)."""


@dataclass(frozen=True)
class EstimatorConfig:
    """The estimators' sections together: what a pipeline run is configured with."""

    ekf: EkfConfig = field(default_factory=EkfConfig)
    nlos: NlosConfig = field(default_factory=NlosConfig)
    graph: GraphSection = field(default_factory=GraphSection)

    @classmethod
    def from_dict(cls, data: dict) -> EstimatorConfig:
        """Validate ``{"ekf": {...}, "nlos": {...}, "graph": {...}}`` (every key optional)."""
        return build_section(cls, data, "", ESTIMATOR_SECTIONS)

    def with_overrides(self, overrides: list[tuple[str, Any]]) -> EstimatorConfig:
        """A copy with ``(dotted key, value)`` overrides applied and validated."""
        data = section_to_dict(self)
        for key, value in overrides:
            section, _, name = key.partition(".")
            if section not in ESTIMATOR_SECTIONS or not name:
                raise ScenarioError(key, "only estimator keys (ekf.*, nlos.*, graph.*) can be"
                                    " set for a recorded dataset")
            data[section][name] = value
        return EstimatorConfig.from_dict(data)
