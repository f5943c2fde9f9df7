"""LiDAR ranges and footprint collisions on synthetic maps with known geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.track import Track
from shared.collision import footprint_collides
from shared.lidar import Lidar, step_grid

RES = 0.05


def _box_room(width=8.0, height=6.0, pad=1.0) -> Track:
    """Free rectangle [0, width] x [0, height] (world), walls around it."""
    cols, rows = int((width + 2 * pad) / RES), int((height + 2 * pad) / RES)
    xs = (np.arange(cols) + 0.5) * RES - pad
    ys = (np.arange(rows) + 0.5) * RES - pad
    free = (ys[:, None] > 0) & (ys[:, None] < height) & (xs[None, :] > 0) & (xs[None, :] < width)
    center = np.array([[1.0, 1.0], [width - 1, 1.0], [width - 1, height - 1], [1.0, height - 1]])
    return Track("room", free, RES, (-pad, -pad, 0.0), center, np.ones((4, 2)))


def _wall_distance(x, y, angle, width=8.0, height=6.0) -> float:
    c, s = math.cos(angle), math.sin(angle)
    ts = []
    if c > 1e-12: ts.append((width - x) / c)
    if c < -1e-12: ts.append(-x / c)
    if s > 1e-12: ts.append((height - y) / s)
    if s < -1e-12: ts.append(-y / s)
    return min(ts)


def test_beam_ranges_equal_geometric_distance_within_one_cell():
    room = _box_room()
    grid = step_grid(room.free)
    lidar = Lidar(beams=1080, noise_std=0.0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        x, y, yaw = rng.uniform(0.5, 7.5), rng.uniform(0.5, 5.5), rng.uniform(-math.pi, math.pi)
        mx, my = room.world_to_map(x, y)
        ranges = lidar.scan(grid, RES, float(mx), float(my), yaw)
        truth = np.array([_wall_distance(x, y, yaw + a) for a in lidar.angles])
        assert np.abs(ranges - truth).max() <= RES


def test_max_range_when_nothing_is_hit():
    free = np.ones((200, 1400), dtype=bool)   # 10 m x 70 m of open space
    grid = step_grid(free)
    lidar = Lidar(beams=3, fov=0.02, max_range=30.0, noise_std=0.0)
    ranges = lidar.scan(grid, RES, 1.0, 5.0, 0.0)
    assert np.allclose(ranges, 30.0)


def test_noise_is_gaussian_with_the_configured_sigma_and_seeded():
    room = _box_room()
    grid = step_grid(room.free)
    lidar = Lidar(noise_std=0.01)
    clean = lidar.scan(grid, RES, 5.0, 4.0, 0.3)
    samples = np.stack([lidar.scan(grid, RES, 5.0, 4.0, 0.3, np.random.default_rng(7)) for _ in range(2)])
    assert np.array_equal(samples[0], samples[1]), "same seed, same noise"
    rng = np.random.default_rng(1)
    err = np.concatenate([lidar.scan(grid, RES, 5.0, 4.0, 0.3, rng) - clean for _ in range(50)])
    assert abs(err.mean()) < 0.001 and err.std() == pytest.approx(0.01, rel=0.05)


def _wall_from_column(col: int) -> tuple[np.ndarray, float]:
    """Columns >= col are wall; returns the distance grid (m) and the wall's x."""
    free = np.ones((120, 2000), dtype=bool)
    free[:, col:] = False
    from scipy.ndimage import distance_transform_edt
    return (distance_transform_edt(np.pad(free, 1))[1:-1, 1:-1] * RES).astype(np.float32), col * RES


@pytest.mark.parametrize("yaw", [0.0, 0.5, -1.1, 2.0])
def test_collision_fires_exactly_when_a_corner_crosses_the_wall(yaw):
    dist, wall_edge = _wall_from_column(120)          # the wall starts at x = 6.0
    hl, hw = 0.29, 0.155
    # the footprint's largest x is at a corner: centre x + hl|cos| + hw|sin|
    reach = hl * abs(math.cos(yaw)) + hw * abs(math.sin(yaw))
    y = 3.0
    for eps in (1e-3, 1e-6):
        assert not footprint_collides(dist, RES, wall_edge - reach - eps, y, yaw, hl, hw)
        assert footprint_collides(dist, RES, wall_edge - reach + eps, y, yaw, hl, hw)


def test_driving_alongside_a_wall_is_not_a_collision():
    dist, wall_edge = _wall_from_column(120)
    # parallel to the wall, 1 cm away: the gym's scan-based test would flag this
    assert not footprint_collides(dist, RES, wall_edge - 0.155 - 0.01, 3.0, math.pi / 2, 0.29, 0.155)


def test_leaving_the_map_is_a_collision():
    dist, _ = _wall_from_column(2000)
    assert footprint_collides(dist, RES, 0.1, 3.0, 0.0, 0.29, 0.155)
