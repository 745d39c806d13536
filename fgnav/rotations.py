"""Rotation helpers: skew matrices, SO(3) exp/log, DCM <-> quaternion (w, x, y, z).

Vectorised over leading axes; the heavy lifting is delegated to :mod:`scipy.spatial.transform`,
which stores quaternions scalar-last, so the conversion to fgnav's scalar-first convention lives
here and only here.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["skew", "exp_so3", "log_so3", "dcm_to_quat_wxyz", "quat_wxyz_to_dcm"]


def skew(v):
    """Skew-symmetric matrix [v x] such that ``skew(a) @ b == cross(a, b)``; shape (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def exp_so3(rotvec):
    """Rotation matrix exp([phi x]) of rotation vectors ``phi`` [rad], (..., 3) -> (..., 3, 3)."""
    rotvec = np.asarray(rotvec, dtype=float)
    shape = rotvec.shape[:-1]
    m = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix()
    return m.reshape(shape + (3, 3))


def log_so3(dcm):
    """Rotation vector [rad] of rotation matrices, (..., 3, 3) -> (..., 3); inverse of exp_so3."""
    dcm = np.asarray(dcm, dtype=float)
    shape = dcm.shape[:-2]
    v = Rotation.from_matrix(dcm.reshape(-1, 3, 3)).as_rotvec()
    return v.reshape(shape + (3,))


def dcm_to_quat_wxyz(dcm):
    """Unit quaternion (w, x, y, z) with w >= 0 of rotation matrices (..., 3, 3) -> (..., 4)."""
    dcm = np.asarray(dcm, dtype=float)
    shape = dcm.shape[:-2]
    q = Rotation.from_matrix(dcm.reshape(-1, 3, 3)).as_quat(canonical=True)
    return np.concatenate([q[:, 3:], q[:, :3]], axis=-1).reshape(shape + (4,))


def quat_wxyz_to_dcm(q_wxyz):
    """Rotation matrices of quaternions (w, x, y, z), (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q_wxyz, dtype=float)
    shape = q.shape[:-1]
    flat = q.reshape(-1, 4)
    m = Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], axis=-1)).as_matrix()
    return m.reshape(shape + (3, 3))
