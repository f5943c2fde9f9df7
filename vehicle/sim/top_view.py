"""A top view of the track, the car and its scan as an RGB array (numpy only).

What the Gymnasium env's `render_mode="rgb_array"` returns, so video wrappers can record
a run without a display or a plotting library.  The track image is drawn once; each
frame copies it and paints the LiDAR hits and the car's footprint.
"""

from __future__ import annotations

import math

import numpy as np

from shared.track import Track

WALL, FREE, CENTERLINE = (60, 60, 60), (235, 235, 235), (190, 190, 200)
CAR, SCAN = (30, 90, 220), (220, 40, 40)


class TopView:
    """Frames of `track` at most `max_pixels` on the longer side (grid cells are pooled
    to fit: a 2000-cell map is drawn at 1 pixel per 4 cells)."""

    def __init__(self, track: Track, max_pixels: int = 640):
        self.track = track
        rows, cols = track.free.shape
        self.pool = max(1, math.ceil(max(rows, cols) / max_pixels))
        free = track.free[::-1][::self.pool, ::self.pool]          # row 0 at the top: largest y
        self.height, self.width = free.shape
        image = np.where(free[..., None], np.uint8(FREE), np.uint8(WALL)).astype(np.uint8)
        pts = _densify(track.centerline, track.resolution * self.pool)
        r, c = self.pixels(pts[:, 0], pts[:, 1])
        ok = self._inside(r, c)
        image[r[ok], c[ok]] = CENTERLINE
        self.background = image

    def pixels(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Image (row, col) of world points."""
        mx, my = self.track.world_to_map(x, y)
        cell = self.track.resolution * self.pool
        col = np.floor(np.asarray(mx) / cell).astype(np.int64)
        row = self.height - 1 - np.floor(np.asarray(my) / cell).astype(np.int64)
        return row, col

    def frame(self, pose: tuple[float, float, float], scan: np.ndarray, angle_min: float,
              angle_increment: float, max_range: float, half_length: float, half_width: float,
              every: int = 4) -> np.ndarray:
        """(H, W, 3) uint8: the car at world `pose`, every `every`-th beam's hit (beams
        near the scanner's `max_range` hit nothing and are left out)."""
        image = self.background.copy()
        x, y, yaw = pose
        ranges = np.asarray(scan, dtype=np.float64)[::every]
        angles = yaw + angle_min + angle_increment * every * np.arange(len(ranges))
        hit = np.isfinite(ranges) & (ranges > 0) & (ranges < 0.99 * max_range)
        r, c = self.pixels(x + ranges[hit] * np.cos(angles[hit]), y + ranges[hit] * np.sin(angles[hit]))
        for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):        # a 2x2 dot
            ok = self._inside(r + dr, c + dc)
            image[r[ok] + dr, c[ok] + dc] = SCAN
        self._paint_car(image, x, y, yaw, half_length, half_width)
        return image

    def _paint_car(self, image, x, y, yaw, half_length, half_width) -> None:
        """Fill the footprint: the pixels whose centres lie inside the rectangle (at least
        the one under the car's centre, so a car smaller than a pixel still shows)."""
        cell = self.track.resolution * self.pool
        reach = math.hypot(half_length, half_width) / cell + 1
        r0, c0 = self.pixels(x, y)
        rows = np.arange(int(r0 - reach), int(r0 + reach) + 1)
        cols = np.arange(int(c0 - reach), int(c0 + reach) + 1)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        # pixel centres back to world offsets from the car (the map frame's rotation undone)
        dmx, dmy = (cc - c0) * cell, (r0 - rr) * cell
        heading = yaw - self.track.origin[2]
        along = math.cos(heading) * dmx + math.sin(heading) * dmy
        across = -math.sin(heading) * dmx + math.cos(heading) * dmy
        fill = ((np.abs(along) <= half_length) & (np.abs(across) <= half_width)) | ((rr == r0) & (cc == c0))
        fill &= self._inside(rr, cc)
        image[rr[fill], cc[fill]] = CAR

    def _inside(self, r, c):
        return (r >= 0) & (r < self.height) & (c >= 0) & (c < self.width)


def _densify(path: np.ndarray, spacing: float) -> np.ndarray:
    """Points along the closed polyline `path`, at most `spacing` apart."""
    a, b = path, np.roll(path, -1, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(*(b - a).T) / spacing).astype(np.int64))
    t = np.concatenate([np.arange(k) / k for k in n])
    i = np.repeat(np.arange(len(path)), n)
    return a[i] + (b[i] - a[i]) * t[:, None]
