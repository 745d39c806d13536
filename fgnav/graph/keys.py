"""Graph keys, built here and only here (``gtsam.LabeledSymbol``: type char, UAV label, index).

| key | type | meaning |
|---|---|---|
| ``pose_key(u, k)``  | Pose3 | UAV ``u`` body pose in the tangent frame, keyframe ``k`` |
| ``vel_key(u, k)``   | Vector3 | velocity in the tangent frame [m/s] |
| ``bias_key(u, k)``  | imuBias.ConstantBias | IMU biases ([acc, gyro]) |
| ``clock_key(u, k)`` | double | receiver clock bias [s] (gtsam's GNSS factors want seconds) |
| ``clock_back_key(u, k)`` | double | ``b_k - T d_k`` [s] (T keyframe interval, d_k drift) |
| ``point_key(u, k)`` | Point3 | wingman ``u``'s position as seen by the host-centric graph [m] |
| ``gnss_error_key(s, k)`` | double | correction of satellite ``s``'s pseudoranges [m] |

A correction is minus the satellite's correlated pseudorange error, shared by every UAV of
the graph (:mod:`.factors_gnss_error`).

UAV labels are ``'a' + u`` (u < 26); a ``gnss_error_key``'s label is the satellite index
(s < 256).
"""

from __future__ import annotations

import gtsam

__all__ = ["pose_key", "vel_key", "bias_key", "clock_key", "clock_back_key", "point_key",
           "gnss_error_key", "describe_key", "TYPE_CHARS"]

TYPE_CHARS = ("x", "v", "b", "c", "d", "l")
_BASE = ord("a")


_INDEX_BITS = 48  # gtsam's LabeledSymbol layout: type char (8 bits), label (8), index (48)


def _key(c: str, uav: int, k: int) -> int:
    """``gtsam.LabeledSymbol(c, 'a' + uav, k).key()``, computed without a gtsam call (the
    graphs build ~400 keys per keyframe; tests check the two agree)."""
    if not 0 <= uav < 26:
        raise ValueError(f"UAV index {uav} outside 0..25")
    if not 0 <= k < 1 << _INDEX_BITS:
        raise ValueError(f"keyframe index {k} outside 0..2^48")
    return (ord(c) << (_INDEX_BITS + 8)) | ((_BASE + uav) << _INDEX_BITS) | k


def pose_key(uav: int, k: int) -> int:
    return _key("x", uav, k)


def vel_key(uav: int, k: int) -> int:
    return _key("v", uav, k)


def bias_key(uav: int, k: int) -> int:
    return _key("b", uav, k)


def clock_key(uav: int, k: int) -> int:
    return _key("c", uav, k)


def clock_back_key(uav: int, k: int) -> int:
    return _key("d", uav, k)


def point_key(uav: int, k: int) -> int:
    return _key("l", uav, k)


_ERROR_CHAR = "g"


def gnss_error_key(sat: int, k: int) -> int:
    """Pseudorange correction of satellite column ``sat`` (0..255) at keyframe ``k``."""
    if not 0 <= sat < 256:
        raise ValueError(f"satellite index {sat} outside 0..255")
    if not 0 <= k < 1 << _INDEX_BITS:
        raise ValueError(f"keyframe index {k} outside 0..2^48")
    return (ord(_ERROR_CHAR) << (_INDEX_BITS + 8)) | (sat << _INDEX_BITS) | k


def describe_key(key: int) -> str:
    """Human-readable ``x[uav 0, k 17]`` or ``g[sat 5, k 17]`` (gtsam's own formatter prints
    LabeledSymbols badly)."""
    s = gtsam.LabeledSymbol(key)
    if chr(s.chr()) == _ERROR_CHAR:
        return f"{_ERROR_CHAR}[sat {s.label()}, k {s.index()}]"
    return f"{chr(s.chr())}[uav {s.label() - _BASE}, k {s.index()}]"
