"""The single-track model against physical facts, not against itself."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.vehicle_model import (EULER, RK4, SPEED, STEER, X, Y, YAW, VehicleParams, advance,
                                  initial_state, rollout)

P = VehicleParams()
PA = P.array()


def _fit_circle(xy: np.ndarray) -> float:
    """Least-squares circle radius (Kasa fit)."""
    x, y = xy[:, 0], xy[:, 1]
    a = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    cx, cy, c = np.linalg.lstsq(a, b, rcond=None)[0]
    return math.sqrt(c + (cx / 2) ** 2 + (cy / 2) ** 2)


@pytest.mark.parametrize("integrator", [RK4, EULER])
def test_straight_line_at_constant_speed(integrator):
    yaw = 0.7
    state = initial_state(1.0, -2.0, yaw, speed=2.0)
    advance(state, np.zeros(300), 2.0, PA, 0.01, integrator)
    assert state[X] == pytest.approx(1.0 + 6.0 * math.cos(yaw), abs=1e-9)
    assert state[Y] == pytest.approx(-2.0 + 6.0 * math.sin(yaw), abs=1e-9)
    assert state[YAW] == pytest.approx(yaw) and state[SPEED] == pytest.approx(2.0)


@pytest.mark.parametrize("steer", [0.1, 0.25, 0.4])
def test_low_speed_turning_radius_is_kinematic(steer):
    speed = 0.3   # below the kinematic switch
    states = rollout(initial_state(0, 0, 0, speed=speed, steer=steer), steer, speed, PA, 0.01, 4000, RK4)
    radius = _fit_circle(states[1000:, :2])
    assert radius == pytest.approx(P.wheelbase / math.tan(steer), rel=0.005)


def test_dynamic_model_understeers_at_speed():
    steer = 0.2
    kinematic = P.wheelbase / math.tan(steer)
    states = rollout(initial_state(0, 0, 0, speed=4.0, steer=steer), steer, 4.0, PA, 0.01, 600, RK4)
    assert _fit_circle(states[200:, :2]) > kinematic * 1.01


def test_steering_angle_and_rate_limits():
    state = initial_state(0, 0, 0, speed=2.0)
    states = rollout(state, 1.5, 2.0, PA, 0.01, 40, RK4)     # ask for far past the limit
    steer = np.concatenate([[0.0], states[:, STEER]])
    assert steer.max() <= P.s_max + 1e-12
    assert np.abs(np.diff(steer)).max() <= P.sv_max * 0.01 + 1e-9
    assert steer[-1] == pytest.approx(P.s_max)
    # reaching full lock from straight takes s_max / sv_max (0.13 s), not less
    first_full = np.argmax(steer >= P.s_max - 1e-3)
    assert first_full * 0.01 == pytest.approx(P.s_max / P.sv_max, abs=0.011)


def test_steering_reaches_the_target_without_chattering():
    states = rollout(initial_state(0, 0, 0, speed=2.0), 0.1, 2.0, PA, 0.01, 30, RK4)
    assert np.allclose(states[10:, STEER], 0.1)


def test_speed_controller_reaches_the_target_within_acceleration_limits():
    states = rollout(initial_state(0, 0, 0, speed=0.0), 0.0, 2.0, PA, 0.01, 200, RK4)
    speed = np.concatenate([[0.0], states[:, SPEED]])
    assert speed[-1] == pytest.approx(2.0, abs=1e-3)
    assert np.diff(speed).max() <= P.a_max * 0.01 + 1e-9


def test_integrators_converge_to_a_fine_step_reference():
    start = initial_state(0, 0, 0, speed=2.0)
    ref = rollout(start, 0.2, 2.0, PA, 0.0005, 2000, RK4)[-1]          # 1 s
    rk4 = rollout(start, 0.2, 2.0, PA, 0.01, 100, RK4)[-1]
    euler = rollout(start, 0.2, 2.0, PA, 0.01, 100, EULER)[-1]
    err = lambda s: math.hypot(s[X] - ref[X], s[Y] - ref[Y])
    assert err(rk4) < 1e-3 and err(euler) < 0.05
    assert err(rk4) < err(euler)


def test_lower_friction_widens_the_turn_at_speed():
    slippery = P.replace(mu=P.mu * 0.5).array()
    grip = rollout(initial_state(0, 0, 0, speed=4.0), 0.3, 4.0, PA, 0.01, 300, RK4)
    slip = rollout(initial_state(0, 0, 0, speed=4.0), 0.3, 4.0, slippery, 0.01, 300, RK4)
    assert _fit_circle(slip[150:, :2]) > _fit_circle(grip[150:, :2])
