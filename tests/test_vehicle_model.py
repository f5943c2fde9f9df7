"""The single-track model against physical facts, not against itself."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.vehicle_model import (EULER, RK4, SLIP, SPEED, STEER, X, Y, YAW, YAW_RATE, VehicleParams, _derivatives,
                                  advance, derivatives, grip_used, initial_state, rollout, steady_state,
                                  yaw_rate_limit)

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


def test_the_gyms_parameters():
    # f1tenth_gym's vehicle: mu 1.0489, a_max 9.51 m/s^2 falling as a_max * v_switch / v
    # above v_switch 7.319 m/s, steering rate 3.2 rad/s
    assert (P.mu, P.a_max, P.v_switch, P.sv_max, P.sv_min) == (1.0489, 9.51, 7.319, 3.2, -3.2)
    out = np.empty(7)
    for speed, most in ((5.0, P.a_max), (10.0, P.a_max * P.v_switch / 10.0)):
        derivatives(initial_state(0, 0, 0, speed=speed), 0.0, 100.0, PA, out)
        assert out[SPEED] == pytest.approx(most)


MU_G = P.mu * 9.81


def _path_acceleration(states: np.ndarray, speed: float) -> np.ndarray:
    """The lateral acceleration of the path: speed x the turn rate of the velocity's heading."""
    course = states[:, YAW] + states[:, SLIP]
    return speed * np.diff(course) / 0.01


@pytest.mark.parametrize("speed", [4.0, 5.0, 8.0])
@pytest.mark.parametrize("friction", [1.0, 0.5])
@pytest.mark.parametrize("start", [0.0, P.s_min])
def test_cornering_never_exceeds_the_friction_limit(speed, friction, start):
    # the gym's linear tyres corner at 2.7 g at 5 m/s and 5.4 g at 8 m/s at full lock
    p = P.replace(mu=P.mu * friction).array()
    limit = MU_G * friction
    states = rollout(steady_state(0, 0, 0, speed, start, p), P.s_max, speed, p, 0.01, 400, RK4)
    assert np.abs(_path_acceleration(states, speed)).max() <= limit * (1 + 1e-6)
    assert np.abs(states[:, YAW_RATE]).max() <= limit / speed * (1 + 1e-12)
    # it slides wide, on a circle no tighter than v^2 / (mu g), without spinning
    assert _fit_circle(states[200:, :2]) == pytest.approx(speed ** 2 / limit, rel=0.01)
    assert np.abs(states[:, SLIP]).max() < 0.2
    assert states[-1, YAW_RATE] == pytest.approx(limit / speed)


@pytest.mark.parametrize("friction", [1.0, 0.9])
def test_at_2_m_s_the_tyres_never_reach_the_limit_so_the_model_is_the_gyms(friction):
    # lock to lock and back, the hardest the 2 m/s car can ask of its tyres: below the
    # limit the linear branch runs, i.e. the gym's arithmetic, bit for bit
    p = P.replace(mu=P.mu * friction).array()
    linear, out = np.empty(7), np.empty(7)
    state = steady_state(0.0, 0.0, 0.0, 2.0, P.s_min, p)
    worst = 0.0
    for target in (P.s_max, P.s_min, P.s_max, 0.0):
        for s in rollout(state, target, 2.0, p, 0.01, 50, RK4):
            worst = max(worst, grip_used(s, 0.0, p))
            assert abs(s[YAW_RATE]) < 0.6 * yaw_rate_limit(2.0, p)
            for sv in (-3.2, 0.0, 3.2):
                derivatives(s, sv, 0.0, p, out)
                _derivatives(s, sv, 0.0, p, linear, False)
                assert np.array_equal(out, linear)
        state = s
    assert worst < 0.8            # 0.72 of the grip at the gym's friction, 0.77 at 90 % of it


def test_steady_state_at_the_limit_is_at_rest():
    out = np.empty(7)
    for speed, steer in ((8.0, 0.4), (5.0, -0.3), (2.0, 0.4)):
        state = steady_state(0.0, 0.0, 0.0, speed, steer, PA)
        assert abs(speed * state[YAW_RATE]) <= MU_G * (1 + 1e-12)
        derivatives(state, 0.0, 0.0, PA, out)
        assert abs(out[YAW_RATE]) < 1e-9 and abs(out[SLIP]) < 1e-9
    # past the limit: the front slides, the rear is just at its limit
    state = steady_state(0.0, 0.0, 0.0, 8.0, 0.4, PA)
    assert grip_used(state, 0.0, PA) > 1.0
    assert P.C_Sr * (P.lr * state[YAW_RATE] / 8.0 - state[SLIP]) == pytest.approx(1.0)


def test_acceleration_is_limited_by_friction_too():
    slippery = P.replace(mu=P.mu * 0.5).array()       # mu g 5.1 m/s^2, below a_max
    speed = np.concatenate([[0.0], rollout(initial_state(0, 0, 0), 0.0, 5.0, slippery, 0.01, 100, RK4)[:, SPEED]])
    assert np.diff(speed).max() / 0.01 == pytest.approx(MU_G * 0.5)
    # the kinematic regime turns no tighter than the grip allows either
    icy = P.replace(mu=0.02).array()
    states = rollout(initial_state(0, 0, 0, speed=0.4, steer=0.4), 0.4, 0.4, icy, 0.01, 100, RK4)
    assert np.abs(_path_acceleration(states, 0.4)).max() <= 0.02 * 9.81 * (1 + 1e-9)
