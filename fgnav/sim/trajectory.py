"""Truth trajectories of the swarm: a smooth host path and a slowly deforming 3D formation.

The host flies a figure-eight in the tangent plane at the scenario origin, with a time warp that
modulates its speed and a two-tone altitude profile; wingmen keep offsets (resolved in the
tangent frame) that drift slowly around a base formation. Everything is a finite sum of
sinusoids, so positions, velocities and accelerations are evaluated in closed form and the path
is C-infinity (continuous acceleration and jerk).

Attitude is that of a coordinated flyer: the body forward axis along the velocity, banked so
that the body up axis leans into the horizontal acceleration. Body frame: right-forward-up.

The ideal IMU readings follow from :func:`fgnav.ins.inverse` on these samples.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import combinations

import numpy as np

from fgnav import geodesy
from fgnav.constants import DEG
from fgnav.scenario import Scenario, ScenarioError

__all__ = ["SwarmPath", "make_swarm_path", "sample_truth", "truth_from_tangent", "Truth"]

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class _Sines:
    """sum_j amp[j] * sin(freq[j] * s + phase[j]) per axis; arrays of shape (3, J)."""

    amp: np.ndarray
    freq: np.ndarray
    phase: np.ndarray

    def eval(self, s):
        """Value and first two derivatives w.r.t. ``s``, each shape (len(s), 3)."""
        arg = self.freq[None] * s[:, None, None] + self.phase[None]
        sn, cs = np.sin(arg), np.cos(arg)
        p = (self.amp[None] * sn).sum(-1)
        dp = (self.amp[None] * self.freq[None] * cs).sum(-1)
        ddp = -(self.amp[None] * self.freq[None] ** 2 * sn).sum(-1)
        return p, dp, ddp


@dataclass(frozen=True)
class SwarmPath:
    """Closed-form swarm path; positions in the tangent ENU frame at ``origin_lla`` [m].

    Wingman ``i`` sits at ``host + L(t) @ offsets_base[i]`` where the formation map
    ``L(t) = Rz(psi(t)) diag(s(t), s(t), s(t) z(t))`` slowly rotates the formation about the
    vertical (psi), breathes (s) and stretches it vertically (z). ``L`` is linear with positive
    determinant, so a tetrahedron host + 3 wingmen never flattens: the shape changes, the
    non-coplanarity of the base formation is kept (its margin is checked over the run).
    """

    origin_lla: np.ndarray
    host: _Sines
    warp_amp: float
    warp_freq: float
    warp_phase: float
    offsets_base: np.ndarray  # (W, 3) [m]
    formation: _Sines  # rows: psi [rad], s - 1, z - 1

    @property
    def n_wingmen(self) -> int:
        return len(self.offsets_base)

    def formation_map(self, t):
        """L(t) and its first two time derivatives, each shape (N, 3, 3)."""
        (psi, s1, z1), (dpsi, ds, dz), (ddpsi, dds, ddz) = (
            x.T for x in self.formation.eval(np.atleast_1d(np.asarray(t, dtype=float)))
        )
        s, z = 1.0 + s1, 1.0 + z1
        c, sn = np.cos(psi), np.sin(psi)
        N = psi.size
        Rz = np.zeros((N, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -sn, sn, c, 1.0
        K = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # dRz/dpsi = Rz K
        RK = Rz @ K
        RKK = RK @ K
        sz = s * z
        dsz = ds * z + s * dz
        ddsz = dds * z + 2.0 * ds * dz + s * ddz

        def diag(a, b):
            D = np.zeros((N, 3, 3))
            D[:, 0, 0] = a
            D[:, 1, 1] = a
            D[:, 2, 2] = b
            return D

        D, dD, ddD = diag(s, sz), diag(ds, dsz), diag(dds, ddsz)
        dR = dpsi[:, None, None] * RK
        ddR = ddpsi[:, None, None] * RK + (dpsi**2)[:, None, None] * RKK
        L = Rz @ D
        dL = dR @ D + Rz @ dD
        ddL = ddR @ D + 2.0 * dR @ dD + Rz @ ddD
        return L, dL, ddL

    def tangent_state(self, t):
        """Tangent-frame position, velocity and acceleration of every UAV.

        Parameters
        ----------
        t : ndarray, shape (N,)
            Times [s].

        Returns
        -------
        p, v, a : ndarray, shape (U, N, 3)
            Position [m], velocity [m/s], acceleration [m/s^2] in the tangent ENU frame.
        """
        t = np.asarray(t, dtype=float)
        # Time warp tau(t) = t + (m / W) sin(W t + phi): speed scales with tau' in [1 - m, 1 + m].
        arg = self.warp_freq * t + self.warp_phase
        tau = t + self.warp_amp / self.warp_freq * np.sin(arg)
        dtau = 1.0 + self.warp_amp * np.cos(arg)
        ddtau = -self.warp_amp * self.warp_freq * np.sin(arg)
        hp, hdp, hddp = self.host.eval(tau)
        hv = hdp * dtau[:, None]
        ha = hddp * dtau[:, None] ** 2 + hdp * ddtau[:, None]
        L, dL, ddL = self.formation_map(t)
        b = self.offsets_base
        p = np.concatenate([hp[None], hp[None] + np.einsum("nij,wj->wni", L, b)])
        v = np.concatenate([hv[None], hv[None] + np.einsum("nij,wj->wni", dL, b)])
        a = np.concatenate([ha[None], ha[None] + np.einsum("nij,wj->wni", ddL, b)])
        return p, v, a

    def subset(self, wingmen) -> SwarmPath:
        """The same path with only the listed wingmen (0-based wingman indices)."""
        return replace(self, offsets_base=self.offsets_base[np.asarray(wingmen, dtype=int)])


def min_volume_ratio(d):
    """Smallest |det(e_i, e_j, e_k)| over wingman triples, e = unit vectors host -> wingman.

    0 means some triple is coplanar with the host (its 3-subset trilateration is singular),
    1 means three orthogonal directions.

    Parameters
    ----------
    d : ndarray, shape (..., W, 3)
        Wingman offsets from the host [m].

    Returns
    -------
    ndarray, shape (...)
    """
    W = d.shape[-2]
    if W < 3:
        return np.ones(d.shape[:-2])
    tri = np.array(list(combinations(range(W), 3)))
    e = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.abs(np.linalg.det(e[..., tri, :])).min(-1)


def make_swarm_path(scenario: Scenario, rng: np.random.Generator) -> SwarmPath:
    """Draw the host path and the formation of ``scenario`` with ``rng``.

    The base formation puts wingman ``i`` at a distance drawn from ``swarm.distance_m``, an
    azimuth spread evenly around the host (+/- 0.3 slot jitter) and an elevation of alternating
    sign with magnitude drawn from ``swarm.elevation_deg``. It is redrawn (up to 2000 times)
    until every host+3-wingman tetrahedron keeps a normalised volume of at least
    ``swarm.min_volume_ratio`` over the whole run (docs/design.md D13: no wingman triple coplanar
    with the host).
    """
    tr, sw = scenario.trajectory, scenario.swarm
    w = TWO_PI / tr.lap_s
    A = tr.size_m
    beta = rng.uniform(0.0, TWO_PI)  # orientation of the figure-eight
    c, s = np.cos(beta), np.sin(beta)
    # Figure-eight x = A sin(w s), y = A/2 sin(2 w s), rotated by beta, plus a slow wobble.
    wob = 0.15 * A
    wob_f = w / rng.uniform(5.0, 9.0)
    amp = np.zeros((3, 3))
    freq = np.ones((3, 3))
    phase = np.zeros((3, 3))
    ph_w = rng.uniform(0.0, TWO_PI, 2)
    amp[0] = [A * c, -0.5 * A * s, wob]
    freq[0] = [w, 2 * w, wob_f]
    phase[0] = [0.0, 0.0, ph_w[0]]
    amp[1] = [A * s, 0.5 * A * c, wob]
    freq[1] = [w, 2 * w, wob_f]
    phase[1] = [0.0, 0.0, ph_w[1]]
    wz = TWO_PI / tr.climb_period_s
    amp[2, :2] = [tr.climb_m, 0.35 * tr.climb_m]
    freq[2, :2] = [wz, 2.7 * wz]
    phase[2, :2] = rng.uniform(0.0, TWO_PI, 2)
    host = _Sines(amp, freq, phase)
    warp_freq = TWO_PI / rng.uniform(0.6 * tr.lap_s, 1.4 * tr.lap_s)
    warp_phase = rng.uniform(0.0, TWO_PI)

    W = sw.wingmen
    # Formation map: rotation psi, breathing s - 1, vertical stretch z - 1.
    form = _Sines(
        np.array([[sw.rotation_deg * DEG], [sw.breathing], [sw.vertical_stretch]]),
        TWO_PI / rng.uniform(*sw.shape_period_s, (3, 1)),
        rng.uniform(0.0, TWO_PI, (3, 1)),
    )
    draft = SwarmPath(
        origin_lla=np.asarray(scenario.origin.lla, dtype=float),
        host=host,
        warp_amp=tr.speed_modulation,
        warp_freq=warp_freq,
        warp_phase=warp_phase,
        offsets_base=np.zeros((W, 3)),
        formation=form,
    )
    L_check = draft.formation_map(np.linspace(0.0, scenario.duration_s, 200))[0]
    el_lo, el_hi = (x * DEG for x in sw.elevation_deg)
    for _attempt in range(2000):
        az = (np.arange(W) + rng.uniform(-0.3, 0.3, W)) * TWO_PI / W + rng.uniform(0, TWO_PI)
        dist = rng.uniform(*sw.distance_m, W)
        el = rng.permutation(rng.uniform(el_lo, el_hi, W) * np.where(np.arange(W) % 2, 1.0, -1.0))
        base = dist[:, None] * np.stack(
            [np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=-1
        )
        if min_volume_ratio(base) < sw.min_volume_ratio:
            continue
        if min_volume_ratio(np.einsum("nij,wj->nwi", L_check, base)).min() >= sw.min_volume_ratio:
            break
    else:
        raise ScenarioError(
            "swarm.min_volume_ratio",
            f"no formation of {W} wingmen keeps every host+3-wingman volume ratio >= "
            f"{sw.min_volume_ratio} (2000 draws): lower it or widen swarm.elevation_deg",
        )
    return replace(draft, offsets_base=base)


@dataclass(frozen=True)
class Truth:
    """Sampled truth of all UAVs (U, N, ...) at times ``t`` (N,)."""

    t: np.ndarray
    lla: np.ndarray  # (U, N, 3)
    ecef: np.ndarray  # (U, N, 3)
    vel_n: np.ndarray  # (U, N, 3) local ENU at each UAV
    C_nb: np.ndarray  # (U, N, 3, 3)


def attitude_from_motion(v_n, a_n, g_m_s2):
    """Coordinated-flight attitude body(RFU) -> ENU from velocity and acceleration.

    Parameters
    ----------
    v_n, a_n : ndarray, shape (N, 3)
        Velocity [m/s] and acceleration [m/s^2] in local ENU.
    g_m_s2 : ndarray, shape (N,)
        Gravity magnitude [m/s^2].

    Returns
    -------
    C_nb : ndarray, shape (N, 3, 3)
        Columns: body right, forward, up axes in ENU. Forward is along the velocity; the bank
        angle phi = atan2(a_lateral, g + a_up) tilts the up axis into the turn.
    """
    up = np.array([0.0, 0.0, 1.0])
    fwd = v_n / np.linalg.norm(v_n, axis=-1, keepdims=True)
    right0 = np.cross(fwd, up)
    right0 /= np.linalg.norm(right0, axis=-1, keepdims=True)
    up0 = np.cross(right0, fwd)
    a_lat = np.einsum("ij,ij->i", a_n, right0)
    a_up = np.einsum("ij,ij->i", a_n, up0)
    phi = np.arctan2(a_lat, g_m_s2 + a_up)
    cp, sp = np.cos(phi)[:, None], np.sin(phi)[:, None]
    right = cp * right0 - sp * up0
    upb = sp * right0 + cp * up0
    return np.stack([right, fwd, upb], axis=-1)


def sample_truth(path: SwarmPath, t, uavs=None) -> Truth:
    """Sample truth at times ``t`` (N,): geodetic/ECEF position, ENU velocity at the UAV, and
    attitude. The tangent-frame path is mapped exactly onto the WGS84 earth.

    ``uavs`` (optional list of UAV indices) limits the conversion to those UAVs; the closed-form
    path is still evaluated once for the whole swarm.
    """
    t = np.asarray(t, dtype=float)
    p, v, a = path.tangent_state(t)
    if uavs is not None:
        p, v, a = p[uavs], v[uavs], a[uavs]
    return truth_from_tangent(path.origin_lla, t, p, v, a)


def truth_from_tangent(origin_lla, t, p, v, a) -> Truth:
    """Truth from tangent-frame position, velocity and acceleration (U, N, 3) at ``origin_lla``."""
    R_e_t = geodesy.R_en_from_lla(origin_lla)  # tangent ENU -> ECEF
    ecef = geodesy.enu_to_ecef(p, origin_lla)
    lla = geodesy.ecef_to_lla(ecef)
    R_ne = np.swapaxes(geodesy.R_en_from_lla(lla), -1, -2)  # ECEF -> local ENU, (U, N, 3, 3)
    R_nt = R_ne @ R_e_t
    vel_n = np.einsum("unij,unj->uni", R_nt, v)
    acc_n = np.einsum("unij,unj->uni", R_nt, a)
    g = geodesy.normal_gravity(lla[..., 0], lla[..., 2])
    C = np.empty(vel_n.shape[:2] + (3, 3))
    for u in range(vel_n.shape[0]):
        C[u] = attitude_from_motion(vel_n[u], acc_n[u], g[u])
    return Truth(t=t, lla=lla, ecef=ecef, vel_n=vel_n, C_nb=C)
