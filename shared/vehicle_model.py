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

import numpy as np

from shared.collision import collides_at
from shared.jit import jit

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
GRAVITY = 9.81   # m/s^2
_G = GRAVITY


@jit
def steering_rate(target, current, p, dt):
    """Steering rate that reaches `target` without overshoot, within the rate limit.

    (The gym's controller applies the full rate whenever the error exceeds 1e-4 and so
    chatters ±sv_max·dt around the target.)
    """
    target = min(p[_SMAX], max(p[_SMIN], target))
    return min(p[_SVMAX], max(p[_SVMIN], (target - current) / dt))


@jit
def acceleration(target, current, p):
    """The gym's proportional speed controller."""
    diff = target - current
    if current > 0.0:
        kp = 10.0 * p[_AMAX] / (p[_VMAX] if diff > 0 else -p[_VMIN])
    else:
        kp = 2.0 * p[_AMAX] / (p[_VMAX] if diff > 0 else -p[_VMIN])
    return kp * diff


@jit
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


@jit
def lateral_grip(acc, mu):
    """The part of the friction circle left for cornering while accelerating at `acc`: each
    axle's lateral force is at most mu * its load * this."""
    used = acc / (mu * _G)
    return math.sqrt(max(0.0, 1.0 - used * used))


@jit
def yaw_rate_limit(v, p):
    """The fastest the car turns at speed v: lateral acceleration v * yaw rate = mu g."""
    return p[_MU] * _G / max(abs(v), 1e-9)


@jit
def _slip_angles(state, p):
    """Front and rear tyre slip angles of the dynamic model."""
    steer, v, r, beta = state[STEER], state[SPEED], state[YAW_RATE], state[SLIP]
    return steer - beta - p[_LF] * r / v, p[_LR] * r / v - beta


@jit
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


@jit
def _derivatives(state, sv, acc, p, out, saturate):
    """`derivatives`; with `saturate` False, the gym's linear tyres everywhere (the
    affine model `steady_state` solves)."""
    sv, acc = _constrain(state, sv, acc, p)
    steer, v, yaw, r, beta = state[STEER], state[SPEED], state[YAW], state[YAW_RATE], state[SLIP]
    lf, lr = p[_LF], p[_LR]
    lwb = lf + lr
    mu = p[_MU]
    grip = lateral_grip(acc, mu) if saturate else math.inf
    out[STEER] = sv
    out[SPEED] = acc
    if abs(v) < p[_VKIN]:
        out[X] = v * math.cos(yaw)
        out[Y] = v * math.sin(yaw)
        out[YAW] = v / lwb * math.tan(steer)
        out[YAW_RATE] = acc / lwb * math.tan(steer) + v / (lwb * math.cos(steer) ** 2) * sv
        out[SLIP] = 0.0
        if abs(v * out[YAW]) > mu * _G * grip:       # past the grip: turn at mu g, no tighter
            out[YAW] = math.copysign(mu * _G * grip / abs(v), out[YAW])
            out[YAW_RATE] = 0.0
        return
    csf, csr, h, m, inertia = p[_CSF], p[_CSR], p[_H], p[_M], p[_I]
    front = csf * (_G * lr - acc * h)
    rear = csr * (_G * lf + acc * h)
    out[X] = v * math.cos(beta + yaw)
    out[Y] = v * math.sin(beta + yaw)
    out[YAW] = r
    slip_front, slip_rear = _slip_angles(state, p)
    if abs(csf * slip_front) <= grip and abs(csr * slip_rear) <= grip:
        # linear tyres: the gym's expressions as they were, so below the limit nothing changes
        out[YAW_RATE] = (-mu * m / (v * inertia * lwb) * (lf * lf * front + lr * lr * rear) * r
                         + mu * m / (inertia * lwb) * (lr * rear - lf * front) * beta
                         + mu * m / (inertia * lwb) * lf * front * steer)
        out[SLIP] = ((mu / (v * v * lwb) * (rear * lr - front * lf) - 1.0) * r
                     - mu / (v * lwb) * (rear + front) * beta
                     + mu / (v * lwb) * front * steer)
    else:
        # saturated: an axle's lateral force per unit mass, mu / lwb * (C_S * load term) * slip,
        # stops where C_S * |slip| = grip, i.e. at mu * its load * grip; so |a_y| <= mu g grip
        limit_f, limit_r = grip / csf, grip / csr
        force_f = mu / lwb * front * min(limit_f, max(-limit_f, slip_front))
        force_r = mu / lwb * rear * min(limit_r, max(-limit_r, slip_rear))
        out[YAW_RATE] = m / inertia * (lf * force_f - lr * force_r)
        out[SLIP] = (force_f + force_r) / v - r
    if saturate and abs(r) >= yaw_rate_limit(v, p) and out[YAW_RATE] * r > 0.0:
        # with both axles at their limit the yaw moment vanishes at any yaw rate, so a yaw
        # rate overshot at turn-in would stay and spin the car; it is held at the path's
        out[YAW_RATE] = 0.0


@jit
def derivatives(state, sv, acc, p, out):
    """d(state)/dt of the single-track model into `out` (kinematic at low speed), tyre
    forces limited by the friction circle."""
    _derivatives(state, sv, acc, p, out, True)


@jit
def _step(state, steer_target, speed_target, p, dt, integrator, k):
    """One physics step in place, with k (5, 7) as scratch (so a loop allocates nothing)."""
    sv = steering_rate(steer_target, state[STEER], p, dt)
    acc = acceleration(speed_target, state[SPEED], p)
    k1, k2, k3, k4, tmp = k[0], k[1], k[2], k[3], k[4]
    derivatives(state, sv, acc, p, k1)
    if integrator == EULER:
        for i in range(STATE_SIZE):
            state[i] += dt * k1[i]
    else:
        for i in range(STATE_SIZE):
            tmp[i] = state[i] + 0.5 * dt * k1[i]
        derivatives(tmp, sv, acc, p, k2)
        for i in range(STATE_SIZE):
            tmp[i] = state[i] + 0.5 * dt * k2[i]
        derivatives(tmp, sv, acc, p, k3)
        for i in range(STATE_SIZE):
            tmp[i] = state[i] + dt * k3[i]
        derivatives(tmp, sv, acc, p, k4)
        for i in range(STATE_SIZE):
            state[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    # integration can step a hair past the limits; the car's steering and grip cannot
    state[STEER] = min(p[_SMAX], max(p[_SMIN], state[STEER]))
    limit = yaw_rate_limit(state[SPEED], p)
    if abs(state[YAW_RATE]) > limit and abs(state[SPEED]) >= p[_VKIN]:
        state[YAW_RATE] = math.copysign(limit, state[YAW_RATE])


@jit
def physics_step(state, steer_target, speed_target, p, dt, integrator):
    """One physics step in place: controllers, then RK4 or Euler with inputs held."""
    _step(state, steer_target, speed_target, p, dt, integrator, np.empty((5, STATE_SIZE)))


@jit
def advance(state, steer_targets, speed_target, p, dt, integrator):
    """Run len(steer_targets) physics steps in place (one target per step, so a
    steering delay is just a shifted target sequence)."""
    k = np.empty((5, STATE_SIZE))
    for i in range(steer_targets.shape[0]):
        _step(state, steer_targets[i], speed_target, p, dt, integrator, k)


@jit
def advance_until_contact(state, steer_targets, speed_target, p, dt, integrator, dist, res, frame, trace):
    """`advance`, testing the footprint against the walls after every physics step; stops
    at the first step whose footprint touches a wall and returns its index (-1: none did),
    so a crash is seen where it happens, however far the car moves per agent step.
    `trace[i]` is the state after step i, for the steps run; `dist`, `res` and `frame`
    are `collides_at`'s."""
    k = np.empty((5, STATE_SIZE))
    for i in range(steer_targets.shape[0]):
        _step(state, steer_targets[i], speed_target, p, dt, integrator, k)
        trace[i] = state
        if collides_at(dist, res, frame, state[X], state[Y], state[YAW]):
            return i
    return -1


@jit
def hold(state, steer_target, speed_target, p, dt, n_steps, integrator):
    """Run n_steps physics steps in place with one steering target (the supervisor's
    prediction of an action held for a period)."""
    k = np.empty((5, STATE_SIZE))
    for _ in range(n_steps):
        _step(state, steer_target, speed_target, p, dt, integrator, k)


@jit
def hold_until_contact(state, steer_target, speed_target, p, dt, n_steps, integrator, dist, res, frame):
    """`hold`, testing the footprint after every physics step (`collides_at`'s `dist`,
    `res`, `frame`): False at the first step that touches a wall (the state left there),
    True when all n_steps are clear.  At 8 m/s a car moves 0.8 m in a 0.1 s period."""
    k = np.empty((5, STATE_SIZE))
    for _ in range(n_steps):
        _step(state, steer_target, speed_target, p, dt, integrator, k)
        if collides_at(dist, res, frame, state[X], state[Y], state[YAW]):
            return False
    return True


@jit
def rollout(state, steer_target, speed_target, p, dt, n_steps, integrator):
    """States after each of n_steps physics steps with a constant target: (n_steps, 7).
    `state` is not modified."""
    s = state.copy()
    k = np.empty((5, STATE_SIZE))
    out = np.empty((n_steps, STATE_SIZE))
    for i in range(n_steps):
        _step(s, steer_target, speed_target, p, dt, integrator, k)
        out[i] = s
    return out


def initial_state(x: float, y: float, yaw: float, speed: float = 0.0, steer: float = 0.0) -> np.ndarray:
    state = np.zeros(STATE_SIZE)
    state[X], state[Y], state[YAW], state[SPEED], state[STEER] = x, y, yaw, speed, steer
    return state


@jit
def steady_state(x, y, yaw, speed, steer, p):
    """The full state of a car cornering steadily at `steer`: yaw rate and slip angle are the
    ones the model settles to (they settle within ~0.05 s at 2 m/s).

    A localiser reports pose, speed and steering but not yaw rate or slip; the kernel's
    transitions and the supervisor's prediction both start from this state, so they agree.

    Past the friction limit both axles saturate together and the model is at rest at yaw
    rate mu g / v with any slip angle beyond both axles' limits: the one where the nearer
    axle just reaches its limit is taken, which is where a cornering car settles.
    """
    state = np.zeros(STATE_SIZE)
    state[X], state[Y], state[YAW], state[SPEED], state[STEER] = x, y, yaw, speed, steer
    limit = p[_MU] * _G
    if abs(speed) < p[_VKIN]:
        state[YAW_RATE] = speed / (p[_LF] + p[_LR]) * math.tan(steer)
        if abs(speed * state[YAW_RATE]) > limit:
            state[YAW_RATE] = math.copysign(limit / abs(speed), state[YAW_RATE])
        return state
    # yaw-rate and slip derivatives are affine in (yaw rate, slip): solve d/dt = 0
    d0 = np.empty(STATE_SIZE)
    dr = np.empty(STATE_SIZE)
    db = np.empty(STATE_SIZE)
    _derivatives(state, 0.0, 0.0, p, d0, False)
    state[YAW_RATE] = 1.0
    _derivatives(state, 0.0, 0.0, p, dr, False)
    state[YAW_RATE], state[SLIP] = 0.0, 1.0
    _derivatives(state, 0.0, 0.0, p, db, False)
    a11, a12 = dr[YAW_RATE] - d0[YAW_RATE], db[YAW_RATE] - d0[YAW_RATE]
    a21, a22 = dr[SLIP] - d0[SLIP], db[SLIP] - d0[SLIP]
    det = a11 * a22 - a12 * a21
    state[YAW_RATE] = (-d0[YAW_RATE] * a22 + d0[SLIP] * a12) / det
    state[SLIP] = (-d0[SLIP] * a11 + d0[YAW_RATE] * a21) / det
    if abs(speed * state[YAW_RATE]) > limit:
        # at the limit (the linear solution asks both axles for the same share of grip)
        side = math.copysign(1.0, speed * state[YAW_RATE])
        r = side * limit / speed
        lf, lr = p[_LF], p[_LR]
        front_edge = steer - lf * r / speed - side / p[_CSF]     # slip at which each axle reaches it
        rear_edge = lr * r / speed - side / p[_CSR]
        state[YAW_RATE] = r
        state[SLIP] = min(front_edge, rear_edge) if side > 0 else max(front_edge, rear_edge)
    return state
