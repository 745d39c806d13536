"""fgnav: cooperative navigation of UAV swarms in NLOS environments.

Reproduces a thesis on UAV-swarm cooperative navigation (tightly coupled GNSS/INS EKF with a
distance-difference cooperative update, NLOS identification/compensation and residual weighting)
and rebuilds it as GTSAM factor graphs.

Conventions (written once, used everywhere)
-------------------------------------------
Frames
    ``e`` ECEF (WGS84); ``n`` local-level East-North-Up at the vehicle; ``t`` the earth-fixed
    tangent ENU frame at the scenario origin (graph); ``b`` body right-forward-up. A vector
    resolved in n is ``v_n``; ``C_nb`` (or ``R_nb``) takes b-coordinates to n: ``v_n = C_nb @ v_b``.
Units
    SI and radians inside the code; other units only in scenario keys (``*_deg``, ``*_g``,
    ``*_deg_per_h``) and tables, converted once on load (:mod:`fgnav.scenario`).
Geodetic position
    ``lla = (lat [rad], lon [rad], h [m])`` on the last axis.
Attitude error
    The ENU tilt ``phi`` with ``C_nb_est = (I - [phi x]) C_nb_true`` (psi-angle convention).
Arrays
    Components on the last axis: ``(N, 3)``, ``(N, 3, 3)``; UAV index first where present
    (UAV 0 is the host, 1..W the wingmen).
Time
    Seconds since the start of the run; all sensor epochs fall on IMU samples, and are matched
    by integer sample index, never by float equality.
Randomness
    Every draw takes a ``numpy.random.Generator``; streams are spawned from
    ``numpy.random.SeedSequence(seed)``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("fgnav")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
