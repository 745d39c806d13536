"""Urban GNSS factor graphs: pseudoranges (GPS + GLONASS) and 3-D odometry of one vehicle.

States per epoch ``k`` (one per pseudorange time stamp): the pose ``x(k)`` (``Pose3`` in an
earth-fixed ENU tangent frame at the first SPP fix, :class:`~fgnav.graph.model.TangentFrame`),
the GPS receiver clock ``b(k)`` [s] and drift ``d(k)`` [s/s], the GLONASS clock ``g(k)`` [s];
one constant inter-system bias ``i`` [s] (GLONASS - GPS).

Factors:

* ``PseudorangeFactorArm`` on ``x(k)`` and ``b(k)`` (GPS) or ``g(k)`` (GLONASS), with the
  tangent frame's ``ecef_T_nav``. gtsam's predicted range holds the Sagnac term
  (:func:`fgnav.graph.model.sagnac_m`), which is what this data needs: its satellite positions
  are not rotated for the earth's rotation. 1-sigma from the file's variance; wrapped in a
  robust kernel (:data:`fgnav.graph.model.KERNELS`) or reweighted by GNC or the self-tuning
  mixture (:mod:`fgnav.graph.urban_solve`).
* ``BetweenFactorPose3`` from ``odom3`` between consecutive epochs: the body-frame
  displacement ``v_k dt`` and rotation ``Exp(w_k dt)`` with ``v``, ``w`` at the earlier epoch,
  1-sigmas ``sqrt(var) dt`` from the file's variances (a white-noise rate integrated over dt).
* the clock transition ``b(k+1) - b(k) - dt d(k) ~ N(0, S_f dt + S_g dt^3 / 3)``,
  ``d(k+1) - d(k) ~ N(0, S_g dt)`` (a two-state clock, Brown & Hwang 2012 sec. 9.3, the
  correlation between the two increments neglected) and
  ``g(k) - b(k) - i ~ N(0, (3e-11 s)^2)`` (1 cm),
  all linear (:func:`fgnav.graph.model.linear_clock_factor`).
* a prior on ``x(0)``: roll and pitch 0 +- 0.05 rad (a car on a road), yaw and position loose;
  weak priors on ``d(0)`` and ``i``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fgnav import geodesy
from fgnav.constants import C_M_PER_S
from fgnav.errors import DataError
from fgnav.graph import model
from fgnav.graph.urban_init import align_dead_reckoning, dead_reckon_2d, spp
from fgnav.measurements.librsf import SYSTEM_GLONASS, SYSTEM_GPS, Odometry3, Pseudoranges

__all__ = ["UrbanProblem", "urban_problem", "ClockModel", "TCXO", "X", "B", "D", "G", "ISB",
           "odometry_factor", "clock_factors", "pseudorange_factor", "initial_values",
           "prior_factors"]

X = gtsam.symbol_shorthand.X
B = gtsam.symbol_shorthand.B
D = gtsam.symbol_shorthand.D
G = gtsam.symbol_shorthand.G
ISB = gtsam.symbol("i", 0)


@dataclass(frozen=True)
class ClockModel:
    """Two-state receiver clock: bias random-walk root PSD ``sf_rpsd`` [s/sqrt(s)] (S_f =
    h0 / 2) and drift random-walk root PSD ``sg_rpsd`` [(s/s)/sqrt(s)] (S_g = 2 pi^2 h_-2)."""

    sf_rpsd: float
    sg_rpsd: float


TCXO = ClockModel(sf_rpsd=math.sqrt(2e-19 / 2.0), sg_rpsd=math.sqrt(2.0 * math.pi**2 * 2e-20))
"""A temperature-compensated crystal (h0 = 2e-19 s, h_-2 = 2e-20 1/s; Brown & Hwang 2012
Table 9.1), the oscillator of a consumer receiver."""


@dataclass(frozen=True)
class UrbanProblem:
    """The urban GNSS data prepared for the graphs (never truth).

    Attributes
    ----------
    t_s : (E,) epoch times [s]
    epoch : (N,) epoch of each pseudorange
    pr_m, sigma_m : (N,) pseudorange [m] and the file's 1-sigma [m]
    sat_ecef_m : (N, 3) satellite positions [m]
    glonass : (N,) bool, GLONASS pseudorange (else GPS)
    elevation_rad, cn0_dbhz : (N,)
    odo_vel_b_mps, odo_rate_b_radps, odo_vel_sd_mps, odo_rate_sd_radps : (E, 3)
        odometry at each epoch (interpolated onto the epoch times if sampled elsewhere)
    frame : TangentFrame at the first SPP fix
    spp_ecef_m : (E, 3) per-epoch SPP fixes (NaN where unsolvable)
    init_p_t : (E, 3) initial positions [m] (tangent), dead reckoning aligned to the SPP fixes
    init_yaw_rad : (E,) initial heading [rad] (ENU, counter-clockwise from east)
    init_clock_s : (E,) initial GPS clock [s]; init_drift : (E,) [s/s]; init_isb_s : float
    """

    t_s: np.ndarray
    epoch: np.ndarray
    pr_m: np.ndarray
    sigma_m: np.ndarray
    sat_ecef_m: np.ndarray
    glonass: np.ndarray
    elevation_rad: np.ndarray
    cn0_dbhz: np.ndarray
    odo_vel_b_mps: np.ndarray
    odo_rate_b_radps: np.ndarray
    odo_vel_sd_mps: np.ndarray
    odo_rate_sd_radps: np.ndarray
    frame: model.TangentFrame
    spp_ecef_m: np.ndarray
    init_p_t: np.ndarray
    init_yaw_rad: np.ndarray
    init_clock_s: np.ndarray
    init_drift: np.ndarray
    init_isb_s: float

    @property
    def n_epochs(self) -> int:
        return int(self.t_s.size)

    def rows(self, k: int) -> np.ndarray:
        """Indices of the pseudoranges of epoch ``k``."""
        return self._bounds_rows[self._bounds[k]:self._bounds[k + 1]]

    def __post_init__(self):
        order = np.argsort(self.epoch, kind="stable")
        object.__setattr__(self, "_bounds_rows", order)
        object.__setattr__(self, "_bounds",
                           np.searchsorted(self.epoch[order], np.arange(self.n_epochs + 1)))


def _interp_rows(t_src, y, t):
    return np.column_stack([np.interp(t, t_src, y[:, j]) for j in range(y.shape[1])])


def urban_problem(pr: Pseudoranges, odo: Odometry3) -> UrbanProblem:
    """Prepare pseudoranges and odometry for the graphs: SPP fixes, the tangent frame, the
    odometry at the epoch times, initial values (module docstring of :mod:`.urban_init`).

    Only GPS and GLONASS pseudoranges are used (the model has one inter-system bias).

    Raises
    ------
    DataError
        No usable GPS/GLONASS pseudorange, no solvable SPP epoch, or odometry that does not
        cover the pseudorange epochs.
    """
    keep = np.isin(pr.system, [SYSTEM_GPS, SYSTEM_GLONASS])
    if not np.any(keep):
        raise DataError("no GPS or GLONASS pseudoranges: the urban graphs need them")
    t_all, idx_all = np.unique(pr.t_s[keep], return_inverse=True)
    sel = np.flatnonzero(keep)
    if odo.t_s[0] > t_all[0] + 1e-6 or odo.t_s[-1] < t_all[-1] - 1e-6:
        raise DataError(f"odometry covers {odo.t_s[0]:.3f}..{odo.t_s[-1]:.3f} s but the "
                        f"pseudoranges {t_all[0]:.3f}..{t_all[-1]:.3f} s")
    var = pr.var_m2[sel]
    sys_ = pr.system[sel]
    sol = spp(idx_all, t_all.size, pr.pr_m[sel], var, pr.sat_ecef_m[sel], sys_)
    ok = np.all(np.isfinite(sol.pos_ecef_m), axis=1)
    if not np.any(ok):
        raise DataError("no epoch has enough pseudoranges for a position fix")
    frame = model.TangentFrame(geodesy.ecef_to_lla(sol.pos_ecef_m[np.flatnonzero(ok)[0]]))
    vel = _interp_rows(odo.t_s, odo.vel_b_mps, t_all)
    rate = _interp_rows(odo.t_s, odo.rate_b_radps, t_all)
    vel_sd = np.sqrt(_interp_rows(odo.t_s, odo.vel_var, t_all))
    rate_sd = np.sqrt(_interp_rows(odo.t_s, odo.rate_var, t_all))
    # initial values: dead reckoning rotated and shifted onto the SPP fixes
    dr, yaw = dead_reckon_2d(t_all, vel[:, 0], rate[:, 2])
    fix_t = frame.to_t(sol.pos_ecef_m)
    ang, shift = align_dead_reckoning(dr, fix_t[:, :2])
    Rz = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    p0 = np.column_stack([dr @ Rz.T + shift, np.zeros(t_all.size)])
    up = fix_t[ok, 2]
    p0[:, 2] = float(np.median(up))
    gps_col = np.flatnonzero(sol.systems == SYSTEM_GPS)
    glo_col = np.flatnonzero(sol.systems == SYSTEM_GLONASS)
    clk = sol.clock_m[:, gps_col[0]] if gps_col.size else sol.clock_m[:, glo_col[0]]
    tt = t_all[np.isfinite(clk)]
    clk_i = np.interp(t_all, tt, clk[np.isfinite(clk)]) / C_M_PER_S
    drift = np.gradient(clk_i, t_all) if t_all.size > 1 else np.zeros(1)
    drift = np.convolve(drift, np.ones(11) / 11.0, mode="same") if drift.size > 11 else drift
    isb = 0.0
    if gps_col.size and glo_col.size:
        d = sol.clock_m[:, glo_col[0]] - sol.clock_m[:, gps_col[0]]
        isb = float(np.nanmedian(d)) / C_M_PER_S if np.any(np.isfinite(d)) else 0.0
    return UrbanProblem(
        t_s=t_all, epoch=idx_all, pr_m=pr.pr_m[sel], sigma_m=np.sqrt(var),
        sat_ecef_m=pr.sat_ecef_m[sel], glonass=sys_ == SYSTEM_GLONASS,
        elevation_rad=pr.elevation_rad[sel], cn0_dbhz=pr.cn0_dbhz[sel],
        odo_vel_b_mps=vel, odo_rate_b_radps=rate, odo_vel_sd_mps=vel_sd,
        odo_rate_sd_radps=rate_sd, frame=frame, spp_ecef_m=sol.pos_ecef_m, init_p_t=p0,
        init_yaw_rad=yaw + ang, init_clock_s=clk_i, init_drift=drift, init_isb_s=isb)


def odometry_factor(pb: UrbanProblem, k: int):
    """``BetweenFactorPose3`` x(k) -> x(k+1) from the odometry at epoch k (module doc)."""
    dt = float(pb.t_s[k + 1] - pb.t_s[k])
    w, v = pb.odo_rate_b_radps[k], pb.odo_vel_b_mps[k]
    delta = gtsam.Pose3(gtsam.Rot3.Expmap(w * dt), v * dt)
    sig = np.r_[pb.odo_rate_sd_radps[k] * dt, pb.odo_vel_sd_mps[k] * dt]
    return gtsam.BetweenFactorPose3(X(k), X(k + 1), delta,
                                    gtsam.noiseModel.Diagonal.Sigmas(np.maximum(sig, 1e-9)))


def clock_factors(pb: UrbanProblem, k: int, clock: ClockModel, lin: gtsam.Values) -> list:
    """The clock transition k -> k+1 (two linear factors, module docstring)."""
    dt = float(pb.t_s[k + 1] - pb.t_s[k])
    sf, sg = clock.sf_rpsd**2, clock.sg_rpsd**2
    sd_b = math.sqrt(sf * dt + sg * dt**3 / 3.0)
    sd_d = math.sqrt(sg * dt)
    return [model.linear_clock_factor([B(k), D(k), B(k + 1)], [-1.0, -dt, 1.0], sd_b, lin),
            model.linear_clock_factor([D(k), D(k + 1)], [-1.0, 1.0], sd_d, lin)]


def isb_factor(k: int, lin: gtsam.Values):
    """g(k) - b(k) - i ~ N(0, (3e-11 s)^2) (1 cm): the GLONASS clock of epoch k."""
    return model.linear_clock_factor([G(k), B(k), ISB], [1.0, -1.0, -1.0], 3e-11, lin)


def pseudorange_factor(pb: UrbanProblem, i: int, noise, pr_offset_m: float = 0.0):
    """``PseudorangeFactorArm`` of pseudorange row ``i`` with noise model ``noise``;
    ``pr_offset_m`` is subtracted from the measurement (a mixture's expected delay)."""
    k = int(pb.epoch[i])
    ck = G(k) if pb.glonass[i] else B(k)
    return gtsam.PseudorangeFactorArm(X(k), ck, float(pb.pr_m[i] - pr_offset_m),
                                      pb.sat_ecef_m[i], np.zeros(3), pb.frame.ecef_T_nav, 0.0,
                                      noise)


def has_glonass(pb: UrbanProblem, k: int) -> bool:
    return bool(np.any(pb.glonass[pb.rows(k)]))


def initial_values(pb: UrbanProblem, k: int, values: gtsam.Values, *, pose=None,
                   clock_s=None, drift=None) -> None:
    """Insert the initial values of epoch k (the problem's, or those given)."""
    if pose is None:
        pose = gtsam.Pose3(gtsam.Rot3.Yaw(float(pb.init_yaw_rad[k])), pb.init_p_t[k])
    b = float(pb.init_clock_s[k] if clock_s is None else clock_s)
    values.insert(X(k), pose)
    values.insert(B(k), b)
    values.insert(D(k), float(pb.init_drift[k] if drift is None else drift))
    if has_glonass(pb, k):
        isb = values.atDouble(ISB) if values.exists(ISB) else pb.init_isb_s
        values.insert(G(k), b + isb)


def prior_factors(pb: UrbanProblem, values: gtsam.Values, first: int = 0) -> list:
    """Priors on x(first) (roll, pitch 0.05 rad; yaw 10 rad; position 1 km), d(first)
    (1e-5 s/s) and the inter-system bias (1e-5 s: 3 km), at their values in ``values``."""
    pose_sd = np.array([0.05, 0.05, 10.0, 1e3, 1e3, 1e3])
    out = [gtsam.PriorFactorPose3(X(first), values.atPose3(X(first)),
                                  gtsam.noiseModel.Diagonal.Sigmas(pose_sd)),
           gtsam.PriorFactorDouble(D(first), values.atDouble(D(first)),
                                   gtsam.noiseModel.Isotropic.Sigma(1, 1e-5)),
           gtsam.PriorFactorDouble(ISB, values.atDouble(ISB),
                                   gtsam.noiseModel.Isotropic.Sigma(1, 1e-5))]
    return out


LEVEL_SD_RAD = 0.03
"""1-sigma of roll and pitch of a car on an urban road (grades and camber of a few per cent)."""


def level_factor(pb: UrbanProblem, k: int, values: gtsam.Values):
    """Roll and pitch of x(k) ~ N(0, LEVEL_SD_RAD^2), yaw and position free: a
    ``PriorFactorPose3`` at the level pose with the current yaw and position, whose yaw and
    translation sigmas are 1e6 (no information)."""
    p = values.atPose3(X(k))
    level = gtsam.Pose3(gtsam.Rot3.Yaw(p.rotation().yaw()), p.translation())
    sd = np.array([LEVEL_SD_RAD, LEVEL_SD_RAD, 1e6, 1e6, 1e6, 1e6])
    return gtsam.PriorFactorPose3(X(k), level, gtsam.noiseModel.Diagonal.Sigmas(sd))
