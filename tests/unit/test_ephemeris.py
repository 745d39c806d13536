"""Broadcast ephemeris maths, corrections, reader traps and the gnss config on the shipped
Septentrio RINEX 3.04 pair (tests/data/rinex/README.md)."""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import georinex
import numpy as np
import pytest

from fgnav import geodesy
from fgnav.constants import C_M_PER_S
from fgnav.gnss import corrections as corr
from fgnav.gnss import ephemeris as ephm
from fgnav.gnss.config import GnssConfig, GnssConfigError, parse_overrides
from fgnav.gnss.rinex import read_nav, read_obs, to_gps_seconds

DATA = Path(__file__).resolve().parents[1] / "data" / "rinex"
OBS, NAV = DATA / "SEPT078M1.21O", DATA / "SEPT078M.21P"
T0 = 1300190400.0  # 2021-03-19 12:00:00 GPST, the file's first epoch [s since GPS epoch]
MARKER = np.array([-3962108.673, 3381309.574, 3668678.638])


@pytest.fixture(scope="module")
def nav():
    return read_nav(NAV)


def _rows(nav, kinds=("LNAV", "INAV", "FNAV")):
    """One record per (satellite, message type): the one nearest to the file's first epoch."""
    idx = []
    for sat in np.unique(nav.sat):
        for kind in kinds:
            m = np.flatnonzero((nav.sat == sat) & (nav.kind == kind))
            if m.size:
                idx.append(int(m[np.argmin(np.abs(nav.toe_s[m] - T0))]))
    return np.array(idx)


def _gm(nav, idx):
    return np.where(np.char.startswith(nav.sat[idx].astype(str), "E"), ephm.GM_GAL_M3_PER_S2,
                    ephm.GM_GPS_M3_PER_S2)


def test_reader_merges_galileo_pseudo_satellites_and_keeps_gps_klobuchar(nav):
    assert not any("_" in s for s in nav.sat)  # georinex's E01_1 etc. merged back
    e01 = set(nav.kind[nav.sat == "E01"])
    assert e01 == {"INAV", "FNAV"}
    # the header's GPSA set, not QZSA (whose alpha_1 is -1.490e-08)
    np.testing.assert_allclose(nav.klobuchar_alpha, [1.118e-08, 7.451e-09, -5.960e-08,
                                                     -5.960e-08])
    np.testing.assert_allclose(nav.klobuchar_beta, [9.011e04, 0.0, -1.966e05, -6.554e04])
    # Galileo I/NAV gets BGD(E1,E5b), F/NAV BGD(E1,E5a): E08's two BGDs differ in the file
    i = ephm.select(nav, "E08", T0)
    assert nav.kind[i] == "INAV"
    # E08's 10:40 records: BGD(E5a,E1) -3.958e-9 s, BGD(E5b,E1) -4.424e-9 s
    rec = (nav.sat == "E08") & (nav.toc_s == T0 - 4800.0)
    np.testing.assert_allclose(nav.tgd_s[rec & (nav.kind == "INAV")], -0.442378222942e-08)
    np.testing.assert_allclose(nav.tgd_s[rec & (nav.kind == "FNAV")], -0.395812094212e-08)
    assert ephm.select(nav, "G03", T0) is not None
    assert ephm.select(nav, "G03", T0 + 86400.0) is None  # beyond the 2 h GPS age limit


def test_reader_selects_codes_per_system():
    obs = read_obs(OBS, "GE")
    assert obs.codes == {"G": "C1C", "E": "C1C"}
    assert {s[0] for s in obs.sats} == {"G", "E"}
    assert obs.pr_m.shape == (60, len(obs.sats))
    assert read_obs(OBS, "G").sats == tuple(s for s in obs.sats if s[0] == "G")


def test_velocity_matches_finite_difference_of_positions(nav):
    idx = _rows(nav)
    p = {k: v[idx] for k, v in nav.params.items()}
    gm = _gm(nav, idx)
    for dt in (-1800.0, 0.0, 1800.0):
        t = nav.toe_s[idx] + dt
        _, v, _, _ = ephm.kepler_states(p, nav.toe_s[idx], t, gm)
        h = 1.0  # s: central-difference truncation ~ h^2 w^3 r / 6 ~ 1e-5 m/s
        rp, _, _, _ = ephm.kepler_states(p, nav.toe_s[idx], t + h, gm)
        rm, _, _, _ = ephm.kepler_states(p, nav.toe_s[idx], t - h, gm)
        np.testing.assert_allclose(v, (rp - rm) / (2 * h), rtol=0, atol=1e-3)  # 1 mm/s


def test_orbit_radii_are_gps_and_galileo_like(nav):
    idx = _rows(nav)
    r, _, _, _ = ephm.kepler_states({k: v[idx] for k, v in nav.params.items()},
                                    nav.toe_s[idx], nav.toe_s[idx] + 600.0, _gm(nav, idx))
    rad = np.linalg.norm(r, axis=1)
    A, e = nav.params["sqrtA"][idx] ** 2, nav.params["Eccentricity"][idx]
    gal = np.char.startswith(nav.sat[idx].astype(str), "E")
    assert np.all(np.abs(A[~gal] - 26.56e6) < 0.1e6) and np.all(np.abs(A[gal] - 29.6e6) < 0.1e6)
    # between perigee and apogee, give or take the radial harmonic correction (< 1 km)
    assert np.all((rad > A * (1 - e) - 1e3) & (rad < A * (1 + e) + 1e3))


def test_relativistic_term_matches_position_velocity_form(nav):
    """F e sqrt(A) sin E against -2 r.v / c^2 from our own position and velocity (IS-GPS-200
    20.3.3.3.3.1 gives both); they differ by the harmonic perturbations only."""
    idx = _rows(nav)
    p = {k: v[idx] for k, v in nav.params.items()}
    gm = _gm(nav, idx)
    r, v, E, _ = ephm.kepler_states(p, nav.toe_s[idx], nav.toe_s[idx] + 900.0, gm)
    rel = ephm.relativistic_clock_s(p, E, gm)
    rel_rv = -2.0 * np.sum(r * v, axis=1) / C_M_PER_S**2
    assert np.abs(rel).max() > 1e-9  # the test has teeth: eccentric orbits in the file
    np.testing.assert_allclose(rel, rel_rv, rtol=0, atol=1e-10)  # 3 cm of range


def test_clock_drift_matches_finite_difference(nav):
    idx = _rows(nav)
    pr = np.full(idx.size, 2.2e7)
    st = ephm.sat_states(nav, idx, np.full(idx.size, T0), pr)
    h = 1.0
    up = ephm.sat_states(nav, idx, np.full(idx.size, T0 + h), pr)
    dn = ephm.sat_states(nav, idx, np.full(idx.size, T0 - h), pr)
    np.testing.assert_allclose(st.clock_drift, (up.clock_s - dn.clock_s) / (2 * h), rtol=0,
                               atol=1e-15)  # 0.3 mm/s of range rate
    # group delay is in the clock: clock_s = polynomial + relativistic - TGD/BGD
    assert np.all(np.isfinite(st.clock_s))


def test_earth_rotation_equals_sagnac_term(nav):
    """Rotating the satellite by w tau changes the range by w/c (x_s y_r - y_s x_r) to first
    order (the classical Sagnac correction)."""
    idx = _rows(nav, ("LNAV",))
    st = ephm.sat_states(nav, idx, np.full(idx.size, T0), np.full(idx.size, 2.2e7))
    r_rot, _ = ephm.rotate_to_receive_frame(st.r_e_m, st.v_e_mps, MARKER)
    d = np.linalg.norm(r_rot - MARKER, axis=1) - np.linalg.norm(st.r_e_m - MARKER, axis=1)
    sagnac = ephm.OMEGA_E_GNSS_RAD_PER_S / C_M_PER_S * (
        st.r_e_m[:, 0] * MARKER[1] - st.r_e_m[:, 1] * MARKER[0])
    assert np.abs(sagnac).max() > 5.0
    np.testing.assert_allclose(d, sagnac, rtol=0, atol=2e-3)  # 2 mm (second-order terms)


def test_klobuchar_night_floor_and_saastamoinen_zenith():
    lla = geodesy.ecef_to_lla(MARKER)
    a, b = np.array([1e-8, 0, 0, 0]), np.array([9e4, 0, 0, 0])
    # local midnight at the receiver: the 5 ns night floor times F(90 deg) = 1 + 16 (0.03)^3
    tow = (0.0 - 4.32e4 * lla[1] / np.pi) % 86400.0
    d = corr.klobuchar_s(a, b, lla, np.array([0.0]), np.array([np.pi / 2]), tow)
    np.testing.assert_allclose(d, 5e-9 * (1 + 16 * 0.03**3), rtol=1e-9)
    zhd, zwd = corr.saastamoinen_zenith_m(lla[0], 0.0)
    assert 2.25 < zhd < 2.35 and 0.05 < zwd < 0.3  # sea-level standard atmosphere
    assert corr.black_eisner_mapping(np.pi / 2) == pytest.approx(1.0, abs=1e-3)
    assert corr.black_eisner_mapping(np.radians(10)) == pytest.approx(5.55, abs=0.05)


def test_config_validation_names_the_key():
    assert parse_overrides(["gnss.troposphere=false"]).troposphere is False
    assert parse_overrides(["gnss.elevation_mask_deg=15"]).elevation_mask_deg == 15.0
    assert parse_overrides(["gnss.kernel=huber"]).kernel == "huber"
    with pytest.raises(GnssConfigError, match="gnss.bogus"):
        parse_overrides(["gnss.bogus=1"])
    with pytest.raises(GnssConfigError, match="gnss.troposphere"):
        parse_overrides(["gnss.troposphere=3"])
    with pytest.raises(GnssConfigError, match="gnss.elevation_mask_deg"):
        parse_overrides(["gnss.elevation_mask_deg=95"])
    with pytest.raises(GnssConfigError, match="gnss.kernel"):
        parse_overrides(["gnss.kernel=l1"])
    with pytest.raises(GnssConfigError, match="gnss.sigma_m"):
        GnssConfig(sigma_m=float("nan"))


def test_galileo_e1_group_delay_agrees_with_the_dual_frequency_observations(nav):
    """The group delay applied to Galileo E1 pseudoranges (sign, BGD(E1,E5b) of the I/NAV
    record) checked against the file's own E1/E5b code observations, which the broadcast model
    does not see: with d = (P_E5b - P_E1) / (gamma - 1), gamma = (f_E1 / f_E5b)^2, and
    c (dt_E1 - dt_IF) the code's E1 correction minus the iono-free clock, each satellite's
    d + c (dt_E1 - dt_IF) is its E1 ionospheric delay plus one receiver bias, so over the nine
    satellites it must follow b + V F(el) (F the Klobuchar obliquity factor). Measured fit RMS:
    0.26 m as applied, 1.9 m with the opposite sign, 0.95 m without the group delay."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = georinex.load(OBS, use={"E"}, meas=["C1C", "C7Q"])
    sats = [str(s) for s in ds.sv.values]
    t = to_gps_seconds(ds.time.values)
    p1, p7 = ds["C1C"].values, ds["C7Q"].values
    gamma = (1575.42 / 1207.14) ** 2
    idx = np.array([ephm.select(nav, s, t[0]) for s in sats])
    assert set(nav.kind[idx]) == {"INAV"}
    st = ephm.sat_states(nav, idx, np.full(len(sats), t[0]), p1[0])
    st_if = ephm.sat_states(replace(nav, tgd_s=np.zeros_like(nav.tgd_s)), idx,
                            np.full(len(sats), t[0]), p1[0])
    applied_m = C_M_PER_S * (st.clock_s - st_if.clock_s)
    _, el = corr.az_el(st.r_e_m, MARKER)
    d = np.nanmean(p7 - p1, axis=0) / (gamma - 1.0)
    F = 1.0 + 16.0 * (0.53 - el / np.pi) ** 3
    A = np.column_stack([np.ones_like(F), F])

    def fit(y):
        c = np.linalg.lstsq(A, y, rcond=None)[0]
        return c, np.sqrt(np.mean((y - A @ c) ** 2))

    (b, v), rms = fit(d + applied_m)
    assert len(sats) == 9 and rms < 0.5, rms  # m: bias-free E1 delays follow the obliquity
    assert 0.2 < v < 3.0, v  # m: a night-time vertical E1 delay (about 2-20 TECU)
    assert fit(d - applied_m)[1] > 3 * rms and fit(d)[1] > 2 * rms
