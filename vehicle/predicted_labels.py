"""Predicted transitions: what a candidate action the supervisor accepts would lead to.

A rejected candidate is an exact label (-1, terminal: under the paper's reformulation
taking it *is* the end of the episode), but an accepted one is worth its progress and
what follows, which a label cannot say.  The supervisor's model knows where the car
would be one period after the candidate (`Supervisor.predict`), and the map says what
the agent would see there, so the candidate becomes a transition of its own, Dyna-style:

    obs, candidate, reward = progress along the centerline (m) x progress_per_m, predicted next obs

The predicted observation is the agent's: its 20 beams cast on the map from the
predicted pose (`shared.lidar`, no noise), then the predicted speed and steering
(`shared.policy.racing_observation`).  Without these, only the actions the car drove
have positive value, and a critic that sees -1 for most fast candidates and nothing for
the safe fast ones learns to crawl.
"""

from __future__ import annotations

import numpy as np

from shared.lidar import cast, step_grid
from shared.observation import OBS_BEAMS, OBS_FOV, OBS_SCALE
from shared.policy import racing_observation
from shared.track import Track
from shared.vehicle_model import SPEED, STEER, X, Y, YAW


class PredictedTransitions:
    """Next observations and progress of predicted states on one track."""

    def __init__(self, track: Track):
        self.track = track
        self._grid = step_grid(track.free)
        angles = np.linspace(-OBS_FOV / 2, OBS_FOV / 2, OBS_BEAMS)
        self._cos, self._sin = np.cos(angles), np.sin(angles)
        self._cells = np.empty(OBS_BEAMS)
        self._hint = -1

    def beams(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The agent's 20 beams (range / 10 m, in [0, 1]) from a world pose."""
        t = self.track
        mx, my = t.world_to_map(x, y)
        res = t.resolution
        cast(self._grid, float(mx) / res, float(my) / res, yaw - t.origin[2], self._cos, self._sin,
             OBS_SCALE / res, self._cells)
        return np.clip(self._cells * res / OBS_SCALE, 0.0, 1.0).astype(np.float32)

    def observations(self, states: np.ndarray, top_speed: float, scale: float) -> np.ndarray:
        """A racing policy's observation at each predicted state (rows of the model's state)."""
        return np.array([racing_observation(self.beams(s[X], s[Y], s[YAW]), s[SPEED], s[STEER], top_speed, scale)
                         for s in states], dtype=np.float32).reshape(len(states), -1)

    def progress(self, pose: tuple[float, float, float], states: np.ndarray) -> np.ndarray:
        """Centerline metres from `pose` to each predicted state (negative: backwards)."""
        t = self.track
        s0, self._hint = t.progress(pose[0], pose[1], self._hint)
        ds = np.array([t.progress(s[X], s[Y], self._hint)[0] for s in states]) - s0
        return (ds + t.length / 2) % t.length - t.length / 2       # across the start line either way
