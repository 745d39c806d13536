"""Frames and earth model against pymap3d, closed forms and finite differences."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgnav import geodesy
from fgnav.constants import OMEGA_IE_RAD_PER_S

lat_s = st.floats(-89.0, 89.0)
lon_s = st.floats(-180.0, 180.0)
h_s = st.floats(-1000.0, 30000.0)


@settings(max_examples=200, deadline=None)
@given(lat_s, lon_s, h_s)
def test_lla_to_ecef_matches_pymap3d(lat, lon, h):
    ours = geodesy.lla_to_ecef(np.array([np.radians(lat), np.radians(lon), h]))
    ref = pymap3d.geodetic2ecef(lat, lon, h)
    np.testing.assert_allclose(ours, ref, atol=1e-6)  # 1 um


@settings(max_examples=200, deadline=None)
@given(lat_s, lon_s, h_s)
def test_ecef_to_lla_round_trip(lat, lon, h):
    lla = np.array([np.radians(lat), np.radians(lon), h])
    back = geodesy.ecef_to_lla(geodesy.lla_to_ecef(lla))
    # 1e-11 rad is 0.06 mm on the ground; height to 0.1 mm.
    assert abs(back[0] - lla[0]) < 1e-11
    assert abs(np.angle(np.exp(1j * (back[1] - lla[1])))) < 1e-11
    assert abs(back[2] - h) < 1e-4
    ref = pymap3d.ecef2geodetic(*geodesy.lla_to_ecef(lla))
    assert abs(np.degrees(back[0]) - ref[0]) < 1e-9 and abs(back[2] - ref[2]) < 1e-4


def test_enu_matches_pymap3d():
    rng = np.random.default_rng(3)
    lla0 = np.array([np.radians(30.0), np.radians(114.0), 300.0])
    r = geodesy.lla_to_ecef(lla0) + rng.normal(0.0, 3000.0, (50, 3))
    enu = geodesy.ecef_to_enu(r, lla0)
    ref = np.array(
        pymap3d.ecef2enu(r[:, 0], r[:, 1], r[:, 2], 30.0, 114.0, 300.0)
    ).T
    np.testing.assert_allclose(enu, ref, atol=1e-6)  # 1 um
    np.testing.assert_allclose(geodesy.enu_to_ecef(enu, lla0), r, atol=1e-6)


def test_R_en_is_a_rotation():
    lla = np.array([[0.3, 1.2, 0.0], [-1.0, -2.0, 10.0]])
    R = geodesy.R_en_from_lla(lla)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-15)


@pytest.mark.parametrize("lat_deg", [-60.0, 0.0, 30.0, 80.0])
def test_jacobian_matches_finite_differences(lat_deg):
    lla = np.array([np.radians(lat_deg), np.radians(114.0), 300.0])
    J = geodesy.jacobian_ecef_wrt_lla(lla)
    steps = np.array([1e-7, 1e-7, 1e-2])  # ~0.6 m, 0.6 m, 1 cm
    for j in range(3):
        d = np.zeros(3)
        d[j] = steps[j]
        num = (geodesy.lla_to_ecef(lla + d) - geodesy.lla_to_ecef(lla - d)) / (2 * steps[j])
        # Central differences: error ~ r * step^2 ~ 1e-7 m/rad relative; 1e-5 is generous.
        np.testing.assert_allclose(J[:, j], num, rtol=1e-7, atol=1e-5)


def test_radii_match_pymap3d_and_closed_form():
    lat = np.radians(np.array([0.0, 30.0, 60.0, 89.0]))
    R_M, R_N = geodesy.radii(lat)
    ell = pymap3d.Ellipsoid.from_name("wgs84")
    ref_M = [pymap3d.rcurve.meridian(np.degrees(x), ell) for x in lat]
    ref_N = [pymap3d.rcurve.transverse(np.degrees(x), ell) for x in lat]
    np.testing.assert_allclose(R_M, ref_M, atol=1e-6)
    np.testing.assert_allclose(R_N, ref_N, atol=1e-6)


def test_normal_gravity_reference_values():
    # Somigliana at the equator and pole by definition; elsewhere against TR8350.2 eq. (4-1)
    # written with its printed constants k = 0.00193185265241 and e^2 = 0.00669437999013.
    assert geodesy.normal_gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-10)
    assert geodesy.normal_gravity(np.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    for lat in np.radians([10.0, 30.0, 45.0, 70.0]):
        s2 = np.sin(lat) ** 2
        ref = 9.7803253359 * (1 + 0.00193185265241 * s2) / np.sqrt(1 - 0.00669437999013 * s2)
        assert geodesy.normal_gravity(lat, 0.0) == pytest.approx(ref, abs=1e-9)
    # Free-air gradient ~ -3.086e-6 s^-2.
    dg = geodesy.normal_gravity(0.5, 1000.0) - geodesy.normal_gravity(0.5, 0.0)
    assert dg == pytest.approx(-3.086e-3, rel=2e-3)


def test_earth_rate_and_transport_rate_are_frame_rates():
    """d/dt R_en(lla(t)) = R_en [w_en x]: the transport rate is the ENU frame's rotation."""
    lla = np.array([0.52, 1.99, 500.0])
    v_n = np.array([30.0, -20.0, 5.0])
    R_M, R_N = geodesy.radii(lla[0])
    lla_dot = np.array([v_n[1] / (R_M + lla[2]), v_n[0] / ((R_N + lla[2]) * np.cos(lla[0])),
                        v_n[2]])
    h = 1e-2
    dR = (geodesy.R_en_from_lla(lla + h * lla_dot) - geodesy.R_en_from_lla(lla - h * lla_dot)) / (
        2 * h
    )
    W = geodesy.R_en_from_lla(lla).T @ dR
    w = np.array([W[2, 1], W[0, 2], W[1, 0]])
    np.testing.assert_allclose(w, geodesy.omega_en_n(lla, v_n), atol=1e-12)
    w_ie = geodesy.omega_ie_n(lla)
    np.testing.assert_allclose(geodesy.R_en_from_lla(lla) @ w_ie, [0, 0, OMEGA_IE_RAD_PER_S],
                               atol=1e-18)
