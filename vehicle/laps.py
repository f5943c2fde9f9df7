"""Laps and progress from the localised pose, for a platform that does not count them.

The simulator knows when the car completes a lap; the real car does not.  `LapCounting`
wraps such a platform and adds what the actor reads from `Sensors.info`: `progress_m`
(metres along the centerline since the first pose, unwrapped) and `lap_completed`
(True in the one reading whose pose completed a lap), with the simulator's lap rule
(`shared.track.LapCounter`: driving backwards over the line counts nothing).
"""

from __future__ import annotations

import math

from shared.track import LapCounter, Track
from vehicle.platform import Sensors

_SEARCH_ALL_M = 2.0      # a pose that moved further (a relocalisation) is projected on the whole loop


class LapCounting:
    """The wrapped platform with laps in its sensors(); anything else (drive, close,
    wait_ready, stop, stats) is the wrapped platform's."""

    def __init__(self, platform, track: Track):
        self.platform, self.track = platform, track
        self.counter = LapCounter(track.length)
        self._pose: tuple | None = None
        self._hint = -1

    def sensors(self) -> Sensors:
        s = self.platform.sensors()
        lap = False
        if math.isfinite(s.pose_age) and s.pose != self._pose:
            x, y = s.pose[0], s.pose[1]
            if self._pose is None or math.hypot(x - self._pose[0], y - self._pose[1]) > _SEARCH_ALL_M:
                self._hint = -1
            progress, self._hint = self.track.progress(x, y, self._hint)
            if self._pose is None:
                self.counter.reset(progress)
            else:
                lap = self.counter.update(progress)
            self._pose = s.pose
        s.info["progress_m"] = self.counter.total
        s.info["lap_completed"] = lap
        return s

    def __getattr__(self, name):
        return getattr(self.platform, name)
