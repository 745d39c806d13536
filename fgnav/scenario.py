"""Validated scenario configuration: TOML files, ``--set`` overrides, frozen dataclasses.

A scenario file is TOML: the simulator's sections below and the estimators' sections
``[ekf]``, ``[nlos]``, ``[graph]`` (:mod:`fgnav.config`); every key is optional, defaults are
the thesis' sec. 7.1 setup. Units are in the key names and converted to SI once, in the
properties of the dataclasses (``*_deg`` -> rad etc.). Unknown keys, wrong types and
impossible values raise :class:`ScenarioError` naming the key and the reason; the CLI turns it
into exit status 2.

Range-valued keys (``uwb.nlos_links``, ``uwb.nlos_error_m``, ...) accept either one number or an
inclusive ``[min, max]`` pair and are stored as a ``(min, max)`` tuple.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from fgnav.config import (
    ESTIMATOR_SECTIONS,
    EkfConfig,
    EstimatorConfig,
    GraphSection,
    NlosConfig,
    ScenarioError,
    build_section,
    section_to_dict,
)
from fgnav.config import config_field as _f
from fgnav.constants import DEG, DEG_PER_H, DEG_PER_RT_H, G0_M_PER_S2, MPS_PER_RT_H

__all__ = [
    "ScenarioError",
    "Scenario",
    "load_scenario",
    "scenario_from_dict",
    "parse_override",
    "scenario_to_toml",
    "SCENARIO_DIR",
    "resolve_scenario_path",
]

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
"""Scenario files shipped with the package (``fgnav/scenarios/*.toml``)."""


# ---- sections --------------------------------------------------------------------------------


@dataclass(frozen=True)
class OriginConfig:
    """Reference point: the swarm flies around it; the graph's tangent frame is centred here."""

    lat_deg: float = _f(30.0, "geodetic latitude [deg]", lo=-85.0, hi=85.0)
    lon_deg: float = _f(114.0, "longitude [deg]", lo=-180.0, hi=180.0)
    h_m: float = _f(300.0, "ellipsoidal height [m]", lo=-500.0, hi=20000.0)

    @property
    def lla(self) -> tuple[float, float, float]:
        """Origin as (lat [rad], lon [rad], h [m])."""
        return (self.lat_deg * DEG, self.lon_deg * DEG, self.h_m)


@dataclass(frozen=True)
class TrajectoryConfig:
    """Host path: a figure-eight of size ``size_m`` with slow modulation (fgnav.sim.trajectory)."""

    size_m: float = _f(1500.0, "half-length of the figure-eight [m]", lo=100.0, hi=50000.0)
    lap_s: float = _f(300.0, "period of one figure-eight lap [s]", lo=30.0, lo_open=False)
    speed_modulation: float = _f(
        0.25, "relative speed modulation amplitude [-]", lo=0.0, hi=0.6
    )
    climb_m: float = _f(60.0, "amplitude of the altitude changes [m]", lo=0.0, hi=2000.0)
    climb_period_s: float = _f(420.0, "period of the main altitude change [s]", lo=30.0)


@dataclass(frozen=True)
class SwarmConfig:
    """Formation of the wingmen around the host (offsets in the local ENU frame)."""

    wingmen: int = _f(9, "number of wingmen W", lo=1, hi=30)
    distance_m: tuple = _f(
        [40.0, 170.0], "host-wingman distance range of the base formation [m]", lo=5.0,
        kind="range",
    )
    elevation_deg: tuple = _f(
        [10.0, 45.0], "range of |elevation| of a wingman seen from the host [deg]", lo=0.0,
        hi=80.0, kind="range",
    )
    rotation_deg: float = _f(
        30.0, "amplitude of the slow formation rotation about the vertical [deg]", lo=0.0
    )
    breathing: float = _f(
        0.15, "relative amplitude of the formation's slow scaling [-]", lo=0.0, hi=0.5
    )
    vertical_stretch: float = _f(
        0.2, "relative amplitude of the formation's slow vertical stretch [-]", lo=0.0, hi=0.5
    )
    shape_period_s: tuple = _f(
        [600.0, 1800.0], "period range of the formation-shape change [s]", lo=10.0, kind="range"
    )
    min_volume_ratio: float = _f(
        0.02,
        "min normalised volume |det(d1,d2,d3)|/(|d1||d2||d3|) of any host+3-wingman tetrahedron",
        lo=0.0,
        hi=0.5,
    )


@dataclass(frozen=True)
class ImuConfig:
    """Strapdown IMU error model (thesis Table 4.1, units made explicit)."""

    rate_hz: float = _f(100.0, "IMU sample rate [Hz]", lo=1.0, hi=2000.0)
    gyro_bias_deg_per_h: float = _f(0.1, "gyro constant drift, 1-sigma per axis [deg/h]", lo=0.0)
    gyro_arw_deg_per_rt_h: float = _f(0.1, "gyro angle random walk [deg/sqrt(h)]", lo=0.0)
    gyro_markov_deg_per_h: float = _f(
        0.1, "gyro first-order Gauss-Markov drift, steady-state 1-sigma [deg/h]", lo=0.0
    )
    gyro_markov_tau_s: float = _f(3600.0, "gyro Markov correlation time [s]", lo=0.0, lo_open=True)
    accel_markov_g: float = _f(
        0.01, "accelerometer Gauss-Markov bias, steady-state 1-sigma [g]", lo=0.0
    )
    accel_markov_tau_s: float = _f(
        1800.0, "accelerometer Markov correlation time [s]", lo=0.0, lo_open=True
    )
    accel_vrw_mps_per_rt_h: float = _f(
        0.05, "accelerometer velocity random walk [(m/s)/sqrt(h)]", lo=0.0
    )
    noise_free: bool = _f(False, "true: IMU readings equal the ideal (truth) readings")

    # SI views (converted once here)
    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def gyro_bias_sd_rad_s(self) -> float:
        return self.gyro_bias_deg_per_h * DEG_PER_H

    @property
    def gyro_arw_rpsd(self) -> float:
        """Gyro white-noise root PSD [rad/s/sqrt(Hz)] = ARW in rad/sqrt(s)."""
        return self.gyro_arw_deg_per_rt_h * DEG_PER_RT_H

    @property
    def gyro_markov_sd_rad_s(self) -> float:
        return self.gyro_markov_deg_per_h * DEG_PER_H

    @property
    def accel_markov_sd_m_s2(self) -> float:
        return self.accel_markov_g * G0_M_PER_S2

    @property
    def accel_vrw_rpsd(self) -> float:
        """Accelerometer white-noise root PSD [m/s^2/sqrt(Hz)] = VRW in (m/s)/sqrt(s)."""
        return self.accel_vrw_mps_per_rt_h * MPS_PER_RT_H


@dataclass(frozen=True)
class GnssConfig:
    """GPS-like constellation, visible-satellite selection, pseudorange (rate) and clock model."""

    rate_hz: float = _f(1.0, "GNSS epoch rate [Hz]", lo=0.01, hi=100.0)
    host_visible: int = _f(8, "satellites the host tracks (thesis: 8, 6, 3, 1; 0 allowed)", lo=0)
    wingman_visible: int = _f(8, "satellites each wingman tracks (thesis: unstated)", lo=0)
    elevation_mask_deg: float = _f(10.0, "elevation mask [deg]", lo=0.0, hi=60.0)
    planes: int = _f(6, "Walker constellation: orbital planes", lo=1, hi=12)
    sats_per_plane: int = _f(6, "Walker constellation: satellites per plane", lo=1, hi=20)
    phasing: int = _f(1, "Walker phasing factor F", lo=0)
    pr_sigma_m: float = _f(3.0, "pseudorange white noise 1-sigma [m]", lo=0.0)
    prr_sigma_mps: float = _f(0.03, "pseudorange-rate white noise 1-sigma [m/s]", lo=0.0)
    clock_h0: float = _f(2e-19, "oscillator Allan coefficient h0 (white FM) [s]", lo=0.0)
    clock_h_2: float = _f(2e-20, "oscillator Allan coefficient h_-2 (random-walk FM) [1/s]", lo=0.0)
    clock_bias_init_sd_s: float = _f(1e-6, "initial receiver clock bias 1-sigma [s]", lo=0.0)
    clock_drift_init_sd: float = _f(1e-7, "initial receiver clock drift 1-sigma [s/s]", lo=0.0)
    outage_start_s: float = _f(-1.0, "start of a full GNSS outage for every UAV [s]; <0: none")
    outage_duration_s: float = _f(0.0, "duration of that outage [s]", lo=0.0)
    error_model: str = _f(
        "white", "pseudorange error model: 'white' (pr_sigma_m, prr_sigma_mps) or 'realistic'"
        " (the correlated components below; fgnav.sim.gnss_errors)",
        choices=("white", "realistic"))
    sisre_sd_m: float = _f(0.6, "'realistic': signal-in-space range error 1-sigma [m]", lo=0.0)
    sisre_tau_s: float = _f(7200.0, "'realistic': SISRE correlation time [s]", lo=0.0,
                            lo_open=True)
    iono_zenith_sd_m: float = _f(
        1.5, "'realistic': zenith ionosphere residual after Klobuchar, 1-sigma [m]", lo=0.0)
    iono_tau_s: float = _f(1800.0, "'realistic': ionosphere residual correlation time [s]",
                           lo=0.0, lo_open=True)
    tropo_zenith_sd_m: float = _f(
        0.12, "'realistic': zenith troposphere residual 1-sigma [m]", lo=0.0)
    tropo_tau_s: float = _f(3600.0, "'realistic': troposphere residual correlation time [s]",
                            lo=0.0, lo_open=True)
    multipath_sd_m: float = _f(
        0.13, "'realistic': code multipath 1-sigma at high elevation [m]", lo=0.0)
    multipath_low_elev_sd_m: float = _f(
        0.53, "'realistic': extra multipath 1-sigma at 0 deg elevation [m]", lo=0.0)
    multipath_elev_scale_deg: float = _f(
        10.0, "'realistic': elevation scale of the extra multipath [deg]", lo=0.0, lo_open=True)
    multipath_tau_s: float = _f(20.0, "'realistic': multipath correlation time [s]", lo=0.0,
                                lo_open=True)
    receiver_noise_sd_m: float = _f(0.4, "'realistic': white code noise 1-sigma [m]", lo=0.0)
    receiver_rate_noise_sd_mps: float = _f(
        0.03, "'realistic': white pseudorange-rate noise 1-sigma [m/s]", lo=0.0)

    @property
    def n_constellation(self) -> int:
        return self.planes * self.sats_per_plane

    @property
    def clock_bias_rpsd(self) -> float:
        """Clock-bias random-walk root PSD [s/sqrt(s)]: S_f = h0/2 (Brown & Hwang 2012, 9.3)."""
        return math.sqrt(self.clock_h0 / 2.0)

    @property
    def clock_drift_rpsd(self) -> float:
        """Clock-drift random-walk root PSD [(s/s)/sqrt(s)]: S_g = 2 pi^2 h_-2."""
        return math.sqrt(2.0 * math.pi**2 * self.clock_h_2)


@dataclass(frozen=True)
class UwbConfig:
    """Host <-> wingman SDS-TWR ranging with clock-drift error and NLOS episodes."""

    rate_hz: float = _f(10.0, "ranging rate per link [Hz]", lo=0.1, hi=1000.0)
    sigma_m: float = _f(0.15, "LOS ranging white noise 1-sigma [m]", lo=0.0)
    clock_drift_ratio: float = _f(
        1e-3, "max |k| of the range-proportional SDS-TWR clock-drift error k*r per link", lo=0.0,
        hi=0.1,
    )
    nlos_links: tuple = _f(
        [2, 7], "links NLOS at once in an episode (int or inclusive [min, max])", lo=0,
        kind="int_range",
    )
    nlos_error_m: tuple = _f([40.0, 60.0], "positive NLOS error range [m]", lo=0.0, kind="range")
    nlos_duration_s: tuple = _f(
        [1.0, 4.0], "duration of one link's NLOS event [s]", lo=0.0, lo_open=True, kind="range"
    )
    nlos_gap_s: tuple = _f(
        [5.0, 20.0], "LOS gap between NLOS episodes [s]", lo=0.0, kind="range"
    )
    nlos_error_per: str = _f(
        "sample", "draw the NLOS error per 'sample' or once per 'event'",
        choices=("sample", "event"),
    )


@dataclass(frozen=True)
class InitConfig:
    """Initial navigation solution handed to every estimator (alignment output, never truth).

    The simulator draws the initial solution's error with these 1-sigma values and stores the
    erroneous solution in the dataset; estimators use it and these sigmas as their prior.
    """

    pos_sd_m: float = _f(3.0, "initial position error 1-sigma per ENU axis [m]", lo=0.0)
    vel_sd_mps: float = _f(0.1, "initial velocity error 1-sigma per ENU axis [m/s]", lo=0.0)
    att_sd_deg: tuple = _f(
        [0.05, 0.05, 0.3], "initial attitude error 1-sigma (E, N, U tilt) [deg]", lo=0.0,
        kind="vec3",
    )

    @property
    def att_sd_rad(self) -> tuple[float, float, float]:
        return tuple(a * DEG for a in self.att_sd_deg)


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario. Build with :func:`load_scenario` or
    :func:`scenario_from_dict`."""

    name: str = _f("custom", "scenario name (used in run-folder names)")
    description: str = _f("", "free text")
    duration_s: float = _f(3600.0, "simulated flight time [s]", lo=0.0, lo_open=True)
    seed: int = _f(1, "random seed of the simulation", lo=0)
    origin: OriginConfig = field(default_factory=OriginConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    swarm: SwarmConfig = field(default_factory=SwarmConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    uwb: UwbConfig = field(default_factory=UwbConfig)
    init: InitConfig = field(default_factory=InitConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    nlos: NlosConfig = field(default_factory=NlosConfig)
    graph: GraphSection = field(default_factory=GraphSection)

    @property
    def n_uavs(self) -> int:
        return 1 + self.swarm.wingmen

    @property
    def estimators(self) -> EstimatorConfig:
        """The estimator sections (``[ekf]``, ``[nlos]``, ``[graph]``) of this scenario."""
        return EstimatorConfig(ekf=self.ekf, nlos=self.nlos, graph=self.graph)

    def replace(self, **changes) -> Scenario:
        """Return a copy with top-level fields replaced (validated again)."""
        d = scenario_to_dict(self)
        d.update(changes)
        return scenario_from_dict(d)




def _section_classes():
    return {
        "origin": OriginConfig,
        "trajectory": TrajectoryConfig,
        "swarm": SwarmConfig,
        "imu": ImuConfig,
        "gnss": GnssConfig,
        "uwb": UwbConfig,
        "init": InitConfig,
        **ESTIMATOR_SECTIONS,
    }


def _cross_checks(s: Scenario) -> None:
    W = s.swarm.wingmen
    if s.uwb.nlos_links[1] > W:
        raise ScenarioError(
            "uwb.nlos_links", f"max {s.uwb.nlos_links[1]} links NLOS at once, but only {W} wingmen"
        )
    n_sat = s.gnss.n_constellation
    for key in ("host_visible", "wingman_visible"):
        v = getattr(s.gnss, key)
        if v > n_sat:
            raise ScenarioError(
                f"gnss.{key}", f"{v} visible satellites but the constellation has only {n_sat}"
            )
    if s.gnss.phasing >= max(s.gnss.planes, 1) and s.gnss.planes > 1:
        raise ScenarioError("gnss.phasing", f"must be < gnss.planes ({s.gnss.planes})")
    if s.swarm.distance_m[1] * (1.0 + s.swarm.breathing) > 1000.0:
        raise ScenarioError("swarm.distance_m", "formation wider than 1 km is not supported")
    if s.imu.rate_hz < s.uwb.rate_hz or s.imu.rate_hz < s.gnss.rate_hz:
        raise ScenarioError("imu.rate_hz", "the IMU rate must be >= the UWB and GNSS rates")
    for key, rate in (("uwb.rate_hz", s.uwb.rate_hz), ("gnss.rate_hz", s.gnss.rate_hz)):
        ratio = s.imu.rate_hz / rate
        if abs(ratio - round(ratio)) > 1e-9:
            raise ScenarioError(key, f"imu.rate_hz / {key} = {ratio:g} must be an integer")
    if s.duration_s * s.imu.rate_hz > 2e7:
        raise ScenarioError("duration_s", "more than 2e7 IMU samples per UAV is not supported")
    if s.duration_s < 1.0 / s.gnss.rate_hz:
        raise ScenarioError("duration_s", "shorter than one GNSS epoch")


def scenario_from_dict(data: dict) -> Scenario:
    """Validate a nested dict (as parsed from TOML) into a :class:`Scenario`."""
    s = build_section(Scenario, data, "", _section_classes())
    _cross_checks(s)
    return s


def scenario_to_dict(s: Scenario) -> dict:
    """Nested plain dict of a scenario (ranges as lists), the inverse of
    :func:`scenario_from_dict`."""
    return section_to_dict(s)


def scenario_to_toml(s: Scenario) -> str:
    """The resolved scenario as TOML text (stored in datasets and reports)."""
    return tomli_w.dumps(scenario_to_dict(s))


_BARE = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


def parse_override(text: str) -> tuple[str, Any]:
    """Parse one ``--set KEY=VALUE`` override; VALUE in TOML value syntax.

    A bare word that is not valid TOML (``--set uwb.nlos_error_per=event``) is taken as a string.
    """
    if "=" not in text:
        raise ScenarioError(text, "override must look like KEY=VALUE")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key:
        raise ScenarioError(text, "empty key in override")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if _BARE.match(raw) and raw not in ("true", "false"):
            value = raw
        else:
            raise ScenarioError(key, f"cannot parse value {raw!r} as TOML") from None
    return key, value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``KEY=VALUE`` overrides (dotted keys) to a nested dict, returning a new dict."""
    out = copy.deepcopy(data)
    for text in overrides:
        key, value = parse_override(text)
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ScenarioError(key, f"'{p}' is not a table")
        node[parts[-1]] = value
    return out


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A scenario argument: an existing file, or the name of a shipped scenario."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for cand in (SCENARIO_DIR / p.name, SCENARIO_DIR / f"{p.name}.toml"):
        if cand.is_file():
            return cand
    shipped = ", ".join(sorted(x.stem for x in SCENARIO_DIR.glob("*.toml")
                               if not x.stem.startswith("sweep_")))
    raise ScenarioError("scenario", f"no file '{name_or_path}' (shipped scenarios: {shipped})")


def load_scenario(
    name_or_path: str | Path | None = None,
    overrides: list[str] | None = None,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
) -> Scenario:
    """Load and validate a scenario file with ``--set`` overrides, ``--seed`` and ``--duration``.

    Parameters
    ----------
    name_or_path : str or Path, optional
        A TOML file or the name of a shipped scenario (``thesis_8sats``); default
        ``thesis_8sats``.
    overrides : list of str
        ``KEY=VALUE`` strings, dotted keys, TOML values.
    seed, duration_s : optional
        Shorthands for ``seed=N`` and ``duration_s=S`` overrides (applied last).
    """
    path = resolve_scenario_path(name_or_path or "thesis_8sats")
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(str(path), "not a text file (a scenario is UTF-8 TOML)") from None
    except OSError as exc:
        raise ScenarioError(str(path), f"cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(path), f"malformed TOML: {exc}") from None
    data = apply_overrides(data, list(overrides or []))
    if seed is not None:
        data["seed"] = seed
    if duration_s is not None:
        data["duration_s"] = duration_s
    return scenario_from_dict(data)
