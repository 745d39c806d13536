"""Correlated pseudorange and pseudorange-rate errors (``gnss.error_model = "realistic"``).

The error of the pseudorange of satellite ``s`` at receiver ``u`` and epoch ``k`` is

    e[u,k,s] = sisre[k,s] + m_I(E) iono_z[k,s] + m_T(E) tropo_z[k]
               + sd_MP(E) mp[u,k,s] + n[u,k,s]

* ``sisre``: broadcast orbit and clock error projected on the line of sight (signal-in-space
  range error), one first-order Gauss-Markov (GM) process per satellite, common to the swarm;
* ``iono_z``: residual zenith ionospheric delay after the broadcast (Klobuchar) model, one GM
  process per satellite (its pierce point), common to the swarm, mapped by the single-layer
  obliquity factor m_I(E) = 1 + 16 (0.53 - E/pi)^3 (IS-GPS-200, 20.3.3.5.2.5);
* ``tropo_z``: residual zenith tropospheric delay after a standard model, one GM process for
  the swarm's area, mapped by m_T(E) = 1.001 / sqrt(0.002001 + sin^2 E) (RTCA DO-229,
  A.4.2.4);
* ``mp``: code multipath, a unit-variance GM process per receiver and satellite scaled by
  sd_MP(E) = multipath_sd_m + multipath_low_elev_sd_m exp(-E / multipath_elev_scale_deg)
  (the airborne multipath model of RTCA DO-229, J.2.4, with its constants as defaults);
* ``n``: white receiver noise.

GM processes are stationary from the first sample (:func:`fgnav.sim.sensors.gauss_markov`),
sampled at the GNSS epochs and at one epoch before the first. The pseudorange-rate error is the
exact backward difference of the correlated part over the epoch interval T plus white rate
noise: ``(c[k] - c[k-1]) / T + n_dot``, where c is e without the white noise, with the
elevation of epoch 0 used at epoch -1. Units: metres, metres per second. Sources of the
default magnitudes: ``docs/gnss_errors.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgnav.constants import DEG
from fgnav.scenario import GnssConfig
from fgnav.sim.sensors import gauss_markov

__all__ = ["CommonErrors", "draw_common", "receiver_errors", "iono_mapping", "tropo_mapping",
           "multipath_sd_m", "error_sd", "spec_sd"]

_MIN_ELEV_RAD = 2.0 * DEG
"""Elevations below this are clamped before mapping (only untracked satellites go that low)."""


def iono_mapping(elev_rad: np.ndarray) -> np.ndarray:
    """Single-layer ionospheric obliquity factor F = 1 + 16 (0.53 - E/pi)^3 [-]
    (IS-GPS-200, 20.3.3.5.2.5, E in semicircles); elevation [rad], clamped at 2 deg."""
    e_sc = np.maximum(elev_rad, _MIN_ELEV_RAD) / np.pi
    return 1.0 + 16.0 * (0.53 - e_sc) ** 3


def tropo_mapping(elev_rad: np.ndarray) -> np.ndarray:
    """Tropospheric mapping m(E) = 1.001 / sqrt(0.002001 + sin^2 E) [-] (RTCA DO-229,
    A.4.2.4); elevation [rad], clamped at 2 deg."""
    s = np.sin(np.maximum(elev_rad, _MIN_ELEV_RAD))
    return 1.001 / np.sqrt(0.002001 + s * s)


def multipath_sd_m(cfg: GnssConfig, elev_rad: np.ndarray) -> np.ndarray:
    """Code-multipath 1-sigma [m] at elevation [rad]:
    ``multipath_sd_m + multipath_low_elev_sd_m * exp(-E / multipath_elev_scale_deg)``."""
    e = np.maximum(elev_rad, 0.0)
    return cfg.multipath_sd_m + cfg.multipath_low_elev_sd_m * np.exp(
        -e / (cfg.multipath_elev_scale_deg * DEG))


@dataclass(frozen=True)
class CommonErrors:
    """The swarm-common error processes at epochs -1, 0, ..., E-1 (row 0 is epoch -1).

    Attributes
    ----------
    sisre_m : ndarray (E+1, S)
        Signal-in-space range error per satellite [m].
    iono_zenith_m : ndarray (E+1, S)
        Residual zenith ionospheric delay per satellite [m].
    tropo_zenith_m : ndarray (E+1,)
        Residual zenith tropospheric delay of the area [m].
    """

    sisre_m: np.ndarray
    iono_zenith_m: np.ndarray
    tropo_zenith_m: np.ndarray


def draw_common(cfg: GnssConfig, n_epochs: int, n_sats: int, dt_s: float,
                rng: np.random.Generator) -> CommonErrors:
    """Draw the swarm-common processes of ``n_epochs`` epochs (plus epoch -1) spaced ``dt_s``
    [s] for ``n_sats`` satellites (draw order: SISRE, ionosphere, troposphere)."""
    n = n_epochs + 1
    return CommonErrors(
        sisre_m=gauss_markov(n, cfg.sisre_sd_m, cfg.sisre_tau_s, dt_s, rng, (n_sats,)),
        iono_zenith_m=gauss_markov(n, cfg.iono_zenith_sd_m, cfg.iono_tau_s, dt_s, rng,
                                   (n_sats,)),
        tropo_zenith_m=gauss_markov(n, cfg.tropo_zenith_sd_m, cfg.tropo_tau_s, dt_s, rng),
    )


def receiver_errors(cfg: GnssConfig, common: CommonErrors, elev_rad: np.ndarray, dt_s: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pseudorange [m] and pseudorange-rate [m/s] errors of one receiver, shape (E, S) each.

    Parameters
    ----------
    cfg : GnssConfig
    common : CommonErrors
        The swarm's common processes (:func:`draw_common`), E+1 rows.
    elev_rad : ndarray (E, S)
        Elevation of each satellite at this receiver [rad].
    dt_s : float
        Epoch interval [s].
    rng : numpy.random.Generator
        This receiver's stream (draw order: multipath, code noise, rate noise).
    """
    E, S = elev_rad.shape
    el = np.concatenate([elev_rad[:1], elev_rad], axis=0)  # epoch -1 takes epoch 0's geometry
    mp = gauss_markov(E + 1, 1.0, cfg.multipath_tau_s, dt_s, rng, (S,))
    corr = (common.sisre_m + iono_mapping(el) * common.iono_zenith_m
            + tropo_mapping(el) * common.tropo_zenith_m[:, None] + multipath_sd_m(cfg, el) * mp)
    pr = corr[1:] + rng.standard_normal((E, S)) * cfg.receiver_noise_sd_m
    n_rate = rng.standard_normal((E, S)) * cfg.receiver_rate_noise_sd_mps
    prr = np.diff(corr, axis=0) / dt_s + n_rate
    return pr, prr


def _gm_step_var(sd: float, tau_s: float, dt_s: float) -> float:
    """var(x[k] - x[k-1]) of a stationary GM process: 2 sd^2 (1 - exp(-dt/tau))."""
    return 2.0 * sd * sd * (1.0 - np.exp(-dt_s / tau_s))


def error_sd(cfg: GnssConfig, elev_rad: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Model 1-sigma of the pseudorange error [m] and of the rate error [m/s] at elevation
    [rad] (components independent; the rate's mapping-function change neglected)."""
    mi, mt, smp = iono_mapping(elev_rad), tropo_mapping(elev_rad), multipath_sd_m(cfg, elev_rad)
    var_pr = (cfg.sisre_sd_m**2 + (mi * cfg.iono_zenith_sd_m) ** 2
              + (mt * cfg.tropo_zenith_sd_m) ** 2 + smp**2 + cfg.receiver_noise_sd_m**2)
    var_step = (_gm_step_var(cfg.sisre_sd_m, cfg.sisre_tau_s, dt_s)
                + mi**2 * _gm_step_var(cfg.iono_zenith_sd_m, cfg.iono_tau_s, dt_s)
                + mt**2 * _gm_step_var(cfg.tropo_zenith_sd_m, cfg.tropo_tau_s, dt_s)
                + smp**2 * _gm_step_var(1.0, cfg.multipath_tau_s, dt_s))
    var_prr = var_step / dt_s**2 + cfg.receiver_rate_noise_sd_mps**2
    return np.sqrt(var_pr), np.sqrt(var_prr)


def spec_sd(cfg: GnssConfig, elev_tracked_rad: np.ndarray, dt_s: float) -> tuple[float, float]:
    """The dataset's ``gnss_pr_sd_m`` [m] and ``gnss_prr_sd_mps`` [m/s] for ``"realistic"``:
    the RMS over the tracked measurements (their elevations, any shape) of :func:`error_sd`.
    With no tracked measurement, the value at 90 deg elevation."""
    el = np.asarray(elev_tracked_rad, dtype=float).ravel()
    if el.size == 0:
        el = np.array([np.pi / 2])
    sd_pr, sd_prr = error_sd(cfg, el, dt_s)
    return float(np.sqrt(np.mean(sd_pr**2))), float(np.sqrt(np.mean(sd_prr**2)))
