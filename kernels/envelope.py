"""A racing kernel against the track's racing line: the speed envelope (the highest speed
the kernel holds safe along the centerline) and how much of the raceline's (pose, speed)
profile lies inside the kernel - the measure of whether a kernel is too conservative to
race under."""

from __future__ import annotations

import numpy as np

from kernels.kernel import Kernel
from shared.track import Track


def path_states(points: np.ndarray, wheelbase: float, baseline: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Heading (rad) and steering angle (rad) along a closed path: the direction between
    the points about `baseline` (m) behind and ahead, and the kinematic angle
    atan(wheelbase x curvature) of the circle through them and the point (what a car
    following the path steers, give or take its slip; over a metre, as a raceline's
    points 0.2 m apart carry centimetres of jitter)."""
    seg = np.hypot(*np.diff(np.vstack([points, points[:1]]), axis=0).T)
    k = max(1, int(round(baseline / max(float(np.median(seg)), 1e-9))))
    ahead, behind = np.roll(points, -k, axis=0), np.roll(points, k, axis=0)
    d = ahead - behind
    yaw = np.arctan2(d[:, 1], d[:, 0])
    a, b, c = points - behind, ahead - points, ahead - behind
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    lengths = np.hypot(*a.T) * np.hypot(*b.T) * np.hypot(*c.T)
    curvature = 2.0 * cross / np.maximum(lengths, 1e-12)      # of the circle through the three points
    return yaw, np.arctan(wheelbase * curvature)


def speed_envelope(kernel: Kernel, track: Track) -> np.ndarray:
    """[centerline point]: the highest speed level at which the car on the centerline,
    facing along it and steering its curve, is a safe state (0: none is)."""
    yaw, steer = path_states(track.centerline, kernel.vehicle.wheelbase)
    levels = kernel.params.speed_levels()
    out = np.zeros(len(yaw))
    for i, ((x, y), h, s) in enumerate(zip(track.centerline, yaw, steer)):
        for v in levels[::-1]:
            if kernel.contains(x, y, h, s, v):
                out[i] = v
                break
    return out


def raceline_coverage(kernel: Kernel, track: Track) -> dict:
    """How much of the raceline's profile is inside the kernel: the share of its points
    whose state - pose along the line, its steering, its speed (looked up at the level at
    or above it) - is safe; by speed band too."""
    if track.raceline is None or track.raceline_speed is None:
        return {"points": 0}
    yaw, steer = path_states(track.raceline, kernel.vehicle.wheelbase)
    speed = track.raceline_speed
    inside = np.array([kernel.contains(x, y, h, s, v) for (x, y), h, s, v in zip(track.raceline, yaw, steer, speed)])
    levels = kernel.params.speed_levels()
    band = np.searchsorted(levels, speed - 1e-6)          # the level each point is looked up at
    by_level = {f"{levels[i]:g}": {"points": int((band == i).sum()),
                                   "inside": round(float(inside[band == i].mean()), 4) if (band == i).any() else None}
                for i in range(len(levels))}
    return {"points": int(len(inside)), "inside": round(float(inside.mean()), 4),
            "max_speed": round(float(speed.max()), 3), "by_level": by_level,
            "outside_at": [int(i) for i in np.flatnonzero(~inside)[:20]]}


def centerline_profile(track: Track) -> tuple[np.ndarray, np.ndarray]:
    """The raceline's speed profile placed along the centerline: (arc length of each
    raceline point's nearest centerline point, its speed), sorted by arc length."""
    c, r = track.centerline, track.raceline
    near = np.empty(len(r), dtype=np.int64)
    for i in range(0, len(r), 256):                       # nearest centerline point, in blocks
        d = ((r[i:i + 256, None, :] - c[None, :, :]) ** 2).sum(axis=2)
        near[i:i + 256] = d.argmin(axis=1)
    s = track.arc[near]
    order = np.argsort(s, kind="stable")
    return s[order], track.raceline_speed[order]

