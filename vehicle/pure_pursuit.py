"""Pure pursuit on the track's centerline: the first driver, and the supervisor's fallback."""

from __future__ import annotations

import math

import numba
import numpy as np

from shared.track import PROJECT_WINDOW, Track, project

LOOKAHEAD = 1.5   # m


@numba.njit(cache=True)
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


class PurePursuit:
    """Pure pursuit bound to a track; remembers where it last was on the centerline."""

    def __init__(self, track: Track, lookahead: float = LOOKAHEAD, wheelbase: float = 0.3302,
                 max_steer: float = 0.4189):
        self.path, self.arc = track.centerline, track.arc
        self.lookahead, self.wheelbase, self.max_steer = lookahead, wheelbase, max_steer
        self.hint = -1

    def reset(self) -> None:
        self.hint = -1

    def steer(self, x: float, y: float, yaw: float) -> float:
        steer, self.hint = pure_pursuit(x, y, yaw, self.path, self.arc, self.hint,
                                        self.lookahead, self.wheelbase, self.max_steer)
        return steer
