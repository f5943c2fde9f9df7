"""Pure pursuit on the track's centerline: the first driver, and the supervisor's fallback."""

from __future__ import annotations

import math

import numpy as np

from shared.jit import jit
from shared.track import PROJECT_WINDOW, Track, project

LOOKAHEAD = 1.5   # m
# on a raceline at racing speed: lookahead RACE_LOOKAHEAD + RACE_GAIN x speed, and the speed
# target the profile RACE_LEAD s ahead (vehicle/drivers.py, the supervisor's fallback)
RACE_LOOKAHEAD, RACE_GAIN, RACE_LEAD = 0.5, 0.15, 0.3


@jit
def pure_pursuit(x, y, yaw, path, arc, hint, lookahead, wheelbase, max_steer):
    """Steering toward the path point `lookahead` m of arc ahead of the nearest point.

    Returns (steering angle, nearest segment) so the caller can pass the segment back
    as the next hint.
    """
    s, i, _ = project(x, y, path, arc, hint, PROJECT_WINDOW)
    n = path.shape[0]
    length = arc[n]
    target = s + lookahead
    if target >= length:
        target -= length
    j = np.searchsorted(arc, target, side="right") - 1
    if j >= n:
        j = n - 1
    k = (j + 1) % n
    t = (target - arc[j]) / (arc[j + 1] - arc[j])
    tx = path[j, 0] + t * (path[k, 0] - path[j, 0])
    ty = path[j, 1] + t * (path[k, 1] - path[j, 1])
    dx, dy = tx - x, ty - y
    dist = math.sqrt(dx * dx + dy * dy)
    if dist < 1e-6:
        return 0.0, i
    alpha = math.atan2(dy, dx) - yaw
    steer = math.atan(2.0 * wheelbase * math.sin(alpha) / dist)
    return min(max_steer, max(-max_steer, steer)), i


@jit
def profile_speed(arc, profile, s, speed, lead):
    """The speed profile's value `lead` s ahead of arc length `s` at `speed` (at least
    1 m/s ahead), round the lap: what a raceline follower brakes for before a corner."""
    ahead = (s + lead * max(speed, 1.0)) % arc[arc.shape[0] - 1]
    return profile[min(np.searchsorted(arc, ahead, side="right") - 1, profile.shape[0] - 1)]


class PurePursuit:
    """Pure pursuit bound to a track's centerline (or `path`, with its arc lengths);
    remembers where it last was.  The lookahead grows with speed by `gain` s, so a fast
    car looks far enough ahead to stay stable and not so far that it cuts corners."""

    def __init__(self, track: Track, lookahead: float = LOOKAHEAD, wheelbase: float = 0.3302,
                 max_steer: float = 0.4189, path: tuple[np.ndarray, np.ndarray] | None = None, gain: float = 0.0):
        self.path, self.arc = path if path is not None else (track.centerline, track.arc)
        self.lookahead, self.wheelbase, self.max_steer, self.gain = lookahead, wheelbase, max_steer, gain
        self.hint = -1

    def reset(self) -> None:
        self.hint = -1

    def steer(self, x: float, y: float, yaw: float, speed: float = 0.0) -> float:
        steer, self.hint = pure_pursuit(x, y, yaw, self.path, self.arc, self.hint,
                                        self.lookahead + self.gain * speed, self.wheelbase, self.max_steer)
        return steer

    def locate(self, x: float, y: float) -> tuple[float, float, float]:
        """(arc length, distance, the path's heading) of (x, y)'s nearest point on the
        path (searched near the last steering point)."""
        s, i, d2 = project(x, y, self.path, self.arc, self.hint, PROJECT_WINDOW)
        a, b = self.path[i], self.path[(i + 1) % len(self.path)]
        return s, math.sqrt(d2), math.atan2(b[1] - a[1], b[0] - a[0])
