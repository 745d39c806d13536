"""WGS84 geodesy: radii, normal gravity, earth and transport rates, LLA <-> ECEF <-> ENU.

Conventions (see the package docstring): geodetic coordinates are ``lla = (lat_rad, lon_rad,
h_m)`` on the last axis; ECEF positions ``r_e`` in metres; the local-level navigation frame ``n`` is
East-North-Up; ``R_en`` takes ENU coordinates to ECEF (``v_e = R_en @ v_n``). All functions are
vectorised over leading axes.

References
----------
Groves, P. D. (2013). *Principles of GNSS, Inertial, and Multisensor Integrated Navigation
Systems*, 2nd ed. Artech House. Chapter 2 (eqs. 2.105-2.112 radii and curvilinear <-> ECEF) and
2.133-2.134 (Somigliana gravity with height correction).
"""

from __future__ import annotations

import numpy as np

from fgnav.constants import (
    GAMMA_EQUATOR_M_PER_S2,
    OMEGA_IE_RAD_PER_S,
    SOMIGLIANA_K,
    WGS84_A_M,
    WGS84_E2,
    WGS84_F,
    WGS84_M,
)

__all__ = [
    "radii",
    "lla_to_ecef",
    "ecef_to_lla",
    "R_en_from_lla",
    "ecef_to_enu",
    "enu_to_ecef",
    "jacobian_ecef_wrt_lla",
    "normal_gravity",
    "gravity_n",
    "omega_ie_n",
    "omega_en_n",
    "OMEGA_IE_E",
]

OMEGA_IE_E = np.array([0.0, 0.0, OMEGA_IE_RAD_PER_S])
"""Earth rotation vector resolved in ECEF [rad/s]."""


def radii(lat_rad):
    """Meridian and prime-vertical radii of curvature (Groves eqs. 2.105-2.106).

    Parameters
    ----------
    lat_rad : array_like, shape (...)
        Geodetic latitude [rad].

    Returns
    -------
    R_M_m, R_N_m : ndarray, shape (...)
        Meridian radius R_M (north-south) and prime-vertical radius R_N (east-west) [m].
    """
    s2 = np.sin(lat_rad) ** 2
    w = 1.0 - WGS84_E2 * s2
    R_N_m = WGS84_A_M / np.sqrt(w)
    R_M_m = WGS84_A_M * (1.0 - WGS84_E2) / w**1.5
    return R_M_m, R_N_m


def lla_to_ecef(lla):
    """Geodetic (lat, lon, h) -> ECEF position (Groves eq. 2.112).

    Parameters
    ----------
    lla : array_like, shape (..., 3)
        Latitude [rad], longitude [rad], ellipsoidal height [m].

    Returns
    -------
    r_e_m : ndarray, shape (..., 3)
        ECEF position [m].
    """
    lla = np.asarray(lla, dtype=float)
    lat, lon, h = lla[..., 0], lla[..., 1], lla[..., 2]
    _, R_N = radii(lat)
    cl = np.cos(lat)
    x = (R_N + h) * cl * np.cos(lon)
    y = (R_N + h) * cl * np.sin(lon)
    z = (R_N * (1.0 - WGS84_E2) + h) * np.sin(lat)
    return np.stack([x, y, z], axis=-1)


def ecef_to_lla(r_e_m):
    """ECEF position -> geodetic (lat, lon, h).

    Bowring's initial value followed by two Newton refinements of the latitude, accurate to well
    below 1e-9 m for heights between -10 km and 10 000 km (tested against pymap3d).

    Parameters
    ----------
    r_e_m : array_like, shape (..., 3)
        ECEF position [m].

    Returns
    -------
    lla : ndarray, shape (..., 3)
        Latitude [rad], longitude [rad], ellipsoidal height [m].
    """
    r = np.asarray(r_e_m, dtype=float)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    b = WGS84_A_M * (1.0 - WGS84_F)
    ep2 = WGS84_E2 / (1.0 - WGS84_E2)
    # Bowring (1976) parametric-latitude start: error ~1e-10 rad near the surface.
    theta = np.arctan2(z * WGS84_A_M, p * b)
    lat = np.arctan2(
        z + ep2 * b * np.sin(theta) ** 3, p - WGS84_E2 * WGS84_A_M * np.cos(theta) ** 3
    )
    for _ in range(2):
        _, R_N = radii(lat)
        # Height from the better-conditioned of the two projections (p near 0 at the poles).
        cl, sl = np.cos(lat), np.sin(lat)
        h = p * cl + z * sl - WGS84_A_M * np.sqrt(1.0 - WGS84_E2 * sl**2)
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * R_N / (R_N + h)))
    cl, sl = np.cos(lat), np.sin(lat)
    h = p * cl + z * sl - WGS84_A_M * np.sqrt(1.0 - WGS84_E2 * sl**2)
    return np.stack([lat, lon, h], axis=-1)


def R_en_from_lla(lla):
    """Rotation taking local ENU coordinates to ECEF at the given geodetic point.

    Parameters
    ----------
    lla : array_like, shape (..., 3)
        Only latitude and longitude [rad] are used.

    Returns
    -------
    R_en : ndarray, shape (..., 3, 3)
        Columns are the East, North and Up unit vectors in ECEF.
    """
    lla = np.asarray(lla, dtype=float)
    lat, lon = lla[..., 0], lla[..., 1]
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    zero = np.zeros_like(lat)
    east = np.stack([-so, co, zero], axis=-1)
    north = np.stack([-sl * co, -sl * so, cl], axis=-1)
    up = np.stack([cl * co, cl * so, sl], axis=-1)
    return np.stack([east, north, up], axis=-1)


def ecef_to_enu(r_e_m, lla0):
    """ECEF positions -> ENU coordinates relative to the geodetic origin ``lla0``.

    Parameters
    ----------
    r_e_m : array_like, shape (..., 3)
        ECEF positions [m].
    lla0 : array_like, shape (3,)
        Origin (lat [rad], lon [rad], h [m]).

    Returns
    -------
    r_n_m : ndarray, shape (..., 3)
        East, North, Up [m] in the tangent frame at ``lla0``.
    """
    lla0 = np.asarray(lla0, dtype=float)
    d = np.asarray(r_e_m, dtype=float) - lla_to_ecef(lla0)
    return d @ R_en_from_lla(lla0)


def enu_to_ecef(r_n_m, lla0):
    """ENU coordinates relative to ``lla0`` -> ECEF positions (inverse of :func:`ecef_to_enu`)."""
    lla0 = np.asarray(lla0, dtype=float)
    return np.asarray(r_n_m, dtype=float) @ R_en_from_lla(lla0).T + lla_to_ecef(lla0)


def jacobian_ecef_wrt_lla(lla):
    """Jacobian d r_e / d (lat, lon, h) of :func:`lla_to_ecef`.

    This is the correct form of the conversion that thesis sec. 4.2 prints garbled (it swaps
    sin/cos of latitude and longitude and has f^2 where e^2 belongs; docs/design.md D1). The
    latitude column includes the derivative of R_N with latitude.

    Parameters
    ----------
    lla : array_like, shape (..., 3)
        Latitude [rad], longitude [rad], height [m].

    Returns
    -------
    J : ndarray, shape (..., 3, 3)
        ``J[..., i, j] = d r_e[i] / d lla[j]`` in m/rad (columns 0, 1) and m/m (column 2).
    """
    lla = np.asarray(lla, dtype=float)
    lat, lon, h = lla[..., 0], lla[..., 1], lla[..., 2]
    R_M, R_N = radii(lat)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    # d/dlat of ((R_N + h) cos lat, (R_N(1-e2) + h) sin lat) is
    # (-(R_M + h) sin lat, (R_M + h) cos lat): the dR_N/dlat terms combine into R_M.
    J = np.empty(lat.shape + (3, 3))
    J[..., 0, 0] = -(R_M + h) * sl * co
    J[..., 1, 0] = -(R_M + h) * sl * so
    J[..., 2, 0] = (R_M + h) * cl
    J[..., 0, 1] = -(R_N + h) * cl * so
    J[..., 1, 1] = (R_N + h) * cl * co
    J[..., 2, 1] = 0.0
    J[..., 0, 2] = cl * co
    J[..., 1, 2] = cl * so
    J[..., 2, 2] = sl
    return J


def normal_gravity(lat_rad, h_m):
    """Magnitude of WGS84 normal gravity (plumb-bob, incl. centrifugal) at height ``h_m``.

    Somigliana's closed formula on the ellipsoid (TR8350.2 eq. 4-1) with the second-order
    free-air height correction (TR8350.2 eq. 4-3; Groves eq. 2.134 analogue).

    Parameters
    ----------
    lat_rad, h_m : array_like, shape (...)
        Geodetic latitude [rad] and ellipsoidal height [m].

    Returns
    -------
    g_m_per_s2 : ndarray, shape (...)
        Normal gravity magnitude [m/s^2], pointing along -Up.
    """
    s2 = np.sin(lat_rad) ** 2
    g0 = GAMMA_EQUATOR_M_PER_S2 * (1.0 + SOMIGLIANA_K * s2) / np.sqrt(1.0 - WGS84_E2 * s2)
    a = WGS84_A_M
    return g0 * (
        1.0 - 2.0 / a * (1.0 + WGS84_F + WGS84_M - 2.0 * WGS84_F * s2) * h_m + 3.0 / a**2 * h_m**2
    )


def gravity_n(lla):
    """Normal gravity vector in the local ENU frame, shape (..., 3) [m/s^2] (0, 0, -g)."""
    lla = np.asarray(lla, dtype=float)
    g = normal_gravity(lla[..., 0], lla[..., 2])
    out = np.zeros(lla.shape)
    out[..., 2] = -g
    return out


def omega_ie_n(lla):
    """Earth rotation rate resolved in ENU: (0, w cos lat, w sin lat) [rad/s], shape (..., 3)."""
    lla = np.asarray(lla, dtype=float)
    lat = lla[..., 0]
    return np.stack(
        [np.zeros_like(lat), OMEGA_IE_RAD_PER_S * np.cos(lat), OMEGA_IE_RAD_PER_S * np.sin(lat)],
        axis=-1,
    )


def omega_en_n(lla, v_n_m_per_s):
    """Transport rate (rotation of ENU w.r.t. ECEF) resolved in ENU [rad/s].

    omega_en_n = (-v_N / (R_M + h), v_E / (R_N + h), v_E tan(lat) / (R_N + h))
    (Groves eq. 5.44 written for ENU).

    Parameters
    ----------
    lla : array_like, shape (..., 3)
    v_n_m_per_s : array_like, shape (..., 3)
        Velocity w.r.t. the earth resolved in ENU [m/s].
    """
    lla = np.asarray(lla, dtype=float)
    v = np.asarray(v_n_m_per_s, dtype=float)
    lat, h = lla[..., 0], lla[..., 2]
    R_M, R_N = radii(lat)
    return np.stack(
        [-v[..., 1] / (R_M + h), v[..., 0] / (R_N + h), v[..., 0] * np.tan(lat) / (R_N + h)],
        axis=-1,
    )
