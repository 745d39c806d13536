"""GNSS and receiver-clock factors of one UAV.

Per tracked satellite a ``PseudorangeFactorArm`` on x(u,k), c(u,k) and a ``DopplerFactorArm``
on x(u,k), v(u,k), the previous clock key and c(u,k) (pseudorange rate in m/s: wavelength -1),
with ``ecef_T_nav`` of the tangent frame.

Clock models (``GraphConfig.clock_model``):

* ``"drift"``: the two-state clock [b_k, d_k] carried by the bias key c(u,k) = b_k and the back
  key d(u,k) = b_k - T d_k (T the keyframe interval), so the Doppler factor's (c - d) / T is the
  drift at t_k; a prior on [b_0, d_0] and the exact transition
  [b_k, d_k] = F [b_{k-1}, d_{k-1}] + w, w ~ N(0, Q), F = [[1, T], [0, 1]], as linear factors
  (:func:`.model.clock_process_noise`, :func:`.model.clock_gaussian_factor`);
* ``"second-difference"``: the drift implicit in consecutive biases: a first difference
  c_1 - c_0 ~ N(0, (sd_d0 T)^2) and second differences c_k - 2 c_{k-1} + c_{k-2}; the Doppler
  factor on (c(k-1), c(k)).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.factors_gnss_error import GnssErrorModel, pseudorange_factor
from fgnav.graph.settings import GraphSensorSettings
from fgnav.measurements import Dataset

__all__ = ["GnssNoise", "gnss_noise", "gnss_factors", "clock_bias_prior",
           "clock_state_prior", "clock_transition_factor", "clock_difference_factor"]


@dataclass(frozen=True)
class GnssNoise:
    """Noise and clock-model constants of the GNSS factors for one keyframe interval.

    Attributes
    ----------
    kf_dt_s : float
        Keyframe interval T [s].
    drift_clock : bool
        True for the ``"drift"`` clock model.
    pr_noise, dop_noise : gtsam noise models
        Pseudorange sigma [m] (floored at 1 mm), Doppler sigma [m/s] (floored at 0.1 mm/s).
    clk_M, clk_FM : ndarray (2, 2)
        ``"drift"``: M of :func:`.model.clock_state_matrix` and F M.
    clk_Q : ndarray (2, 2) or None
        ``"drift"``: process noise (2, 2) of [bias s, drift s/s] over T.
    clk2_sd_s : float
        ``"second-difference"``: sigma of a second difference [s], floored.
    """

    kf_dt_s: float
    drift_clock: bool
    pr_noise: object
    dop_noise: object
    clk_M: np.ndarray | None
    clk_FM: np.ndarray | None
    clk_Q: np.ndarray | None
    clk2_sd_s: float


def gnss_noise(sensors: GraphSensorSettings, kf_dt_s: float, *, drift_clock: bool,
               clock_sd_floor_s: float) -> GnssNoise:
    """The :class:`GnssNoise` of a keyframe interval ``kf_dt_s`` [s].

    Doppler sigma: ``prr_sigma_mps`` with the ``"drift"`` model, else
    :func:`.model.doppler_sigma_mps` (inflated for the mean drift over the interval).
    """
    sigma_dop = model.doppler_sigma_mps(sensors, kf_dt_s)
    clk2_sd = max(model.clock_second_difference_sd_s(sensors, kf_dt_s), clock_sd_floor_s)
    clk_M = clk_FM = clk_Q = None
    if drift_clock:
        sigma_dop = sensors.prr_sigma_mps
        clk_M = model.clock_state_matrix(kf_dt_s)
        F = np.array([[1.0, kf_dt_s], [0.0, 1.0]])
        clk_FM = F @ clk_M
        clk_Q = model.clock_process_noise(sensors, kf_dt_s)
    return GnssNoise(
        kf_dt_s=kf_dt_s, drift_clock=drift_clock,
        pr_noise=gtsam.noiseModel.Isotropic.Sigma(1, max(sensors.pr_sigma_m, 1e-3)),
        dop_noise=gtsam.noiseModel.Isotropic.Sigma(1, max(sigma_dop, 1e-4)),
        clk_M=clk_M, clk_FM=clk_FM, clk_Q=clk_Q, clk2_sd_s=clk2_sd)


_LEVER = np.zeros(3)
_ZERO3 = np.zeros(3)


def gnss_factors(ds: Dataset, u: int, k: int, e: int | None, st: gtsam.NavState,
                 frame: model.TangentFrame, noise: GnssNoise, *, use_doppler: bool,
                 error_model: GnssErrorModel | None = None) -> list:
    """Pseudorange and Doppler factors of UAV ``u`` at keyframe ``k`` from GNSS epoch ``e``
    (None: no epoch), as ``(factor, "gnss")``.

    With ``error_model`` the pseudorange factors also take satellite ``s``'s correction
    g(s, k) (:func:`.factors_gnss_error.pseudorange_factor`) at its white sigma.

    ``st``: the predicted state at k; the Sagnac corrections (:func:`.model.sagnac_m`,
    :func:`.model.sagnac_rate_mps`) and the Doppler's receiver position/velocity are taken at
    it. NaN pseudoranges (untracked satellites) and NaN rates add no factor; the
    second-difference model has no Doppler at k = 0.
    """
    out = []
    if e is None:
        return out
    pr = ds.gnss_pr_m[u, e]
    vis = np.flatnonzero(np.isfinite(pr))
    if vis.size == 0:
        return out
    r_rx = frame.to_e(st.position())
    v_rx = frame.R_et @ st.velocity()
    sat = ds.gnss_sat_ecef_m[e]
    satv = ds.gnss_sat_vel_ecef_mps[e]
    prr = ds.gnss_prr_mps[u, e]
    xk, ck = K.pose_key(u, k), K.clock_key(u, k)
    ecef_T_nav = frame.ecef_T_nav
    for si in vis:
        meas = float(pr[si] + model.sagnac_m(sat[si], r_rx))
        if error_model is None:
            out.append((gtsam.PseudorangeFactorArm(xk, ck, meas, sat[si], _LEVER, ecef_T_nav,
                                                   0.0, noise.pr_noise), "gnss"))
        else:
            out.append((pseudorange_factor(xk, ck, int(si), k, meas, sat[si], _LEVER,
                                           ecef_T_nav, error_model), "gnss"))
        if use_doppler and (k > 0 or noise.drift_clock) and np.isfinite(prr[si]):
            rate = float(prr[si] + model.sagnac_rate_mps(sat[si], satv[si], r_rx, v_rx))
            ckp = K.clock_back_key(u, k) if noise.drift_clock else K.clock_key(u, k - 1)
            out.append((gtsam.DopplerFactorArm(xk, K.vel_key(u, k), ckp, ck, rate, -1.0,
                                               sat[si], satv[si], r_rx, _LEVER, ecef_T_nav,
                                               _ZERO3, noise.kf_dt_s, 0.0, noise.dop_noise),
                        "gnss"))
    return out


def clock_bias_prior(u: int, b0_s: float, sensors: GraphSensorSettings):
    """``"second-difference"``: prior N(b0, clock_bias_init_sd_s^2) on c(u, 0)."""
    return gtsam.PriorFactorDouble(K.clock_key(u, 0), float(b0_s),
                                   gtsam.noiseModel.Isotropic.Sigma(
                                       1, max(sensors.clock_bias_init_sd_s, 1e-12)))


def clock_state_prior(u: int, b0_s: float, d0: float, sensors: GraphSensorSettings,
                      noise: GnssNoise):
    """``"drift"``: prior on [b_0 [s], d_0 [s/s]] through (c(u,0), d(u,0)).

    Returns ``(factor, back_value_s)`` with the back key's initial value b_0 - T d_0 [s].
    """
    back = b0_s - noise.kf_dt_s * d0
    f = model.clock_gaussian_factor(
        [K.clock_key(u, 0), K.clock_back_key(u, 0)], list(noise.clk_M.T), [b0_s, d0],
        np.diag([max(sensors.clock_bias_init_sd_s, 1e-12) ** 2,
                 max(sensors.clock_drift_init_sd_s_per_s, 1e-13) ** 2]),
        at=[b0_s, back])
    return f, back


def clock_transition_factor(u: int, k: int, noise: GnssNoise, lin: gtsam.Values):
    """``"drift"``: [b_k, d_k] - F [b_{k-1}, d_{k-1}] ~ N(0, Q) on c(u,k-1), d(u,k-1), c(u,k),
    d(u,k), held around their values in ``lin``."""
    keys4 = [K.clock_key(u, k - 1), K.clock_back_key(u, k - 1), K.clock_key(u, k),
             K.clock_back_key(u, k)]
    blocks = list(-noise.clk_FM.T) + list(noise.clk_M.T)
    return model.clock_gaussian_factor(keys4, blocks, np.zeros(2), noise.clk_Q, at=lin)


def clock_difference_factor(u: int, k: int, noise: GnssNoise, sensors: GraphSensorSettings,
                            lin: gtsam.Values):
    """``"second-difference"``: c_1 - c_0 ~ N(0, (max(sd_d0, 1e-12) T)^2) at k = 1, else
    c_k - 2 c_{k-1} + c_{k-2} ~ N(0, clk2_sd_s^2) (:func:`.model.linear_clock_factor`)."""
    if k == 1:
        return model.linear_clock_factor(
            [K.clock_key(u, 0), K.clock_key(u, 1)], [-1.0, 1.0],
            max(sensors.clock_drift_init_sd_s_per_s, 1e-12) * noise.kf_dt_s, lin)
    return model.linear_clock_factor(
        [K.clock_key(u, k - 2), K.clock_key(u, k - 1), K.clock_key(u, k)], [1.0, -2.0, 1.0],
        noise.clk2_sd_s, lin)
