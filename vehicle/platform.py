"""What the actor drives: a platform gives the latest sensors and takes a drive command.

The simulated car and the ROS 2 car implement the same two calls, so the actor's
control loop is the same code on both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from shared.observation import beam_indices, observe


@dataclass
class Sensors:
    """The newest readings.  Ages are seconds since each reading arrived."""

    ranges: np.ndarray                      # float32 LiDAR ranges (m)
    angle_min: float                        # rad, first beam
    angle_increment: float                  # rad between beams
    pose: tuple[float, float, float]        # x, y, yaw in the map frame (from localisation)
    speed: float                            # m/s
    steering: float                         # rad, the steering angle now
    scan_age: float = 0.0
    pose_age: float = 0.0
    yaw_rate: float | None = None           # rad/s, measured (a gyro), with the pose; None: not measured
    info: dict = field(default_factory=dict)  # platform extras (the simulator: collision, laps, ...)

    def observation(self) -> np.ndarray:
        """The agent's 20-beam observation, chosen by angle."""
        return observe(self.ranges, beam_indices(self.angle_min, self.angle_increment, len(self.ranges)))


class Platform(Protocol):
    def sensors(self) -> Sensors:
        """The latest sensors; never blocks."""

    def drive(self, steering: float, speed: float) -> None:
        """Command steering (rad) and speed (m/s); never blocks."""

    def close(self) -> None:
        ...
