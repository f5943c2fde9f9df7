"""A 2-D LiDAR by ray marching on the Euclidean distance transform of the map.

Each beam advances by a lower bound on its distance to the nearest wall, read from a
precomputed step grid (the cell's distance transform less one cell diagonal, at least
half a cell), so open space costs few steps.  When it lands in a wall cell, the slab
method gives where the ray entered that cell.  Several beams march side by side so that
their memory loads overlap: latency, not arithmetic, bounds the speed.  The grid has a
one-cell wall border and steps never cross a wall, so no position needs clamping.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import distance_transform_edt

from shared.jit import jit

_LANES = 8           # beams marched together
_MIN_STEP = 0.5      # cells


def step_grid(free: np.ndarray) -> np.ndarray:
    """Safe step (cells) from anywhere in each cell, 0 on walls; padded with a wall border."""
    d = distance_transform_edt(np.pad(free, 1))
    return np.where(d > 0, np.maximum(d - math.sqrt(2.0), _MIN_STEP), 0.0).astype(np.float32)


@jit(fastmath=True, boundscheck=False)
def cast(grid, x, y, yaw, cos_rel, sin_rel, max_range, out):
    """Ranges (cells) of beams at angles yaw + rel from (x, y) into `out`.

    Lengths are in cells of the unpadded map; `grid` comes from `step_grid`.
    """
    cy, sy = math.cos(yaw), math.sin(yaw)
    x = min(max(x + 1.0, 0.5), grid.shape[1] - 1.5)
    y = min(max(y + 1.0, 0.5), grid.shape[0] - 1.5)
    n = cos_rel.shape[0]
    # every beam starts at the edge of the free disc around the scanner
    t0 = max(grid[int(y), int(x)] - 1.0, 0.0)
    cs = np.empty(_LANES)
    ss = np.empty(_LANES)
    ts = np.full(_LANES, t0)
    beam = np.full(_LANES, -1, dtype=np.int64)
    nxt = 0
    live = 0
    for k in range(_LANES):
        if nxt < n:
            cs[k] = cy * cos_rel[nxt] - sy * sin_rel[nxt]
            ss[k] = sy * cos_rel[nxt] + cy * sin_rel[nxt]
            beam[k] = nxt
            nxt += 1
            live += 1
    while live > 0:
        for k in range(_LANES):
            b = beam[k]
            if b < 0:
                continue
            t, c, s = ts[k], cs[k], ss[k]
            ix = int(x + t * c)
            iy = int(y + t * s)
            d = grid[iy, ix]
            if d > 0.0 and t < max_range:
                ts[k] = t + d
                continue
            if t >= max_range:
                out[b] = max_range
            else:
                # entry into the wall cell: the later slab entry, within the last
                # (minimum) step, which is the only kind that reaches a wall
                tx = -1e30
                ty = -1e30
                if c > 1e-12:
                    tx = (ix - x) / c
                elif c < -1e-12:
                    tx = (ix + 1.0 - x) / c
                if s > 1e-12:
                    ty = (iy - y) / s
                elif s < -1e-12:
                    ty = (iy + 1.0 - y) / s
                out[b] = min(t, max(t - _MIN_STEP, tx, ty, 0.0))
            if nxt < n:
                cs[k] = cy * cos_rel[nxt] - sy * sin_rel[nxt]
                ss[k] = sy * cos_rel[nxt] + cy * sin_rel[nxt]
                ts[k] = t0
                beam[k] = nxt
                nxt += 1
            else:
                beam[k] = -1
                live -= 1


@jit
def to_metres(cells, resolution, noise, offset, noise_std, max_range, out):
    """Cells to metres plus Gaussian noise read from a table at `offset`, clipped."""
    mask = noise.shape[0] - 1
    for b in range(cells.shape[0]):
        r = cells[b] * resolution + noise_std * noise[(offset + b) & mask]
        out[b] = min(max(r, 0.0), max_range)


class Lidar:
    """A planar scanner: `beams` rays evenly over `fov` (rad), centred ahead.

    Noise comes from a table of 2^18 standard normals drawn once from the seeded
    generator and read at a random offset per scan: Gaussian per beam, reproducible per
    seed, and ~1 µs instead of drawing 1080 fresh samples each scan.
    """

    NOISE_TABLE = 1 << 18

    def __init__(self, beams: int = 1080, fov: float = 4.7, max_range: float = 30.0,
                 noise_std: float = 0.01):
        self.beams, self.fov, self.max_range, self.noise_std = beams, fov, max_range, noise_std
        self.angles = np.linspace(-fov / 2, fov / 2, beams)
        self.angle_min = float(self.angles[0])
        self.angle_increment = float(self.angles[1] - self.angles[0]) if beams > 1 else 0.0
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)
        self._cells = np.empty(beams, dtype=np.float64)
        self._noise = np.zeros(self.NOISE_TABLE, dtype=np.float32)
        self._rng: np.random.Generator | None = None

    def scan(self, grid: np.ndarray, resolution: float, x: float, y: float, yaw: float,
             rng: np.random.Generator | None = None) -> np.ndarray:
        """float32 ranges (m) from a map-frame pose (m); Gaussian noise when `rng` is given."""
        cast(grid, x / resolution, y / resolution, yaw, self._cos, self._sin,
             self.max_range / resolution, self._cells)
        ranges = np.empty(self.beams, dtype=np.float32)
        std, offset = 0.0, 0
        if rng is not None and self.noise_std > 0:
            if rng is not self._rng:
                self._rng = rng
                self._noise = rng.standard_normal(self.NOISE_TABLE, dtype=np.float32)
            std, offset = self.noise_std, int(rng.integers(self.NOISE_TABLE))
        to_metres(self._cells, resolution, self._noise, offset, std, self.max_range, ranges)
        return ranges
