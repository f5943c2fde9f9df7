"""The one vehicle model: the F1Tenth gym's single-track model (CommonRoad "ST").

The simulator, the kernel generator and the supervisor's prediction all call
`advance` / `rollout` here, so what the kernel promises is what the car does.

State (gym order): x, y, steering angle, speed, yaw, yaw rate, slip angle.
Input per physics step: a steering target and a speed target; the controllers turn
them into a steering rate and an acceleration within the car's limits.  Below
`v_kinematic` the kinematic model replaces the dynamic one (its 1/v terms blow up).

The gym's tyres are linear and never saturate; here each axle's lateral force stops at
its share of the friction circle and the yaw rate at mu g / v (docs/safety.md, "The
friction limit"), so at speed the car slides wide instead of cornering at several g.
Below the limit (every state of the 2 m/s car) the gym's arithmetic runs unchanged.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numba
import numpy as np
from numba.np.unsafe.ndarray import to_fixed_tuple

from shared.collision import collides_at

X, Y, STEER, SPEED, YAW, YAW_RATE, SLIP = range(7)
STATE_SIZE = 7

RK4, EULER = 0, 1
INTEGRATORS = {"rk4": RK4, "euler": EULER}

# Goes up whenever the model's equations change, so that kernels cached with another are
# built again (2: the friction limit; the same transitions as 1 at 2 m/s, not at speed).
MODEL_REVISION = 2

# The fastest constant speed (m/s) any command accepts.  The car drives one fixed speed,
# the kernel's, and the agent sees 10 m of LiDAR (one second at this speed) while a
# kernel transition holds its mode for 0.2 s: 2 m, over three car lengths, at this speed.
# Whether a track allows a speed is the kernel's answer: one with no safe start state is
# refused (on the built-in track that happens from about 4.5 m/s, 7 m/s with linear tyres).
MAX_SPEED = 10.0


@dataclass(frozen=True)
class VehicleParams:
    """F1Tenth defaults (docs/design.md §4).  Angles in rad, lengths in m, SI elsewhere."""

    mu: float = 1.0489
    C_Sf: float = 4.718
    C_Sr: float = 5.4562
    lf: float = 0.15875
    lr: float = 0.17145
    h: float = 0.074
    m: float = 3.74
    I: float = 0.04712
    s_min: float = -0.4189
    s_max: float = 0.4189
    sv_min: float = -3.2
    sv_max: float = 3.2
    v_switch: float = 7.319
    a_max: float = 9.51
    v_min: float = -5.0
    v_max: float = 20.0
    v_kinematic: float = 0.5   # the gym's switch to the kinematic model
    length: float = 0.58
    width: float = 0.31

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    def array(self) -> np.ndarray:
        """The parameters as the float64 vector the compiled functions take."""
        return np.array([getattr(self, f.name) for f in fields(self)], dtype=np.float64)

    def replace(self, **changes) -> "VehicleParams":
        return VehicleParams(**{**asdict(self), **changes})


# indices into VehicleParams.array()
(_MU, _CSF, _CSR, _LF, _LR, _H, _M, _I, _SMIN, _SMAX, _SVMIN, _SVMAX,
 _VSW, _AMAX, _VMIN, _VMAX, _VKIN) = range(17)
_N_MODEL_PARAMS = 17     # the physics reads these; length and width are the footprint's
GRAVITY = 9.81   # m/s^2
_G = GRAVITY


# The parts of a physics step are inlined ("always") into the two loops that every rollout
# steps through, `held` and `held_until_contact`: calls between them were over a quarter of
# a step.


@numba.njit(cache=True, inline="always")
def steering_rate(target, current, p, dt):
    """Steering rate that reaches `target` without overshoot, within the rate limit.

    (The gym's controller applies the full rate whenever the error exceeds 1e-4 and so
    chatters ±sv_max·dt around the target.)
    """
    target = min(p[_SMAX], max(p[_SMIN], target))
    return min(p[_SVMAX], max(p[_SVMIN], (target - current) / dt))


@numba.njit(cache=True, inline="always")
def acceleration(target, current, p):
    """The gym's proportional speed controller."""
    diff = target - current
    if current > 0.0:
        kp = 10.0 * p[_AMAX] / (p[_VMAX] if diff > 0 else -p[_VMIN])
    else:
        kp = 2.0 * p[_AMAX] / (p[_VMAX] if diff > 0 else -p[_VMIN])
    return kp * diff


@numba.njit(cache=True, inline="always")
def _constrain(state, sv, acc, p):
    """The gym's steering and acceleration constraints."""
    steer, v = state[STEER], state[SPEED]
    if (steer <= p[_SMIN] and sv <= 0.0) or (steer >= p[_SMAX] and sv >= 0.0):
        sv = 0.0
    else:
        sv = min(p[_SVMAX], max(p[_SVMIN], sv))
    pos_limit = p[_AMAX] * p[_VSW] / v if v > p[_VSW] else p[_AMAX]
    if (v <= p[_VMIN] and acc <= 0.0) or (v >= p[_VMAX] and acc >= 0.0):
        acc = 0.0
    else:
        acc = min(pos_limit, max(-p[_AMAX], acc))
    limit = p[_MU] * _G           # the tyres cannot push the car along harder than friction either
    return sv, min(limit, max(-limit, acc))


@numba.njit(cache=True, inline="always")
def lateral_grip(acc, mu):
    """The part of the friction circle left for cornering while accelerating at `acc`: each
    axle's lateral force is at most mu * its load * this."""
    used = acc / (mu * _G)
    return math.sqrt(max(0.0, 1.0 - used * used))


@numba.njit(cache=True, inline="always")
def yaw_rate_limit(v, p):
    """The fastest the car turns at speed v: lateral acceleration v * yaw rate = mu g."""
    return p[_MU] * _G / max(abs(v), 1e-9)


@numba.njit(cache=True, inline="always")
def _slip_angles(state, p):
    """Front and rear tyre slip angles of the dynamic model."""
    steer, v, r, beta = state[STEER], state[SPEED], state[YAW_RATE], state[SLIP]
    return steer - beta - p[_LF] * r / v, p[_LR] * r / v - beta


@numba.njit(cache=True)
def grip_used(state, acc, p):
    """How much of the grip left by `lateral_grip` the state asks of its tyres: the larger
    axle's |C_S * slip angle| (kinematic regime: |v * yaw rate| / mu g) over it.  Up to 1
    the linear tyres hold; past 1 their forces saturate."""
    grip = lateral_grip(acc, p[_MU])
    v = state[SPEED]
    if abs(v) < p[_VKIN]:
        demand = abs(v * v / (p[_LF] + p[_LR]) * math.tan(state[STEER])) / (p[_MU] * _G)
    else:
        slip_front, slip_rear = _slip_angles(state, p)
        demand = max(abs(p[_CSF] * slip_front), abs(p[_CSR] * slip_rear))
    return demand / grip if grip > 0.0 else (math.inf if demand > 0.0 else 0.0)


@numba.njit(cache=True, inline="always")
def _rates(state, sv, acc, p, saturate):
    """`derivatives` as a 7-tuple; with `saturate` False, the gym's linear tyres
    everywhere (the affine model `steady_state` solves).  State and parameters may be
    tuples: the physics loops keep them in registers, with no array to count references
    to."""
    sv, acc = _constrain(state, sv, acc, p)
    return _rates_within(state, sv, acc, lateral_grip(acc, p[_MU]) if saturate else math.inf, p, saturate)


@numba.njit(cache=True, inline="always")
def _stage(state, sv, acc, q, last_acc, last_grip):
    """One RK4 stage's `_rates` with friction, and the limited acceleration and the grip
    it leaves: a stage whose limited acceleration is the last stage's (every stage below
    v_switch) takes its grip, the same function of the same number, without the division
    and square root (a fifth of a step)."""
    sv, acc = _constrain(state, sv, acc, q)
    grip = last_grip if acc == last_acc else lateral_grip(acc, q[_MU])
    return _rates_within(state, sv, acc, grip, q, True), acc, grip


@numba.njit(cache=True, inline="always")
def _rates_within(state, sv, acc, grip, p, saturate):
    """`_rates` for a steering rate and acceleration already within the car's limits,
    `grip` what the acceleration leaves of the friction circle (inf: linear tyres)."""
    steer, v, yaw, r, beta = state[STEER], state[SPEED], state[YAW], state[YAW_RATE], state[SLIP]
    lf, lr = p[_LF], p[_LR]
    lwb = lf + lr
    mu = p[_MU]
    if abs(v) < p[_VKIN]:
        d_yaw = v / lwb * math.tan(steer)
        d_r = acc / lwb * math.tan(steer) + v / (lwb * math.cos(steer) ** 2) * sv
        if abs(v * d_yaw) > mu * _G * grip:       # past the grip: turn at mu g, no tighter
            d_yaw = math.copysign(mu * _G * grip / abs(v), d_yaw)
            d_r = 0.0
        return v * math.cos(yaw), v * math.sin(yaw), sv, acc, d_yaw, d_r, 0.0
    csf, csr, h, m, inertia = p[_CSF], p[_CSR], p[_H], p[_M], p[_I]
    front = csf * (_G * lr - acc * h)
    rear = csr * (_G * lf + acc * h)
    d_x = v * math.cos(beta + yaw)
    d_y = v * math.sin(beta + yaw)
    slip_front, slip_rear = _slip_angles(state, p)
    if abs(csf * slip_front) <= grip and abs(csr * slip_rear) <= grip:
        # linear tyres: the gym's expressions as they were, so below the limit nothing changes
        d_r = (-mu * m / (v * inertia * lwb) * (lf * lf * front + lr * lr * rear) * r
               + mu * m / (inertia * lwb) * (lr * rear - lf * front) * beta
               + mu * m / (inertia * lwb) * lf * front * steer)
        d_beta = ((mu / (v * v * lwb) * (rear * lr - front * lf) - 1.0) * r
                  - mu / (v * lwb) * (rear + front) * beta
                  + mu / (v * lwb) * front * steer)
    else:
        # saturated: an axle's lateral force per unit mass, mu / lwb * (C_S * load term) * slip,
        # stops where C_S * |slip| = grip, i.e. at mu * its load * grip; so |a_y| <= mu g grip
        limit_f, limit_r = grip / csf, grip / csr
        force_f = mu / lwb * front * min(limit_f, max(-limit_f, slip_front))
        force_r = mu / lwb * rear * min(limit_r, max(-limit_r, slip_rear))
        d_r = m / inertia * (lf * force_f - lr * force_r)
        d_beta = (force_f + force_r) / v - r
    if saturate and d_r * r > 0.0 and abs(r) >= yaw_rate_limit(v, p):
        # with both axles at their limit the yaw moment vanishes at any yaw rate, so a yaw
        # rate overshot at turn-in would stay and spin the car; it is held at the path's
        d_r = 0.0
    return d_x, d_y, sv, acc, r, d_r, d_beta


@numba.njit(cache=True)
def _derivatives(state, sv, acc, p, out, saturate):
    """`_rates` into the array `out`."""
    store(out, _rates(state, sv, acc, p, saturate))


@numba.njit(cache=True)
def derivatives(state, sv, acc, p, out):
    """d(state)/dt of the single-track model into `out` (kinematic at low speed), tyre
    forces limited by the friction circle."""
    _derivatives(state, sv, acc, p, out, True)


@numba.njit(cache=True)
def state_tuple(state):
    """An array state as the tuple `held` steps: a tuple is a value in registers, where a
    loop over arrays pays reference counting on every call and a copy per branch."""
    return to_fixed_tuple(state, STATE_SIZE)


@numba.njit(cache=True)
def param_tuple(p):
    """`VehicleParams.array()` as the tuple `held` takes (the entries the model reads)."""
    return to_fixed_tuple(p, _N_MODEL_PARAMS)


@numba.njit(cache=True)
def store(out, s):
    """A tuple state into the array `out`."""
    for i in range(STATE_SIZE):
        out[i] = s[i]


@numba.njit(cache=True, inline="always")
def _plus(s, h, k):
    """s + h * k, per component (the arithmetic, and its order, of an array loop)."""
    return (s[0] + h * k[0], s[1] + h * k[1], s[2] + h * k[2], s[3] + h * k[3], s[4] + h * k[4],
            s[5] + h * k[5], s[6] + h * k[6])


@numba.njit(cache=True, inline="always")
def _rk4_sum(k1, k2, k3, k4):
    """k1 + 2 k2 + 2 k3 + k4, per component, summed left to right."""
    return (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0], k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1],
            k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2], k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3],
            k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4], k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5],
            k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])


@numba.njit(cache=True, inline="always")
def _step(s, steer_target, speed_target, q, dt, integrator):
    """One physics step of the tuple state `s` (parameters `q` from `param_tuple`): the
    controllers, then RK4 or Euler with their inputs held; returns the next state."""
    sv = steering_rate(steer_target, s[STEER], q, dt)
    acc = acceleration(speed_target, s[SPEED], q)
    k1, a, g = _stage(s, sv, acc, q, math.nan, math.nan)
    if integrator == EULER:
        s = _plus(s, dt, k1)
    else:
        k2, a, g = _stage(_plus(s, 0.5 * dt, k1), sv, acc, q, a, g)
        k3, a, g = _stage(_plus(s, 0.5 * dt, k2), sv, acc, q, a, g)
        k4, a, g = _stage(_plus(s, dt, k3), sv, acc, q, a, g)
        s = _plus(s, dt / 6.0, _rk4_sum(k1, k2, k3, k4))
    # integration can step a hair past the limits; the car's steering and grip cannot
    steer = min(q[_SMAX], max(q[_SMIN], s[STEER]))
    r = s[YAW_RATE]
    limit = yaw_rate_limit(s[SPEED], q)
    if abs(r) > limit and abs(s[SPEED]) >= q[_VKIN]:
        r = math.copysign(limit, r)
    return s[X], s[Y], steer, s[SPEED], s[YAW], r, s[SLIP]


@numba.njit(cache=True)
def held(s, steer_target, speed_target, q, dt, n_steps, integrator):
    """The tuple state `s` after n_steps physics steps with one steering target
    (parameters `q` from `param_tuple`): the supervisor's prediction of an action held
    for a period."""
    for _ in range(n_steps):
        s = _step(s, steer_target, speed_target, q, dt, integrator)
    return s


@numba.njit(cache=True)
def held_until_contact(s, steer_target, speed_target, q, dt, n_steps, integrator, dist, res, frame):
    """`held`, testing the footprint after every physics step (`collides_at`'s `dist`,
    `res`, `frame`): (the state at the first step that touches a wall, False), or (the
    state after all n_steps, True).  At 8 m/s a car moves 0.8 m in a 0.1 s period."""
    for _ in range(n_steps):
        s = _step(s, steer_target, speed_target, q, dt, integrator)
        if collides_at(dist, res, frame, s[X], s[Y], s[YAW]):
            return s, False
    return s, True


@numba.njit(cache=True)
def physics_step(state, steer_target, speed_target, p, dt, integrator):
    """One physics step in place: controllers, then RK4 or Euler with inputs held."""
    store(state, held(state_tuple(state), steer_target, speed_target, param_tuple(p), dt, 1, integrator))


@numba.njit(cache=True)
def advance(state, steer_targets, speed_target, p, dt, integrator):
    """Run len(steer_targets) physics steps in place (one target per step, so a
    steering delay is just a shifted target sequence)."""
    s, q = state_tuple(state), param_tuple(p)
    for i in range(steer_targets.shape[0]):
        s = held(s, steer_targets[i], speed_target, q, dt, 1, integrator)
    store(state, s)


@numba.njit(cache=True)
def advance_until_contact(state, steer_targets, speed_target, p, dt, integrator, dist, res, frame, trace):
    """`advance`, testing the footprint against the walls after every physics step; stops
    at the first step whose footprint touches a wall and returns its index (-1: none did),
    so a crash is seen where it happens, however far the car moves per agent step.
    `trace[i]` is the state after step i, for the steps run; `dist`, `res` and `frame`
    are `collides_at`'s."""
    s, q = state_tuple(state), param_tuple(p)
    for i in range(steer_targets.shape[0]):
        s, clear = held_until_contact(s, steer_targets[i], speed_target, q, dt, 1, integrator, dist, res, frame)
        store(trace[i], s)
        if not clear:
            store(state, s)
            return i
    store(state, s)
    return -1


@numba.njit(cache=True)
def hold(state, steer_target, speed_target, p, dt, n_steps, integrator):
    """`held` in place on an array state."""
    store(state, held(state_tuple(state), steer_target, speed_target, param_tuple(p), dt, n_steps, integrator))


@numba.njit(cache=True)
def hold_until_contact(state, steer_target, speed_target, p, dt, n_steps, integrator, dist, res, frame):
    """`held_until_contact` in place on an array state (left at the step that touched a
    wall); True when all n_steps are clear."""
    s, clear = held_until_contact(state_tuple(state), steer_target, speed_target, param_tuple(p), dt, n_steps,
                                  integrator, dist, res, frame)
    store(state, s)
    return clear


@numba.njit(cache=True)
def rollout(state, steer_target, speed_target, p, dt, n_steps, integrator):
    """States after each of n_steps physics steps with a constant target: (n_steps, 7).
    `state` is not modified."""
    s, q = state_tuple(state), param_tuple(p)
    out = np.empty((n_steps, STATE_SIZE))
    for i in range(n_steps):
        s = held(s, steer_target, speed_target, q, dt, 1, integrator)
        store(out[i], s)
    return out


def initial_state(x: float, y: float, yaw: float, speed: float = 0.0, steer: float = 0.0) -> np.ndarray:
    state = np.zeros(STATE_SIZE)
    state[X], state[Y], state[YAW], state[SPEED], state[STEER] = x, y, yaw, speed, steer
    return state


@numba.njit(cache=True)
def steady_state(x, y, yaw, speed, steer, p):
    """`steady` as an array."""
    state = np.empty(STATE_SIZE)
    store(state, steady(x, y, yaw, speed, steer, p))
    return state


@numba.njit(cache=True)
def steady(x, y, yaw, speed, steer, p):
    """The full state (a tuple) of a car cornering steadily at `steer`: yaw rate and slip
    angle are the ones the model settles to (they settle within ~0.05 s at 2 m/s).

    A localiser reports pose, speed and steering but not yaw rate or slip; the kernel's
    transitions and the supervisor's prediction both start from this state, so they agree.

    Past the friction limit both axles saturate together and the model is at rest at yaw
    rate mu g / v with any slip angle beyond both axles' limits: the one where the nearer
    axle just reaches its limit is taken, which is where a cornering car settles.
    """
    x, y, yaw, speed, steer = float(x), float(y), float(yaw), float(speed), float(steer)    # one tuple type
    limit = p[_MU] * _G
    if abs(speed) < p[_VKIN]:
        r = speed / (p[_LF] + p[_LR]) * math.tan(steer)
        if abs(speed * r) > limit:
            r = math.copysign(limit / abs(speed), r)
        return x, y, steer, speed, yaw, r, 0.0
    # yaw-rate and slip derivatives are affine in (yaw rate, slip): solve d/dt = 0
    d0 = _rates((x, y, steer, speed, yaw, 0.0, 0.0), 0.0, 0.0, p, False)
    dr = _rates((x, y, steer, speed, yaw, 1.0, 0.0), 0.0, 0.0, p, False)
    db = _rates((x, y, steer, speed, yaw, 0.0, 1.0), 0.0, 0.0, p, False)
    a11, a12 = dr[YAW_RATE] - d0[YAW_RATE], db[YAW_RATE] - d0[YAW_RATE]
    a21, a22 = dr[SLIP] - d0[SLIP], db[SLIP] - d0[SLIP]
    det = a11 * a22 - a12 * a21
    r = (-d0[YAW_RATE] * a22 + d0[SLIP] * a12) / det
    beta = (-d0[SLIP] * a11 + d0[YAW_RATE] * a21) / det
    if abs(speed * r) > limit:
        # at the limit (the linear solution asks both axles for the same share of grip)
        side = math.copysign(1.0, speed * r)
        r = side * limit / speed
        lf, lr = p[_LF], p[_LR]
        front_edge = steer - lf * r / speed - side / p[_CSF]     # slip at which each axle reaches it
        rear_edge = lr * r / speed - side / p[_CSR]
        beta = min(front_edge, rear_edge) if side > 0 else max(front_edge, rear_edge)
    return x, y, steer, speed, yaw, r, beta
