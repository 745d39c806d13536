"""Physical constants and unit factors, each with its source.

Everything inside fgnav is SI with angles in radians; the unit factors here are used only at the
edges (scenario files, tables, plots).
"""

from __future__ import annotations

import math

# --- WGS84 ellipsoid (NIMA TR8350.2, 3rd ed., Table 3.1) -------------------------------------
WGS84_A_M = 6378137.0
"""Semi-major axis a [m]."""
WGS84_F = 1.0 / 298.257223563
"""Flattening f [-]."""
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
"""Semi-minor axis b [m]."""
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""First eccentricity squared e^2 [-]."""
WGS84_GM_M3_PER_S2 = 3.986004418e14
"""Earth's gravitational constant GM [m^3/s^2] (TR8350.2 Table 3.1)."""
OMEGA_IE_RAD_PER_S = 7.292115e-5
"""Earth rotation rate [rad/s] (WGS84 value, TR8350.2; the GPS ICD uses 7.2921151467e-5)."""

# --- Somigliana normal gravity (TR8350.2 eq. 4-1 and Table 3.4) -------------------------------
GAMMA_EQUATOR_M_PER_S2 = 9.7803253359
"""Normal gravity at the equator [m/s^2]."""
GAMMA_POLE_M_PER_S2 = 9.8321849378
"""Normal gravity at the poles [m/s^2]."""
SOMIGLIANA_K = (WGS84_B_M * GAMMA_POLE_M_PER_S2) / (WGS84_A_M * GAMMA_EQUATOR_M_PER_S2) - 1.0
"""Somigliana's constant k = b*gamma_p / (a*gamma_e) - 1 [-]."""
WGS84_M = OMEGA_IE_RAD_PER_S**2 * WGS84_A_M**2 * WGS84_B_M / WGS84_GM_M3_PER_S2
"""Geodetic parameter m = omega^2 a^2 b / GM [-] used by the free-air height correction."""

# --- Light and GNSS --------------------------------------------------------------------------
C_M_PER_S = 299792458.0
"""Speed of light in vacuum [m/s] (exact, SI definition; also IS-GPS-200)."""
GPS_ORBIT_RADIUS_M = 26_559_710.0
"""Nominal GPS orbit semi-major axis [m] (IS-GPS-200 Table 20-IV reference value A_ref)."""
GPS_INCLINATION_RAD = math.radians(55.0)
"""Nominal GPS orbit inclination [rad] (IS-GPS-200 Table 20-IV)."""

# --- Unit factors (edges only) ---------------------------------------------------------------
DEG = math.pi / 180.0
"""Radians per degree."""
HOUR_S = 3600.0
"""Seconds per hour."""
G0_M_PER_S2 = 9.80665
"""Standard gravity [m/s^2] (CGPM 1901): the 'g' of accelerometer specifications."""
DEG_PER_H = DEG / HOUR_S
"""rad/s per deg/h (gyro drift specifications)."""
DEG_PER_RT_H = DEG / math.sqrt(HOUR_S)
"""rad/sqrt(s) per deg/sqrt(h) (gyro angle random walk)."""
MPS_PER_RT_H = 1.0 / math.sqrt(HOUR_S)
"""(m/s)/sqrt(s) per (m/s)/sqrt(h) (accelerometer velocity random walk)."""
