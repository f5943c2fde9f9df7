"""The simulator sees a crash where it happens: the footprint is tested after every
physics step, not once per agent step, so a fast car is stopped at the wall and cannot
pass a corner between two tests."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.collision import collides_at, footprint_collides, map_frame
from shared.track import Track
from shared.vehicle_model import RK4, STATE_SIZE, VehicleParams, advance, advance_until_contact, initial_state
from vehicle.sim import SimCar, SimConfig

RES = 0.05
HALF_LEN, HALF_WID = VehicleParams().length / 2, VehicleParams().width / 2
WALL_X = 20.0          # the far wall of the corridor


def _corridor(post: tuple[float, float] | None = None) -> Track:
    """Free corridor [0, 20] x [0, 4] m with walls around it; `post` = (x0, x1) adds a
    block of wall from the top wall down to y = 2.1, between x0 and x1."""
    pad, width, height = 1.0, WALL_X, 4.0
    cols, rows = int(round((width + 2 * pad) / RES)), int(round((height + 2 * pad) / RES))
    xs = (np.arange(cols) + 0.5) * RES - pad
    ys = (np.arange(rows) + 0.5) * RES - pad
    free = (ys[:, None] > 0) & (ys[:, None] < height) & (xs[None, :] > 0) & (xs[None, :] < width)
    if post is not None:
        free &= ~((ys[:, None] > 2.1) & (xs[None, :] > post[0]) & (xs[None, :] < post[1]))
    center = np.array([[1.0, 1.0], [width - 1, 1.0], [width - 1, height - 1], [1.0, height - 1]])
    return Track("corridor", free, RES, (-pad, -pad, 0.0), center, np.ones((4, 2)))


def _drive_straight(track: Track, speed: float, x0: float, steps: int = 400):
    """Drive along y = 2 from x0 at `speed`; the info of every step, up to a crash."""
    car = SimCar(track, SimConfig(speed=speed, lidar_noise=0.0))
    car.reset(seed=0, options={"pose": (x0, 2.0, 0.0)})
    infos = []
    for _ in range(steps):
        _, _, terminated, _, info = car.step(0.0)
        infos.append(info)
        if terminated:
            break
    return infos


@pytest.mark.parametrize("speed", [2.0, 5.0, 8.0])
def test_a_head_on_crash_is_reported_at_the_wall_not_inside_it(speed):
    track = _corridor()
    for x0 in np.linspace(1.0, 1.5, 6):             # the wall at every phase of an agent step
        infos = _drive_straight(track, speed, x0)
        assert infos[-1]["collision"], "the car reached the wall"
        inside = infos[-1]["true_pose"][0] + HALF_LEN - WALL_X
        # touching, and at most one physics step (plus a cell) past first contact
        assert 0.0 < inside <= speed * 0.01 + RES
        assert not any(info["collision"] for info in infos[:-1])


def test_a_corner_passed_between_two_agent_steps_is_caught():
    # At 8 m/s the car moves 0.8 m per agent step and is 0.58 m long: between the
    # footprints of two agent steps lies a 0.22 m gap.  A post 0.1 m wide sticking 5.5 cm
    # into the car's side of the corridor, in that gap, was never seen by a test once per
    # agent step.
    post = (3.75, 3.85)
    open_run = _drive_straight(_corridor(), 8.0, 1.0, steps=6)
    with_post = _corridor(post)
    seen_per_agent_step = [footprint_collides(with_post.distance, RES, *with_post.world_to_map(*i["true_pose"][:2]),
                                              i["true_pose"][2], HALF_LEN, HALF_WID) for i in open_run]
    assert not any(seen_per_agent_step), "the old once-per-step test misses the post"
    infos = _drive_straight(with_post, 8.0, 1.0, steps=6)
    assert infos[-1]["collision"] and len(infos) == 4
    x = infos[-1]["true_pose"][0]
    assert post[0] < x + HALF_LEN <= post[0] + 8.0 * 0.01 + RES      # stopped at the post's face


def test_checked_advance_is_advance_until_the_contact():
    track = _corridor()
    p = VehicleParams().array()
    frame = map_frame(track, HALF_LEN, HALF_WID)
    targets = np.linspace(-0.3, 0.3, 10)
    free_run, checked = initial_state(3.0, 2.0, 0.2, speed=5.0), initial_state(3.0, 2.0, 0.2, speed=5.0)
    trace = np.empty((10, STATE_SIZE))
    advance(free_run, targets, 5.0, p, 0.01, RK4)
    assert advance_until_contact(checked, targets, 5.0, p, 0.01, RK4, track.distance, RES, frame, trace) == -1
    assert np.array_equal(free_run, checked) and np.array_equal(trace[-1], checked)
    # into the wall: stops at the first step that touches it, the state is that step's
    state = initial_state(WALL_X - HALF_LEN - 0.12, 2.0, 0.0, speed=5.0)
    hit = advance_until_contact(state, np.zeros(10), 5.0, p, 0.01, RK4, track.distance, RES, frame, trace)
    assert hit == 2 and np.array_equal(trace[hit], state)


def test_collides_at_is_the_map_frame_test_on_a_rotated_map():
    base = _corridor()
    track = Track("rotated", base.free, RES, (2.0, -1.0, 0.7), base.centerline, base.widths)
    frame = map_frame(track, HALF_LEN, HALF_WID)
    rng = np.random.default_rng(0)
    for _ in range(300):
        mx, my, myaw = rng.uniform(-0.5, 20.5), rng.uniform(-0.5, 4.5), rng.uniform(-math.pi, math.pi)
        x, y = track.map_to_world(mx, my)
        expected = footprint_collides(track.distance, RES, mx, my, myaw, HALF_LEN, HALF_WID)
        assert collides_at(track.distance, RES, frame, float(x), float(y), myaw + 0.7) == expected
