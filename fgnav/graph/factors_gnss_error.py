"""Per-satellite pseudorange-correction variables (``GraphConfig.gnss_error_states``).

The pseudorange of satellite ``s`` at keyframe ``k`` is modelled as

    rho = |r_sat - r_ant| + c dt_u - g(s,k) + n,   n ~ N(0, gnss_white_sd_m^2)

with ``g(s,k)`` = :func:`fgnav.graph.keys.gnss_error_key` a double [m], minus the satellite's
correlated error (a correction, in the sign convention of gtsam's
``DifferentialPseudorangeFactorArm``, whose residual is exactly this), one variable per
satellite and keyframe shared by every UAV of the graph (in the swarm graph the common part
of the swarm's errors; in the host-centric graph the host's). Each satellite's corrections
form a first-order Gauss-Markov chain (Brown & Hwang 2012, sec. 4.2.1):

    g(s,k0) ~ N(0, sd^2) at the start of a chain,
    g(s,k) - phi^n g(s,k') ~ N(0, sd^2 (1 - phi^(2n))),  phi = exp(-T / tau)

between the GNSS keyframes k' < k at which the satellite is tracked, n GNSS-epoch intervals T
apart (n = 1 while it is tracked; n > 1 bridges the epochs it was not tracked, as long as
g(s,k') is still a variable of the back-end; otherwise a new chain starts). The chain
factors are linear (``LinearContainerFactor`` of a ``JacobianFactor``,
:func:`.model.linear_clock_factor`), so no Python callback runs in the solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fgnav.graph import keys as K
from fgnav.graph import model

__all__ = ["GnssErrorModel", "gnss_error_model", "pseudorange_factor", "chain_start_prior",
           "chain_link", "error_information", "carried_information", "information_factor"]


@dataclass(frozen=True)
class GnssErrorModel:
    """Noise constants of the correction chains for one GNSS-epoch interval.

    Attributes
    ----------
    sd_m : float
        Steady-state 1-sigma of a correction [m] (floored at 1 mm).
    phi : float
        Transition factor exp(-T / tau) over the GNSS-epoch interval T.
    step_sd_m : float
        1-sigma of a chain link's process noise sd sqrt(1 - phi^2) [m] (floored at 1 um).
    white_noise : gtsam noise model
        The pseudorange factors' 1-sigma [m].
    """

    sd_m: float
    phi: float
    step_sd_m: float
    white_noise: object


def gnss_error_model(sd_m: float, tau_s: float, white_sd_m: float,
                     epoch_dt_s: float) -> GnssErrorModel:
    """The chains' constants: steady-state 1-sigma ``sd_m`` [m]
    (:meth:`fgnav.config.GnssErrorStateKeys.correlated_sd_m`), correlation time ``tau_s`` [s]
    (inf: a random constant), white 1-sigma ``white_sd_m`` [m], GNSS-epoch interval
    ``epoch_dt_s`` [s]."""
    sd = max(sd_m, 1e-3)
    phi = 0.0 if epoch_dt_s / tau_s > 700.0 else math.exp(-epoch_dt_s / tau_s)
    return GnssErrorModel(
        sd_m=sd, phi=phi, step_sd_m=max(sd * math.sqrt(1.0 - phi * phi), 1e-6),
        white_noise=gtsam.noiseModel.Isotropic.Sigma(1, max(white_sd_m, 1e-3)))


def pseudorange_factor(pose_key: int, clock_key: int, sat: int, k: int, meas_m: float,
                       r_sat_e_m, lever_b_m, ecef_T_nav: gtsam.Pose3, em: GnssErrorModel):
    """``DifferentialPseudorangeFactorArm`` on x, c (receiver clock [s]) and g(sat, k):
    residual |r_sat - (ecef_T_nav * x) * lever| + c dt_u - g - meas [m]."""
    return gtsam.DifferentialPseudorangeFactorArm(pose_key, clock_key, K.gnss_error_key(sat, k),
                                                  meas_m, r_sat_e_m, lever_b_m, ecef_T_nav,
                                                  0.0, em.white_noise)


def chain_start_prior(sat: int, k: int, em: GnssErrorModel):
    """g(sat, k) ~ N(0, sd_m^2): a chain's first variable."""
    return gtsam.PriorFactorDouble(K.gnss_error_key(sat, k), 0.0,
                                   gtsam.noiseModel.Isotropic.Sigma(1, em.sd_m))


def chain_link(sat: int, k_prev: int, k: int, em: GnssErrorModel, lin: gtsam.Values,
               n_epochs: int = 1):
    """g(sat, k) - phi^n g(sat, k_prev) ~ N(0, sd_m^2 (1 - phi^(2n))) over ``n_epochs`` = n
    GNSS-epoch intervals (n = 1: ``step_sd_m``), held around ``lin`` (linear); the process
    noise sd is floored at 1 um."""
    if n_epochs < 1:
        raise ValueError(f"n_epochs must be >= 1, got {n_epochs}")
    phi, sd = em.phi, em.step_sd_m
    if n_epochs > 1:
        phi = em.phi**n_epochs
        sd = max(em.sd_m * math.sqrt(1.0 - phi * phi), 1e-6)
    return model.linear_clock_factor([K.gnss_error_key(sat, k_prev), K.gnss_error_key(sat, k)],
                                     [-phi, 1.0], sd, lin)


def error_information(err_m, cov_m2, prev_err_m, prev_cov_m2, sd_m: float, phi: float):
    """What a filter learnt about its satellites' correlated errors e between two epochs:
    the information increment ``(Y, y)`` of its marginal on e, for a factor on e of cost
    ``e^T Y e / 2 - y^T e``.

    ``err_m`` (n,), ``cov_m2`` (n, n): the filter's estimate and covariance of e now;
    ``prev_err_m``, ``prev_cov_m2``: at its previous epoch (None: its start, N(0, sd^2 I));
    ``sd_m`` [m], ``phi`` = exp(-dt / tau): its Gauss-Markov model of e over the interval.
    The filter's prediction of e is that model alone (e is independent of its other states
    between updates), P^- = phi^2 P_prev + (1 - phi^2) sd^2 I, so
    Y = P^-1 - (P^-)^-1 >= 0 and y = P^-1 e_hat - (P^-)^-1 phi e_hat_prev: exactly the
    information its updates added. A chain with the same model that receives every increment
    has the filter's marginal on e at each epoch (its forward pass is the filter's).
    """
    I_now = np.linalg.inv(0.5 * (cov_m2 + cov_m2.T))
    I_pred, i_pred = _predicted_information(len(err_m), prev_err_m, prev_cov_m2, sd_m, phi)
    return I_now - I_pred, I_now @ err_m - i_pred


def carried_information(n: int, prev_err_m, prev_cov_m2, sd_m: float, phi: float):
    """What the filter knew of the errors before the epoch of :func:`error_information`, beyond
    its start N(0, sd^2 I): ``(Y, y)`` of (P^-)^-1 - I / sd^2 (zero without a previous
    epoch). With it a chain that starts anew at that epoch receives the filter's marginal."""
    I_pred, i_pred = _predicted_information(n, prev_err_m, prev_cov_m2, sd_m, phi)
    return I_pred - np.eye(n) / sd_m**2, i_pred


def _predicted_information(n, prev_err_m, prev_cov_m2, sd_m, phi):
    """Information matrix and vector of the filter's prediction N(phi e_prev, P^-)."""
    if prev_cov_m2 is None:
        return np.eye(n) / sd_m**2, np.zeros(n)
    P_pred = phi**2 * prev_cov_m2 + (1.0 - phi**2) * sd_m**2 * np.eye(n)
    I_pred = np.linalg.inv(0.5 * (P_pred + P_pred.T))
    return I_pred, I_pred @ (phi * np.asarray(prev_err_m))


def information_factor(g_keys, Y, y, rel_floor: float = 1e-9):
    """A linear factor on the corrections g = -e (``g_keys``) with the information ``(Y, y)``
    on e of :func:`error_information`: cost g^T Y g / 2 + y^T g, as whitened rows
    sqrt(lambda) u^T over the eigenvectors u of Y with lambda > ``rel_floor`` max(lambda)
    (the directions the filter learnt nothing about are left out; a negative round-off
    eigenvalue too). None when no direction is left."""
    lam, U = np.linalg.eigh(0.5 * (Y + Y.T))
    keep = lam > max(rel_floor * float(lam.max(initial=0.0)), 0.0)
    if not keep.any():
        return None
    s, U = np.sqrt(lam[keep]), U[:, keep]
    W = s[:, None] * U.T
    return model.linear_factor([(k, W[:, j : j + 1]) for j, k in enumerate(g_keys)],
                               -(U.T @ y) / s)
