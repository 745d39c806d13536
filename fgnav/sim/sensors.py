"""Sensor error models: strapdown IMU (thesis Table 4.1), GNSS constellation, pseudoranges and
rates with a two-state receiver clock, and UWB two-way ranges with clock drift and NLOS episodes.

Every function takes its random draws from an explicit ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from fgnav import geodesy
from fgnav.constants import C_M_PER_S, GPS_INCLINATION_RAD, GPS_ORBIT_RADIUS_M, OMEGA_IE_RAD_PER_S
from fgnav.constants import WGS84_GM_M3_PER_S2 as GM
from fgnav.scenario import GnssConfig, ImuConfig, ScenarioError, UwbConfig

__all__ = [
    "gauss_markov",
    "imu_errors",
    "walker_constellation",
    "select_visible",
    "clock_states",
    "nlos_episodes",
    "ImuErrors",
]


# ---- IMU -------------------------------------------------------------------------------------


def gauss_markov(n: int, sd: float, tau_s: float, dt_s: float, rng, shape=()) -> np.ndarray:
    """First-order Gauss-Markov samples, stationary from the first sample.

    x_{k+1} = phi x_k + w_k, phi = exp(-dt/tau), var(w) = sd^2 (1 - phi^2) (exact discretisation
    of dx/dt = -x/tau + w(t) with steady-state variance sd^2).

    Returns
    -------
    x : ndarray, shape (n,) + shape
    """
    phi = np.exp(-dt_s / tau_s)
    w = rng.standard_normal((n,) + tuple(shape)) * sd * np.sqrt(1.0 - phi**2)
    x0 = rng.standard_normal(tuple(shape)) * sd
    w[0] = x0
    # lfilter runs the AR(1) recursion along axis 0 in C.
    return lfilter([1.0], [1.0, -phi], w, axis=0)


@dataclass(frozen=True)
class ImuErrors:
    """Error series of one IMU, each (K, 3) in SI units."""

    gyro_bias: np.ndarray  # constant + Markov [rad/s]
    gyro_noise: np.ndarray  # white (angle random walk) [rad/s]
    accel_bias: np.ndarray  # Markov [m/s^2]
    accel_noise: np.ndarray  # white (velocity random walk) [m/s^2]


def imu_errors(cfg: ImuConfig, n: int, rng: np.random.Generator) -> ImuErrors:
    """Draw the error series of one IMU over ``n`` samples (thesis Table 4.1; docs/design.md D3).

    * gyro constant drift: N(0, sd^2) per axis, constant over the run;
    * gyro first-order Markov drift with the stated steady-state sd and correlation time;
    * gyro angle random walk: white rate noise of sd ARW / sqrt(dt) on each mean-rate sample;
    * accelerometer first-order Markov bias (0.01 g, 1800 s);
    * accelerometer velocity random walk: white noise of sd VRW / sqrt(dt).
    """
    dt = cfg.dt_s
    if cfg.noise_free:
        z = np.zeros((n, 3))
        return ImuErrors(z, z, z, z)
    const = rng.standard_normal(3) * cfg.gyro_bias_sd_rad_s
    g_markov = gauss_markov(n, cfg.gyro_markov_sd_rad_s, cfg.gyro_markov_tau_s, dt, rng, (3,))
    a_markov = gauss_markov(n, cfg.accel_markov_sd_m_s2, cfg.accel_markov_tau_s, dt, rng, (3,))
    g_white = rng.standard_normal((n, 3)) * (cfg.gyro_arw_rpsd / np.sqrt(dt))
    a_white = rng.standard_normal((n, 3)) * (cfg.accel_vrw_rpsd / np.sqrt(dt))
    return ImuErrors(const + g_markov, g_white, a_markov, a_white)


# ---- GNSS ------------------------------------------------------------------------------------


def walker_constellation(cfg: GnssConfig, t_s, epoch_offset_s: float):
    """ECEF positions and velocities of a Walker delta constellation T/P/F at GPS altitude.

    Circular orbits, radius 26 559.7 km, inclination 55 deg; plane j has right ascension
    2 pi j / P, satellite k of plane j argument of latitude 2 pi k / (T/P) + 2 pi F j / T.

    Parameters
    ----------
    t_s : ndarray, shape (N,) or (N, S)
        Times [s], shared by all satellites or one per satellite; ``epoch_offset_s`` is added
        (it rotates the geometry between seeds).

    Returns
    -------
    r_e, v_e : ndarray, shape (N, S, 3)
        ECEF position [m] and velocity w.r.t. ECEF [m/s].
    """
    P, Sp, F = cfg.planes, cfg.sats_per_plane, cfg.phasing
    T = P * Sp
    a = GPS_ORBIT_RADIUS_M
    n_mot = np.sqrt(GM / a**3)
    j = np.repeat(np.arange(P), Sp)
    k = np.tile(np.arange(Sp), P)
    raan = 2 * np.pi * j / P
    u0 = 2 * np.pi * k / Sp + 2 * np.pi * F * j / T
    t = np.asarray(t_s, dtype=float)
    t = (t[:, None] if t.ndim == 1 else t) + epoch_offset_s
    u = u0[None] + n_mot * t
    ci, si = np.cos(GPS_INCLINATION_RAD), np.sin(GPS_INCLINATION_RAD)
    # Orbit-plane coordinates -> ECI (rotate by inclination, then RAAN).
    xo, yo = a * np.cos(u), a * np.sin(u)
    vxo, vyo = -a * n_mot * np.sin(u), a * n_mot * np.cos(u)
    cO, sO = np.cos(raan)[None], np.sin(raan)[None]

    def to_eci(x, y):
        return np.stack([cO * x - sO * ci * y, sO * x + cO * ci * y, si * y], axis=-1)

    r_i = to_eci(xo, yo)
    v_i = to_eci(vxo, vyo)
    # ECI -> ECEF: rotate by -omega_ie t about z; v_e = R (v_i - omega x r_i).
    th = OMEGA_IE_RAD_PER_S * t
    c, s = np.cos(th), np.sin(th)
    om = np.array([0.0, 0.0, OMEGA_IE_RAD_PER_S])
    dv = v_i - np.cross(om, r_i)

    def rot(vec):
        return np.stack(
            [c * vec[..., 0] + s * vec[..., 1], -s * vec[..., 0] + c * vec[..., 1], vec[..., 2]],
            axis=-1,
        )

    return rot(r_i), rot(dv)


def transmit_corrected(sat_fn, t_rx_s, r_rx_e):
    """Satellite positions at transmit time, rotated into the ECEF frame of reception.

    Iterates tau = |r_sat(t - tau) - r_rx| / c three times (converges to < 1 um), then applies
    the Sagnac rotation by omega_ie tau (what a receiver front end hands to the navigation
    filter; docs/design.md#pseudoranges-rates-and-receiver-clock).

    Parameters
    ----------
    sat_fn : callable t (N,) or (N, S) -> (r_e (N, S, 3), v_e (N, S, 3))
    t_rx_s : ndarray, shape (N,)
    r_rx_e : ndarray, shape (N, 3)
        Reference receiver position (the host; the swarm spans < 1 km, so the correction differs
        by < 1e-5 m between UAVs, and pseudoranges are generated against these exact positions).
    """
    S = sat_fn(t_rx_s[:1])[0].shape[1]
    tau = np.full((t_rx_s.size, S), 0.07)
    for _ in range(3):
        r, v = sat_fn(t_rx_s[:, None] - tau)
        tau = np.linalg.norm(r - r_rx_e[:, None, :], axis=-1) / C_M_PER_S
    th = OMEGA_IE_RAD_PER_S * tau
    c, s = np.cos(th), np.sin(th)

    def rot(vec):
        return np.stack(
            [c * vec[..., 0] + s * vec[..., 1], -s * vec[..., 0] + c * vec[..., 1], vec[..., 2]],
            axis=-1,
        )

    return rot(r), rot(v)


def elevations(sat_e, r_rx_e):
    """Elevation angles [rad] of satellites (N, S, 3) seen from receiver positions (N, 3)."""
    lla = geodesy.ecef_to_lla(r_rx_e)
    up = geodesy.R_en_from_lla(lla)[..., :, 2]  # (N, 3)
    los = sat_e - r_rx_e[:, None, :]
    los /= np.linalg.norm(los, axis=-1, keepdims=True)
    return np.arcsin(np.clip(np.einsum("nsk,nk->ns", los, up), -1.0, 1.0))


def _geometry_score(u_los) -> float:
    """log det(H^T H + eps I) of pseudorange rows H = [-u^T, 1]: larger is better geometry.

    The small ridge (1e-2) keeps the score finite for fewer than 4 satellites, where it then
    rewards satellites spread in azimuth and elevation.
    """
    H = np.hstack([-u_los, np.ones((u_los.shape[0], 1))])
    return float(np.linalg.slogdet(H.T @ H + 1e-2 * np.eye(4))[1])


def select_visible(elev_rad, n_visible: int, mask_rad: float, key: str, los=None) -> np.ndarray:
    """Stable visible-set selection (documented rule).

    At the first epoch the set is built greedily: each pick adds the satellite above the mask
    that best improves the geometry score (log det of H^T H for rows [-u^T, 1], ridge 1e-2).
    At each later epoch every selected satellite still above the mask is kept, and each one
    that set is replaced by the unselected satellite above the mask that gives the best score
    with the kept ones. The set changes only when a satellite sets. Without ``los`` the score
    is replaced by the elevation (highest first).

    Parameters
    ----------
    elev_rad : ndarray, shape (E, S)
    n_visible : int
    key : str
        Scenario key named in the error when the sky has too few satellites.
    los : ndarray, shape (E, S, 3), optional
        Unit line-of-sight vectors receiver -> satellite.

    Returns
    -------
    visible : ndarray of bool, shape (E, S), exactly ``n_visible`` True per epoch.
    """
    E, S = elev_rad.shape
    vis = np.zeros((E, S), dtype=bool)
    if n_visible == 0:
        return vis
    current: list[int] = []
    for e in range(E):
        up = elev_rad[e] >= mask_rad
        current = [s for s in current if up[s]]
        while len(current) < n_visible:
            cand = [s for s in np.argsort(-elev_rad[e]) if up[s] and s not in current]
            if not cand:
                raise ScenarioError(
                    key,
                    f"{n_visible} satellites requested but only {len(current)} are"
                    f" above the elevation mask at epoch {e}; use a larger constellation",
                )
            if los is None:
                best = int(cand[0])
            else:
                scores = [_geometry_score(los[e, current + [c]]) for c in cand]
                best = int(cand[int(np.argmax(scores))])
            current.append(best)
        vis[e, current] = True
    return vis


def clock_states(cfg: GnssConfig, n_uavs: int, n_epochs: int, dt_s: float, rng):
    """Receiver clock bias [s] and drift [s/s], two-state random walk, shape (U, E) each.

    Exact discretisation (Brown & Hwang 2012, eq. 9.3.x): with S_f = h0/2 and
    S_g = 2 pi^2 h_-2, Q = [[S_f dt + S_g dt^3/3, S_g dt^2/2], [S_g dt^2/2, S_g dt]].
    """
    Sf, Sg = cfg.clock_bias_rpsd**2, cfg.clock_drift_rpsd**2
    Q = np.array([[Sf * dt_s + Sg * dt_s**3 / 3, Sg * dt_s**2 / 2], [Sg * dt_s**2 / 2, Sg * dt_s]])
    L = np.linalg.cholesky(Q + np.eye(2) * 1e-40)
    w = rng.standard_normal((n_uavs, n_epochs, 2)) @ L.T
    b = np.empty((n_uavs, n_epochs))
    d = np.empty((n_uavs, n_epochs))
    b[:, 0] = rng.standard_normal(n_uavs) * cfg.clock_bias_init_sd_s
    d[:, 0] = rng.standard_normal(n_uavs) * cfg.clock_drift_init_sd
    for e in range(1, n_epochs):
        b[:, e] = b[:, e - 1] + d[:, e - 1] * dt_s + w[:, e, 0]
        d[:, e] = d[:, e - 1] + w[:, e, 1]
    return b, d


# ---- UWB -------------------------------------------------------------------------------------


def nlos_episodes(cfg: UwbConfig, t_s: np.ndarray, n_links: int, rng):
    """NLOS mask and error of every link (thesis sec. 7.1; docs/design.md, "UWB ranges").

    Episodes follow each other separated by LOS gaps drawn from ``nlos_gap_s`` (the run starts
    with a gap). An episode picks ``m`` distinct links (``m`` uniform on the inclusive
    ``nlos_links`` range); each is NLOS from the episode start for a duration drawn from
    ``nlos_duration_s``, with a positive error uniform on ``nlos_error_m``, drawn per sample or
    once per event (``nlos_error_per``). The episode ends when its longest event ends.

    Returns
    -------
    mask : ndarray of bool, shape (W, M)
    err_m : ndarray, shape (W, M), 0 where LOS.
    starts : list of (t_start, links) per episode, for tests and plots.
    """
    M = t_s.size
    mask = np.zeros((n_links, M), dtype=bool)
    err = np.zeros((n_links, M))
    starts = []
    lo_n, hi_n = cfg.nlos_links
    if hi_n == 0 or M == 0:
        return mask, err, starts
    T = t_s[-1]
    t = rng.uniform(*cfg.nlos_gap_s)
    while t < T:
        m = int(rng.integers(lo_n, hi_n + 1))
        links = np.sort(rng.choice(n_links, size=m, replace=False))
        durations = rng.uniform(*cfg.nlos_duration_s, size=m)
        starts.append((float(t), links))
        for link, dur in zip(links, durations, strict=True):
            sel = (t_s >= t) & (t_s < t + dur)
            mask[link, sel] = True
            if cfg.nlos_error_per == "event":
                err[link, sel] = rng.uniform(*cfg.nlos_error_m)
            else:
                err[link, sel] = rng.uniform(*cfg.nlos_error_m, size=int(sel.sum()))
        t = t + (durations.max() if m else 0.0) + rng.uniform(*cfg.nlos_gap_s)
    return mask, err, starts
