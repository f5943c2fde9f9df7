"""The simulated car: the shared vehicle model at 100 Hz, a ray-marched LiDAR and an
exact footprint collision test, behind a Gymnasium-style `reset`/`step`."""

from vehicle.sim.car import SimCar, SimConfig

__all__ = ["SimCar", "SimConfig"]
