"""Swarm simulator: truth trajectories, IMU, GNSS and UWB measurements."""

from fgnav.sim.budget import check_memory, dataset_bytes
from fgnav.sim.simulate import simulate

__all__ = ["simulate", "check_memory", "dataset_bytes"]
