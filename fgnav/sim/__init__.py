"""Swarm simulator: truth trajectories, IMU, GNSS and UWB measurements."""

from fgnav.sim.simulate import simulate

__all__ = ["simulate"]
