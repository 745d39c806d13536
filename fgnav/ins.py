"""Strapdown inertial navigation: local-level ENU mechanization on the WGS84 earth.

State: geodetic position ``lla`` (lat [rad], lon [rad], h [m]), velocity w.r.t. the earth
resolved in ENU ``v_n`` [m/s], and attitude ``C_nb`` (body right-forward-up -> ENU,
``v_n = C_nb @ v_b``). IMU samples are the *mean* angular rate ``w_ib_b`` [rad/s] and specific
force ``f_ib_b`` [m/s^2] over one IMU interval ``[t_k, t_k + dt]`` (increments divided by dt, as
delivered by an IMU), so one sample moves the state from ``t_k`` to ``t_{k+1}``.

One step, k -> k+1 (Groves 2013, sec. 5.4-5.5, first-order nav-frame rates, second-order body
attitude):

* attitude   ``C_nb(k+1) = exp(-[w_in_n dt x]) C_nb(k) exp([w_ib_b dt x])`` with
  ``w_in_n = w_ie_n + w_en_n`` evaluated at step k;
* velocity   ``v(k+1) = v(k) + (C_mid f_ib_b + g_n - (2 w_ie_n + w_en_n) x v(k)) dt`` with the
  mid-interval attitude ``C_mid = C_nb(k) exp([w_ib_b dt/2 x])``;
* position   lat += v_N,avg dt / (R_M + h), lon += v_E,avg dt / ((R_N + h) cos lat),
  h += v_U,avg dt, with the trapezoidal mean velocity.

:func:`inverse` is the exact inverse of the attitude and velocity updates, so the simulator's ideal
IMU run through :func:`integrate` reproduces its truth to round-off in attitude and velocity and to
the trapezoid's O(dt^2) in position.
"""

from __future__ import annotations

import numba
import numpy as np

from fgnav import geodesy
from fgnav.constants import OMEGA_IE_RAD_PER_S
from fgnav.rotations import exp_so3, log_so3

__all__ = ["integrate", "inverse", "nav_rates"]

_radii = numba.njit(cache=True)(geodesy.radii)
_gravity = numba.njit(cache=True)(geodesy.normal_gravity)


@numba.njit(cache=True)
def _exp3(phi, out):
    """Rodrigues' formula for exp([phi x]) into ``out`` (3, 3); series form for tiny angles."""
    th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if th2 < 1e-12:
        # sin(t)/t and (1-cos t)/t^2 by Taylor series: the closed forms lose all digits here.
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th2
    x, y, z = phi[0], phi[1], phi[2]
    out[0, 0] = 1.0 - b * (y * y + z * z)
    out[0, 1] = -a * z + b * x * y
    out[0, 2] = a * y + b * x * z
    out[1, 0] = a * z + b * x * y
    out[1, 1] = 1.0 - b * (x * x + z * z)
    out[1, 2] = -a * x + b * y * z
    out[2, 0] = -a * y + b * x * z
    out[2, 1] = a * x + b * y * z
    out[2, 2] = 1.0 - b * (x * x + y * y)


@numba.njit(cache=True)
def _nav_rates(lat, h, v, w_ie, w_en):
    R_M, R_N = _radii(lat)
    w_ie[0] = 0.0
    w_ie[1] = OMEGA_IE_RAD_PER_S * np.cos(lat)
    w_ie[2] = OMEGA_IE_RAD_PER_S * np.sin(lat)
    w_en[0] = -v[1] / (R_M + h)
    w_en[1] = v[0] / (R_N + h)
    w_en[2] = v[0] * np.tan(lat) / (R_N + h)
    return R_M, R_N


@numba.njit(cache=True)
def _step(lla, v, C, w_b, f_b, dt):
    """Advance (lla, v, C) in place by one IMU interval. See the module docstring."""
    w_ie = np.empty(3)
    w_en = np.empty(3)
    R_M, R_N = _nav_rates(lla[0], lla[2], v, w_ie, w_en)
    g = _gravity(lla[0], lla[2])
    E = np.empty((3, 3))
    # Mid-interval attitude for the specific-force transformation.
    _exp3(0.5 * dt * w_b, E)
    C_mid = C @ E
    f_n = C_mid @ f_b
    cor = 2.0 * w_ie + w_en
    a = np.empty(3)
    a[0] = f_n[0] - (cor[1] * v[2] - cor[2] * v[1])
    a[1] = f_n[1] - (cor[2] * v[0] - cor[0] * v[2])
    a[2] = f_n[2] - (cor[0] * v[1] - cor[1] * v[0]) - g
    v_new = v + a * dt
    # Attitude: body rotation on the right, nav-frame rotation on the left.
    _exp3(dt * w_b, E)
    Cb = C @ E
    _exp3(-dt * (w_ie + w_en), E)
    C[:, :] = E @ Cb
    v_avg = 0.5 * (v + v_new)
    lat = lla[0]
    lla[0] = lat + v_avg[1] * dt / (R_M + lla[2])
    lla[1] = lla[1] + v_avg[0] * dt / ((R_N + lla[2]) * np.cos(lat))
    lla[2] = lla[2] + v_avg[2] * dt
    v[:] = v_new


@numba.njit(cache=True)
def _integrate(lla0, v0, C0, gyro, accel, dt, lla_out, v_out, C_out):
    lla = lla0.copy()
    v = v0.copy()
    C = C0.copy()
    lla_out[0] = lla
    v_out[0] = v
    C_out[0] = C
    for k in range(gyro.shape[0]):
        _step(lla, v, C, gyro[k], accel[k], dt)
        lla_out[k + 1] = lla
        v_out[k + 1] = v
        C_out[k + 1] = C


def integrate(lla0, v0_n, C_nb0, gyro_b, accel_b, dt_s):
    """Run the strapdown mechanization over a block of IMU samples.

    Parameters
    ----------
    lla0 : array_like, shape (3,)
        Initial latitude [rad], longitude [rad], height [m].
    v0_n : array_like, shape (3,)
        Initial ENU velocity [m/s].
    C_nb0 : array_like, shape (3, 3)
        Initial attitude, body -> ENU.
    gyro_b, accel_b : array_like, shape (K, 3)
        Mean angular rate [rad/s] and specific force [m/s^2] over each IMU interval.
    dt_s : float
        IMU interval [s].

    Returns
    -------
    lla : ndarray, shape (K + 1, 3)
    v_n : ndarray, shape (K + 1, 3)
    C_nb : ndarray, shape (K + 1, 3, 3)
        States at t_0 .. t_K (the initial state first).
    """
    gyro_b = np.ascontiguousarray(gyro_b, dtype=float)
    accel_b = np.ascontiguousarray(accel_b, dtype=float)
    if gyro_b.shape != accel_b.shape or gyro_b.ndim != 2 or gyro_b.shape[1] != 3:
        raise ValueError(f"gyro and accel must both be (K, 3); got {gyro_b.shape}, {accel_b.shape}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    K = gyro_b.shape[0]
    lla = np.empty((K + 1, 3))
    v = np.empty((K + 1, 3))
    C = np.empty((K + 1, 3, 3))
    _integrate(
        np.asarray(lla0, dtype=float),
        np.asarray(v0_n, dtype=float),
        np.ascontiguousarray(C_nb0, dtype=float),
        gyro_b,
        accel_b,
        float(dt_s),
        lla,
        v,
        C,
    )
    return lla, v, C


def nav_rates(lla, v_n):
    """Earth rate and transport rate in ENU, vectorised: ``(w_ie_n, w_en_n)``, each (..., 3)."""
    return geodesy.omega_ie_n(lla), geodesy.omega_en_n(lla, v_n)


def inverse(lla, v_n, C_nb, dt_s):
    """Ideal IMU samples that carry :func:`integrate` exactly along a given trajectory.

    Parameters
    ----------
    lla : array_like, shape (K + 1, 3)
        Geodetic positions at t_0 .. t_K.
    v_n : array_like, shape (K + 1, 3)
        ENU velocities [m/s].
    C_nb : array_like, shape (K + 1, 3, 3)
        Attitudes body -> ENU.
    dt_s : float
        Sample interval [s].

    Returns
    -------
    gyro_b, accel_b : ndarray, shape (K, 3)
        Mean angular rate [rad/s] and specific force [m/s^2] over each interval: the exact inverse
        of the attitude and velocity updates of :func:`integrate` (module docstring).
    """
    lla = np.asarray(lla, dtype=float)
    v_n = np.asarray(v_n, dtype=float)
    C_nb = np.asarray(C_nb, dtype=float)
    w_ie, w_en = nav_rates(lla[:-1], v_n[:-1])
    # exp([dtheta x]) = C(k)^T exp([w_in dt x]) C(k+1)
    rel = np.swapaxes(C_nb[:-1], -1, -2) @ exp_so3((w_ie + w_en) * dt_s) @ C_nb[1:]
    dtheta = log_so3(rel)
    gyro_b = dtheta / dt_s
    C_mid = C_nb[:-1] @ exp_so3(0.5 * dtheta)
    g_n = geodesy.gravity_n(lla[:-1])
    cor = np.cross(2.0 * w_ie + w_en, v_n[:-1])
    f_n = (v_n[1:] - v_n[:-1]) / dt_s - g_n + cor
    accel_b = np.einsum("kji,kj->ki", C_mid, f_n)
    return gyro_b, accel_b
