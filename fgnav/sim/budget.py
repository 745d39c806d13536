"""How much memory a simulation needs, checked against the machine before it starts."""

from __future__ import annotations

import os

from fgnav.config import ScenarioError
from fgnav.scenario import Scenario

__all__ = ["dataset_bytes", "available_bytes", "check_memory"]

_FLOATS_PER_IMU_SAMPLE = 31
"""Float64 values kept per UAV and IMU sample: measured gyro and accel (6), their ideal values
(6), position ECEF and geodetic (6), velocity (3), attitude quaternion (4), gyro and accel biases
(6)."""

_PEAK_FACTOR = 2.0
"""Peak memory of a simulation (temporaries, the file being written) over its dataset's size."""


def dataset_bytes(s: Scenario) -> int:
    """Size [bytes] of the dataset ``s`` simulates (IMU-rate arrays dominate)."""
    k = int(s.duration_s * s.imu.rate_hz) + 1
    return s.n_uavs * k * _FLOATS_PER_IMU_SAMPLE * 8


def available_bytes() -> int | None:
    """Memory available to a new process [bytes] (``MemAvailable``), None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


def check_memory(s: Scenario) -> None:
    """Refuse (``ScenarioError`` on ``duration_s``) a simulation whose estimated peak memory
    exceeds the memory available now; the message gives the estimate."""
    need = _PEAK_FACTOR * dataset_bytes(s)
    have = available_bytes()
    if have is not None and need > have:
        raise ScenarioError(
            "duration_s", f"simulating {s.duration_s:g} s of {s.n_uavs} UAVs at"
            f" {s.imu.rate_hz:g} Hz needs about {need / 2**30:.1f} GiB, and"
            f" {have / 2**30:.1f} GiB is available: shorten the run or use fewer UAVs")
