"""Loaders for libRSF's text datasets (TU Chemnitz robust sensor fusion library).

Each line of a libRSF file is one measurement: a type tag, the time stamp [s], then the
measurement and its variances. The types read here:

=================  ====  ============================================================
tag                cols  columns after the tag and the time [s]
=================  ====  ============================================================
``pseudorange3``   11    pseudorange [m], variance [m^2], satellite ECEF x, y, z [m],
                         satellite id, system (1 GPS, 2 SBAS, 4 GLONASS, 8 Galileo,
                         16 QZSS, 32 BeiDou), elevation [deg], C/N0 [dB-Hz]
``odom3``          14    body velocity x, y, z [m/s], body turn rate x, y, z [rad/s],
                         their six variances
``range2``         8     range [m], variance [m^2], anchor x, y [m], anchor id, SNR
``odom2diff``      9     right and left wheel speed, lateral speed [m/s], wheel base [m],
                         the three speed variances [m^2/s^2]
``point3``         14    position ECEF x, y, z [m], 3x3 covariance (ground truth)
``point2``         8     position x, y [m], 2x2 covariance (ground truth)
=================  ====  ============================================================

Satellite positions of ``pseudorange3`` are ECEF at reception time *without* the earth's
rotation during the signal's travel (the Sagnac term is left to the estimator); atmosphere and
satellite clock are already removed, the receiver clock is not.

:func:`load_librsf` reads sensor data into a :class:`LibrsfInput` (measurements and their
variances only), :func:`load_librsf_truth` reads ground truth into a :class:`LibrsfTruth`;
estimators take the first, only scoring takes the second. Any malformed line (wrong column
count, non-numeric or non-finite value, unknown tag, time running backwards within a type,
impossible variance) raises one :class:`fgnav.errors.DataError` naming the file and line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgnav.errors import DataError

__all__ = ["Pseudoranges", "Odometry3", "Ranges2", "Odometry2Diff", "LibrsfInput",
           "LibrsfTruth", "load_librsf", "load_librsf_truth", "is_librsf_text", "COLUMNS",
           "SYSTEM_GPS", "SYSTEM_GLONASS"]

SYSTEM_GPS = 1
SYSTEM_GLONASS = 4

COLUMNS = {"pseudorange3": 11, "odom3": 14, "range2": 8, "odom2diff": 9, "point3": 14,
           "point2": 8}
"""Number of whitespace-separated columns of each line type (tag and time included)."""

_SENSOR_TAGS = ("pseudorange3", "odom3", "range2", "odom2diff")
_TRUTH_TAGS = ("point3", "point2")


@dataclass(frozen=True)
class Pseudoranges:
    """Pseudoranges, one row per measurement (N rows), grouped in epochs of equal time.

    Attributes
    ----------
    t_s : (N,) time stamp [s], non-decreasing
    pr_m : (N,) pseudorange [m] (satellite clock and atmosphere removed)
    var_m2 : (N,) the file's variance [m^2]
    sat_ecef_m : (N, 3) satellite position [m], ECEF at reception, not rotated for the
        earth's rotation during signal travel
    sat_id : (N,) satellite id (int)
    system : (N,) satellite system code (int, 1 GPS, 4 GLONASS, ...)
    elevation_rad : (N,) elevation [rad]
    cn0_dbhz : (N,) carrier-to-noise density ratio [dB-Hz]
    """

    t_s: np.ndarray
    pr_m: np.ndarray
    var_m2: np.ndarray
    sat_ecef_m: np.ndarray
    sat_id: np.ndarray
    system: np.ndarray
    elevation_rad: np.ndarray
    cn0_dbhz: np.ndarray

    def epochs(self) -> tuple[np.ndarray, np.ndarray]:
        """(epoch times (E,) [s], epoch index of each row (N,))."""
        t_e, idx = np.unique(self.t_s, return_inverse=True)
        return t_e, idx


@dataclass(frozen=True)
class Odometry3:
    """3-D odometry: body-frame velocity and turn rate at each time (K rows).

    Attributes: ``t_s`` (K,) [s] strictly increasing; ``vel_b_mps`` (K, 3) [m/s];
    ``rate_b_radps`` (K, 3) [rad/s]; ``vel_var`` (K, 3) [m^2/s^2]; ``rate_var`` (K, 3)
    [rad^2/s^2]. Body frame: x forward, y left, z up (libRSF convention).
    """

    t_s: np.ndarray
    vel_b_mps: np.ndarray
    rate_b_radps: np.ndarray
    vel_var: np.ndarray
    rate_var: np.ndarray


@dataclass(frozen=True)
class Ranges2:
    """2-D range measurements to fixed anchors (M rows).

    Attributes: ``t_s`` (M,) [s] non-decreasing; ``range_m`` (M,); ``var_m2`` (M,) [m^2];
    ``anchor_xy_m`` (M, 2) anchor position [m]; ``anchor_id`` (M,) int.
    """

    t_s: np.ndarray
    range_m: np.ndarray
    var_m2: np.ndarray
    anchor_xy_m: np.ndarray
    anchor_id: np.ndarray


@dataclass(frozen=True)
class Odometry2Diff:
    """Differential-drive odometry (K rows).

    Attributes: ``t_s`` (K,) [s] strictly increasing; ``v_right_mps``, ``v_left_mps``,
    ``v_lateral_mps`` (K,) [m/s]; ``wheel_base_m`` (K,) [m] (> 0); ``var`` (K, 3) variances
    of the three speeds [m^2/s^2].
    """

    t_s: np.ndarray
    v_right_mps: np.ndarray
    v_left_mps: np.ndarray
    v_lateral_mps: np.ndarray
    wheel_base_m: np.ndarray
    var: np.ndarray


@dataclass(frozen=True)
class LibrsfInput:
    """The sensor data of one libRSF input file (any sensor may be absent: None)."""

    path: str
    pseudoranges: Pseudoranges | None = None
    odometry3: Odometry3 | None = None
    ranges2: Ranges2 | None = None
    odometry2: Odometry2Diff | None = None

    @property
    def kind(self) -> str:
        """``"gnss"`` (pseudoranges, 3-D) or ``"uwb2d"`` (2-D ranges)."""
        return "gnss" if self.pseudoranges is not None else "uwb2d"


@dataclass(frozen=True)
class LibrsfTruth:
    """Ground truth positions: ``t_s`` (T,) [s] strictly increasing, ``pos_m`` (T, D) with
    D = 3 (ECEF [m], ``point3``) or D = 2 (the dataset's plane [m], ``point2``)."""

    path: str
    t_s: np.ndarray
    pos_m: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.pos_m.shape[1])


def is_librsf_text(path: str | Path) -> bool:
    """True if the first non-blank line of ``path`` starts with a known libRSF tag."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return False
    if b"\0" in head:
        return False
    for line in head.decode("latin-1").splitlines():
        tok = line.split()
        if tok:
            return tok[0] in COLUMNS
    return False


def _read(path: str | Path, allowed: tuple[str, ...]) -> dict[str, tuple[np.ndarray, list[int]]]:
    """Rows of each tag as float arrays (without the tag) and their 1-based line numbers."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read as a libRSF text file ({exc})") from None
    rows: dict[str, list[list[float]]] = {}
    lines: dict[str, list[int]] = {}
    for ln, line in enumerate(text.splitlines(), start=1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        tag = tok[0]
        if tag not in COLUMNS:
            raise DataError(f"{path}:{ln}: unknown line type {tag!r} (expected one of "
                            f"{', '.join(allowed)})")
        if tag not in allowed:
            raise DataError(f"{path}:{ln}: a {tag!r} line does not belong in this file "
                            f"(expected {', '.join(allowed)})")
        if len(tok) != COLUMNS[tag]:
            raise DataError(f"{path}:{ln}: {tag} needs {COLUMNS[tag]} columns, got {len(tok)}")
        try:
            vals = [float(x) for x in tok[1:]]
        except ValueError:
            bad = next(x for x in tok[1:] if not _is_float(x))
            raise DataError(f"{path}:{ln}: {tag}: non-numeric value {bad!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise DataError(f"{path}:{ln}: {tag}: non-finite value (NaN or inf)")
        rows.setdefault(tag, []).append(vals)
        lines.setdefault(tag, []).append(ln)
    if not rows:
        raise DataError(f"{path}: no libRSF measurement lines")
    out = {}
    for tag, r in rows.items():
        arr = np.asarray(r, dtype=float)
        ln = lines[tag]
        dt = np.diff(arr[:, 0])
        strict = tag not in ("pseudorange3", "range2")
        bad = np.flatnonzero(dt <= 0 if strict else dt < 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise DataError(f"{path}:{ln[i]}: {tag}: time {float(arr[i, 0])} s does not follow "
                            f"{float(arr[i - 1, 0])} s (line {ln[i - 1]}); times must "
                            + ("increase" if strict else "not decrease"))
        out[tag] = (arr, ln)
    return out


def _is_float(x: str) -> bool:
    try:
        float(x)
    except ValueError:
        return False
    return True


def _require(path, tag, arr, ln, cols, cond, what):
    """Raise a DataError at the first row where ``cond`` (bool (N,)) fails."""
    bad = np.flatnonzero(~cond)
    if bad.size:
        i = int(bad[0])
        raise DataError(f"{path}:{ln[i]}: {tag}: {what} (got {arr[i, cols].tolist()})")


def load_librsf(path: str | Path) -> LibrsfInput:
    """Read a libRSF sensor-data file (``*_Input.txt``).

    Parameters
    ----------
    path : str or Path
        A text file of ``pseudorange3`` and ``odom3`` lines (3-D GNSS), or of ``range2`` and
        ``odom2diff`` lines (2-D ranging). Ground-truth lines are refused here
        (:func:`load_librsf_truth`).

    Returns
    -------
    LibrsfInput

    Raises
    ------
    DataError
        Naming file and line: wrong column count, non-numeric or non-finite values, unknown or
        misplaced tags, time not increasing (odometry) / decreasing (ranges, pseudoranges),
        variances <= 0, a negative range, a wheel base <= 0, an unknown GNSS system code; or
        both GNSS and 2-D ranging in one file, or no ranging sensor at all.
    """
    rows = _read(path, _SENSOR_TAGS)
    p = str(path)
    pr = od3 = rg = od2 = None
    if "pseudorange3" in rows:
        a, ln = rows["pseudorange3"]
        _require(p, "pseudorange3", a, ln, [2], a[:, 2] > 0, "variance must be > 0")
        _require(p, "pseudorange3", a, ln, [1], a[:, 1] > 0, "pseudorange must be > 0")
        _require(p, "pseudorange3", a, ln, [7], np.isin(a[:, 7], [1, 2, 4, 8, 16, 32]),
                 "system must be 1, 2, 4, 8, 16 or 32")
        _require(p, "pseudorange3", a, ln, [8], np.abs(a[:, 8]) <= 90.0,
                 "elevation must be within +-90 deg")
        pr = Pseudoranges(t_s=a[:, 0].copy(), pr_m=a[:, 1].copy(), var_m2=a[:, 2].copy(),
                          sat_ecef_m=a[:, 3:6].copy(), sat_id=a[:, 6].astype(np.int64),
                          system=a[:, 7].astype(np.int64),
                          elevation_rad=np.deg2rad(a[:, 8]), cn0_dbhz=a[:, 9].copy())
    if "odom3" in rows:
        a, ln = rows["odom3"]
        _require(p, "odom3", a, ln, list(range(7, 13)), np.all(a[:, 7:13] > 0, axis=1),
                 "variances must be > 0")
        od3 = Odometry3(t_s=a[:, 0].copy(), vel_b_mps=a[:, 1:4].copy(),
                        rate_b_radps=a[:, 4:7].copy(), vel_var=a[:, 7:10].copy(),
                        rate_var=a[:, 10:13].copy())
    if "range2" in rows:
        a, ln = rows["range2"]
        _require(p, "range2", a, ln, [2], a[:, 2] > 0, "variance must be > 0")
        _require(p, "range2", a, ln, [1], a[:, 1] >= 0, "range must be >= 0")
        rg = Ranges2(t_s=a[:, 0].copy(), range_m=a[:, 1].copy(), var_m2=a[:, 2].copy(),
                     anchor_xy_m=a[:, 3:5].copy(), anchor_id=a[:, 5].astype(np.int64))
    if "odom2diff" in rows:
        a, ln = rows["odom2diff"]
        _require(p, "odom2diff", a, ln, [4], a[:, 4] > 0, "wheel base must be > 0")
        _require(p, "odom2diff", a, ln, [5, 6, 7], np.all(a[:, 5:8] > 0, axis=1),
                 "variances must be > 0")
        od2 = Odometry2Diff(t_s=a[:, 0].copy(), v_right_mps=a[:, 1].copy(),
                            v_left_mps=a[:, 2].copy(), v_lateral_mps=a[:, 3].copy(),
                            wheel_base_m=a[:, 4].copy(), var=a[:, 5:8].copy())
    if pr is not None and (rg is not None or od2 is not None):
        raise DataError(f"{p}: holds both pseudorange3 and 2-D (range2/odom2diff) lines")
    if pr is None and rg is None:
        raise DataError(f"{p}: no ranging measurements (pseudorange3 or range2 lines)")
    return LibrsfInput(path=p, pseudoranges=pr, odometry3=od3, ranges2=rg, odometry2=od2)


def load_librsf_truth(path: str | Path) -> LibrsfTruth:
    """Read a libRSF ground-truth file (``point3`` or ``point2`` lines, ``*_GT.txt``).

    Raises
    ------
    DataError
        As :func:`load_librsf` (naming file and line), or both point types in one file.
    """
    rows = _read(path, _TRUTH_TAGS)
    if len(rows) != 1:
        raise DataError(f"{path}: holds both point3 and point2 lines")
    tag, (a, _ln) = next(iter(rows.items()))
    d = 3 if tag == "point3" else 2
    return LibrsfTruth(path=str(path), t_s=a[:, 0].copy(), pos_m=a[:, 1:1 + d].copy())
