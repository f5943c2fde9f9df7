"""Collision of the car's rectangular footprint with the occupancy grid: what the
simulator reports as a crash and what the supervisor's predictions test, so it sits
with the vehicle model, beside both.

Exact: the footprint collides when it overlaps the interior of an occupied cell (or
leaves the map), by the separating-axis test between the rotated rectangle and each
cell square.  The distance transform rejects the common case (far from every wall)
with one lookup.  Unlike the gym's scan-based time-to-collision test it does not flag
a car that merely drives close to a wall.
"""

from __future__ import annotations

import math

from shared.jit import jit


_SQRT2 = math.sqrt(2.0)


@jit
def footprint_collides(dist, res, x, y, yaw, half_length, half_width):
    """True when the rectangle centred at map-frame (x, y), heading yaw, touches a wall."""
    rows, cols = dist.shape
    col = int(math.floor(x / res))
    row = int(math.floor(y / res))
    radius = math.sqrt(half_length * half_length + half_width * half_width)
    if 0 <= row < rows and 0 <= col < cols and dist[row, col] - _SQRT2 * res > radius:
        return False
    ux, uy = math.cos(yaw), math.sin(yaw)       # along the car
    vx, vy = -uy, ux                            # across the car
    ext_x = half_length * abs(ux) + half_width * abs(vx)
    ext_y = half_length * abs(uy) + half_width * abs(vy)
    c0 = int(math.floor((x - ext_x) / res))
    c1 = int(math.floor((x + ext_x) / res))
    r0 = int(math.floor((y - ext_y) / res))
    r1 = int(math.floor((y + ext_y) / res))
    half = 0.5 * res
    cell_u = half * (abs(ux) + abs(uy))         # a cell's half-extent along u and v
    cell_v = half * (abs(vx) + abs(vy))
    for r in range(r0, r1 + 1):
        for c in range(c0, c1 + 1):
            if 0 <= r < rows and 0 <= c < cols and dist[r, c] > 0.0:
                continue
            cx = (c + 0.5) * res - x
            cy = (r + 0.5) * res - y
            # axes x and y: overlap of the footprint's box and the cell
            if abs(cx) >= ext_x + half or abs(cy) >= ext_y + half:
                continue
            # axes u and v: the car's own axes
            if abs(cx * ux + cy * uy) >= half_length + cell_u:
                continue
            if abs(cx * vx + cy * vy) >= half_width + cell_v:
                continue
            return True
    return False


def map_frame(track, half_length: float, half_width: float) -> tuple:
    """What `collides_at` needs to test a world-frame pose on `track`'s grid: the map
    origin (x, y, cos and sin of its yaw, the yaw) and the footprint's half extents."""
    ox, oy, yaw0 = (float(v) for v in track.origin)
    return (ox, oy, math.cos(yaw0), math.sin(yaw0), yaw0, float(half_length), float(half_width))


@jit
def collides_at(dist, res, frame, x, y, yaw):
    """`footprint_collides` for a world-frame pose (`frame` from `map_frame`)."""
    ox, oy, c, sn, yaw0, half_length, half_width = frame
    dx, dy = x - ox, y - oy
    return footprint_collides(dist, res, c * dx + sn * dy, -sn * dx + c * dy, yaw - yaw0, half_length, half_width)
