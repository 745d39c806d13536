"""IMU logs and position fixes from text files: the KITTI files shipped with gtsam, and a generic
CSV variant.

Data types
----------
:class:`ImuLog` ``(t_s, dt_s, f_b_mps2, w_b_radps)``: sample k is the *mean* specific force
[m/s^2] and angular rate [rad/s] in the body frame over the interval ``(t_s[k] - dt_s[k],
t_s[k]]`` (the sample is stamped at the end of its interval, as in the KITTI file, where ``dt``
is the step from the previous row). Consecutive intervals may leave holes (gaps): a hole is
covered by no sample.

:class:`PositionFixes` ``(t_s, r_m (N, 3), sd_m)``: positions in a local Cartesian frame [m],
``sd_m`` an optional per-fix 1-sigma [m] (``None`` when the file gives none).

File formats
------------
KITTI IMU (``KittiEquivBiasedImu.txt``): space-separated, header
``Time dt accelX accelY accelZ omegaX omegaY omegaZ``. Rules:

* every row after the first must have ``dt`` equal to the step from the previous row's time
  (to 1 us), else :class:`DataError`;
* the first row has no predecessor, so its ``dt`` cannot be checked (in the shipped file it is
  the row's own timestamp): the row is dropped; its time only marks where the log starts;
* a row whose ``dt`` exceeds ``max_dt_factor`` (default 5) times the median ``dt`` carries one
  sample for a long hole (in the shipped file row 2: ``dt`` = 1.92 s at 100 Hz), not a 100 Hz
  measurement: it is dropped and its interval is left as a gap.

KITTI fixes (``KittiGps_converted.txt``): comma-separated, header ``Time,X,Y,Z``.

Generic CSV IMU: comma-separated, header
``t_s,f_x_mps2,f_y_mps2,f_z_mps2,w_x_radps,w_y_radps,w_z_radps``; row k (k >= 1) is the mean
over ``(t_{k-1}, t_k]``, so the first row only marks the start (its values are not used); the
same ``max_dt_factor`` gap rule applies.

Generic CSV fixes: comma-separated, header ``t_s,x_m,y_m,z_m`` or ``t_s,x_m,y_m,z_m,sd_m``.

Every file: times strictly increasing, all values finite, exactly the header's columns; any
violation raises :class:`fgnav.errors.DataError` naming the file and line. Lines starting with
``#`` and blank lines are skipped.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from fgnav.errors import DataError

__all__ = ["DataError", "ImuLog", "PositionFixes", "load_imu", "load_fixes", "KITTI_IMU_HEADER",
           "KITTI_FIX_HEADER", "CSV_IMU_HEADER", "CSV_FIX_HEADERS"]

KITTI_IMU_HEADER = ("Time", "dt", "accelX", "accelY", "accelZ", "omegaX", "omegaY", "omegaZ")
KITTI_FIX_HEADER = ("Time", "X", "Y", "Z")
CSV_IMU_HEADER = ("t_s", "f_x_mps2", "f_y_mps2", "f_z_mps2", "w_x_radps", "w_y_radps",
                  "w_z_radps")
CSV_FIX_HEADERS = (("t_s", "x_m", "y_m", "z_m"), ("t_s", "x_m", "y_m", "z_m", "sd_m"))
_DT_TOL_S = 1e-6


@dataclass(frozen=True)
class ImuLog:
    """IMU samples; see the module docstring for the interval convention.

    Attributes
    ----------
    t_s : ndarray (N,)      end of each sample's interval [s], strictly increasing
    dt_s : ndarray (N,)     interval length [s], > 0, ``t_s[k] - dt_s[k] >= t_s[k-1]``
    f_b_mps2 : ndarray (N, 3)   mean specific force, body frame [m/s^2]
    w_b_radps : ndarray (N, 3)  mean angular rate, body frame [rad/s]
    """

    t_s: np.ndarray
    dt_s: np.ndarray
    f_b_mps2: np.ndarray
    w_b_radps: np.ndarray

    def __post_init__(self):
        n = len(self.t_s)
        if n < 2:
            raise DataError(f"IMU log has {n} usable samples; need at least 2")
        for name, shape in (("dt_s", (n,)), ("f_b_mps2", (n, 3)), ("w_b_radps", (n, 3))):
            if np.shape(getattr(self, name)) != shape:
                raise DataError(f"IMU {name} has shape {np.shape(getattr(self, name))},"
                                f" expected {shape}")
        arrays = (self.t_s, self.dt_s, self.f_b_mps2, self.w_b_radps)
        if not all(np.isfinite(a).all() for a in arrays):
            raise DataError("IMU log holds non-finite values")
        if not (self.dt_s > 0).all():
            raise DataError("IMU dt_s must be positive")
        start = self.t_s - self.dt_s
        if not (start[1:] >= self.t_s[:-1] - _DT_TOL_S).all():
            k = int(np.argmin(start[1:] - self.t_s[:-1])) + 1
            raise DataError(f"IMU sample {k} overlaps the previous one (times not increasing)")

    @property
    def t_start_s(self) -> float:
        """Start of the first sample's interval [s]."""
        return float(self.t_s[0] - self.dt_s[0])

    @property
    def t_end_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def dt_nominal_s(self) -> float:
        """Median sample interval [s]."""
        return float(np.median(self.dt_s))


@dataclass(frozen=True)
class PositionFixes:
    """Position fixes in a local Cartesian frame.

    Attributes
    ----------
    t_s : ndarray (N,)      fix times [s], strictly increasing
    r_m : ndarray (N, 3)    positions [m]
    sd_m : ndarray (N,) or None   per-fix 1-sigma [m], > 0, if the file gives it
    """

    t_s: np.ndarray
    r_m: np.ndarray
    sd_m: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.t_s)
        if n < 2:
            raise DataError(f"fix file has {n} fixes; need at least 2")
        if np.shape(self.r_m) != (n, 3):
            raise DataError(f"fix positions have shape {np.shape(self.r_m)}, expected ({n}, 3)")
        if not (np.isfinite(self.t_s).all() and np.isfinite(self.r_m).all()):
            raise DataError("fixes hold non-finite values")
        if not (np.diff(self.t_s) > 0).all():
            k = int(np.argmin(np.diff(self.t_s))) + 1
            raise DataError(f"fix times not strictly increasing at fix {k}")
        if self.sd_m is not None:
            sd = np.asarray(self.sd_m)
            if sd.shape != (n,) or not np.isfinite(sd).all() or not (sd > 0).all():
                raise DataError("fix sd_m must be finite and positive, one per fix")

    def __len__(self) -> int:
        return len(self.t_s)


def _read_table(path, sep: str | None, headers: tuple[tuple[str, ...], ...], what: str):
    """(header, rows (M, C), line numbers (M,)) of a text table; DataError on any defect."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            lines = fh.readlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    body = [(i + 1, ln.strip()) for i, ln in enumerate(lines)]
    body = [(i, ln) for i, ln in body if ln and not ln.startswith("#")]
    if not body:
        raise DataError(f"{path}: empty {what} file")
    head_line, head = body[0]
    names = tuple(x.strip() for x in (head.split(sep) if sep else head.split()))
    if names not in headers:
        want = " or ".join((sep or " ").join(h) for h in headers)
        raise DataError(f"{path}:{head_line}: {what} header {head!r} is not {want!r}")
    ncol = len(names)
    rows = np.empty((len(body) - 1, ncol))
    line_no = np.empty(len(body) - 1, dtype=int)
    for j, (i, ln) in enumerate(body[1:]):
        parts = ln.split(sep) if sep else ln.split()
        if len(parts) != ncol:
            raise DataError(f"{path}:{i}: {len(parts)} columns, expected {ncol} ({head})")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise DataError(f"{path}:{i}: not a number in {ln[:60]!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise DataError(f"{path}:{i}: non-finite value in {ln[:60]!r}")
        rows[j] = vals
        line_no[j] = i
    return names, rows, line_no


def _check_increasing(path, t, line_no, what):
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = bad[0] + 1
        raise DataError(f"{os.fspath(path)}:{line_no[i]}: {what} time {t[i]:.9g} does not"
                        f" increase (previous {t[i - 1]:.9g})")


def _detect_sep(path) -> str | None:
    try:
        with open(os.fspath(path), encoding="utf-8") as fh:
            for ln in fh:
                if ln.strip() and not ln.startswith("#"):
                    return "," if "," in ln else None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{os.fspath(path)}: cannot read: {exc}") from None
    return None


def load_imu(path, *, max_dt_factor: float = 5.0) -> ImuLog:
    """Read an IMU log (KITTI or generic CSV, told apart by the header; module docstring)."""
    sep = _detect_sep(path)
    names, rows, line_no = _read_table(path, sep, (KITTI_IMU_HEADER, CSV_IMU_HEADER), "IMU")
    if len(rows) < 3:
        raise DataError(f"{os.fspath(path)}: {len(rows)} IMU rows; need at least 3")
    t = rows[:, 0]
    _check_increasing(path, t, line_no, "IMU")
    if names == KITTI_IMU_HEADER:
        dt = rows[:, 1]
        step = np.diff(t)
        bad = np.flatnonzero(np.abs(dt[1:] - step) > _DT_TOL_S)
        if bad.size:
            i = bad[0] + 1
            raise DataError(f"{os.fspath(path)}:{line_no[i]}: dt {dt[i]:.9g} is not the step"
                            f" from the previous row's time ({step[i - 1]:.9g})")
        f, w = rows[:, 2:5], rows[:, 5:8]
    else:
        dt = np.r_[np.nan, np.diff(t)]
        f, w = rows[:, 1:4], rows[:, 4:7]
    keep = np.ones(len(t), dtype=bool)
    keep[0] = False  # no predecessor: the interval is unknown (module docstring)
    med = float(np.median(dt[1:]))
    keep[1:] &= dt[1:] <= max_dt_factor * med
    return ImuLog(t[keep], dt[keep], f[keep], w[keep])


def load_fixes(path) -> PositionFixes:
    """Read position fixes (KITTI or generic CSV, told apart by the header)."""
    names, rows, line_no = _read_table(path, ",", (KITTI_FIX_HEADER, *CSV_FIX_HEADERS), "fix")
    t = rows[:, 0]
    _check_increasing(path, t, line_no, "fix")
    sd = None
    if len(names) == 5:
        sd = rows[:, 4]
        bad = np.flatnonzero(sd <= 0)
        if bad.size:
            raise DataError(f"{os.fspath(path)}:{line_no[bad[0]]}: sd_m must be positive")
    return PositionFixes(t, rows[:, 1:4], sd)
