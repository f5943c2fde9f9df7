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
def _constrain(steer, v, sv, acc, p):
    """The gym's steering and acceleration constraints."""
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
def _slip_angles(steer, v, r, beta, p):
    """Front and rear tyre slip angles of the dynamic model."""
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
        slip_front, slip_rear = _slip_angles(state[STEER], v, state[YAW_RATE], state[SLIP], p)
        demand = max(abs(p[_CSF] * slip_front), abs(p[_CSR] * slip_rear))
    return demand / grip if grip > 0.0 else (math.inf if demand > 0.0 else 0.0)


@jit(inline="always")
def _rates(x, y, steer, v, yaw, r, beta, sv, acc, p, saturate):
    """d(state)/dt as a tuple in state order, from the state's seven numbers (scalars, not
    an array: held in registers, and inlined into each RK4 stage, a model step takes half
    the time it took on arrays); with `saturate` False, the gym's linear tyres everywhere
    (the affine model `steady_state` solves)."""
    sv, acc = _constrain(steer, v, sv, acc, p)
    lf, lr = p[_LF], p[_LR]
    lwb = lf + lr
    mu = p[_MU]
    grip = lateral_grip(acc, mu) if saturate else math.inf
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
    slip_front, slip_rear = _slip_angles(steer, v, r, beta, p)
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
    if saturate and abs(r) >= yaw_rate_limit(v, p) and d_r * r > 0.0:
        # with both axles at their limit the yaw moment vanishes at any yaw rate, so a yaw
        # rate overshot at turn-in would stay and spin the car; it is held at the path's
        d_r = 0.0
    return v * math.cos(beta + yaw), v * math.sin(beta + yaw), sv, acc, r, d_r, d_beta


@jit
def _derivatives(state, sv, acc, p, out, saturate):
    """`derivatives`; with `saturate` False, the linear tyres (`_rates`)."""
    d = _rates(state[X], state[Y], state[STEER], state[SPEED], state[YAW], state[YAW_RATE], state[SLIP], sv, acc,
               p, saturate)
    for i in range(STATE_SIZE):
        out[i] = d[i]


@jit
def derivatives(state, sv, acc, p, out):
    """d(state)/dt of the single-track model into `out` (kinematic at low speed), tyre
    forces limited by the friction circle."""
    _derivatives(state, sv, acc, p, out, True)


@jit
def _step(s, steer_target, speed_target, p, dt, integrator):
    """One physics step of the state tuple `s`: the controllers, then RK4 or Euler with
    their inputs held; the next state's tuple."""
    x, y, steer, v, yaw, r, beta = s
    sv = steering_rate(steer_target, steer, p, dt)
    acc = acceleration(speed_target, v, p)
    k1 = _rates(x, y, steer, v, yaw, r, beta, sv, acc, p, True)
    if integrator == EULER:
        x, y, steer, v, yaw, r, beta = (x + dt * k1[0], y + dt * k1[1], steer + dt * k1[2], v + dt * k1[3],
                                        yaw + dt * k1[4], r + dt * k1[5], beta + dt * k1[6])
    else:
        h = 0.5 * dt
        k2 = _rates(x + h * k1[0], y + h * k1[1], steer + h * k1[2], v + h * k1[3], yaw + h * k1[4],
                    r + h * k1[5], beta + h * k1[6], sv, acc, p, True)
        k3 = _rates(x + h * k2[0], y + h * k2[1], steer + h * k2[2], v + h * k2[3], yaw + h * k2[4],
                    r + h * k2[5], beta + h * k2[6], sv, acc, p, True)
        k4 = _rates(x + dt * k3[0], y + dt * k3[1], steer + dt * k3[2], v + dt * k3[3], yaw + dt * k3[4],
                    r + dt * k3[5], beta + dt * k3[6], sv, acc, p, True)
        w = dt / 6.0
        x += w * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        y += w * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        steer += w * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        v += w * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
        yaw += w * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
        r += w * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
        beta += w * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])
    # integration can step a hair past the limits; the car's steering and grip cannot
    steer = min(p[_SMAX], max(p[_SMIN], steer))
    limit = yaw_rate_limit(v, p)
    if abs(r) > limit and abs(v) >= p[_VKIN]:
        r = math.copysign(limit, r)
    return x, y, steer, v, yaw, r, beta


@jit
def _load(state):
    """The state array's seven numbers, as `_step` takes them."""
    return state[X], state[Y], state[STEER], state[SPEED], state[YAW], state[YAW_RATE], state[SLIP]


@jit
def _store(s, state):
    """`_step`'s tuple `s` written into the state array `state`."""
    for i in range(STATE_SIZE):
        state[i] = s[i]


@jit
def physics_step(state, steer_target, speed_target, p, dt, integrator):
    """One physics step in place: controllers, then RK4 or Euler with inputs held."""
    _store(_step(_load(state), steer_target, speed_target, p, dt, integrator), state)


@jit
def advance(state, steer_targets, speed_target, p, dt, integrator):
    """Run len(steer_targets) physics steps in place (one target per step, so a
    steering delay is just a shifted target sequence)."""
    s = _load(state)
    for i in range(steer_targets.shape[0]):
        s = _step(s, steer_targets[i], speed_target, p, dt, integrator)
    _store(s, state)


@jit
def advance_until_contact(state, steer_targets, speed_target, p, dt, integrator, dist, res, frame, trace):
    """`advance`, testing the footprint against the walls after every physics step; stops
    at the first step whose footprint touches a wall and returns its index (-1: none did),
    so a crash is seen where it happens, however far the car moves per agent step.
    `trace[i]` is the state after step i, for the steps run; `dist`, `res` and `frame`
    are `collides_at`'s."""
    s = _load(state)
    for i in range(steer_targets.shape[0]):
        s = _step(s, steer_targets[i], speed_target, p, dt, integrator)
        _store(s, trace[i])
        if collides_at(dist, res, frame, s[X], s[Y], s[YAW]):
            _store(s, state)
            return i
    _store(s, state)
    return -1


@jit
def hold(state, steer_target, speed_target, p, dt, n_steps, integrator):
    """Run n_steps physics steps in place with one steering target (the supervisor's
    prediction of an action held for a period)."""
    s = _load(state)
    for _ in range(n_steps):
        s = _step(s, steer_target, speed_target, p, dt, integrator)
    _store(s, state)


@jit
def hold_until_contact(state, steer_target, speed_target, p, dt, n_steps, integrator, dist, res, frame):
    """`hold`, testing the footprint after every physics step (`collides_at`'s `dist`,
    `res`, `frame`): False at the first step that touches a wall (the state left there),
    True when all n_steps are clear.  At 8 m/s a car moves 0.8 m in a 0.1 s period."""
    s = _load(state)
    for _ in range(n_steps):
        s = _step(s, steer_target, speed_target, p, dt, integrator)
        if collides_at(dist, res, frame, s[X], s[Y], s[YAW]):
            _store(s, state)
            return False
    _store(s, state)
    return True


@jit
def rollout(state, steer_target, speed_target, p, dt, n_steps, integrator):
    """States after each of n_steps physics steps with a constant target: (n_steps, 7).
    `state` is not modified."""
    s = _load(state)
    out = np.empty((n_steps, STATE_SIZE))
    for i in range(n_steps):
        s = _step(s, steer_target, speed_target, p, dt, integrator)
        _store(s, out[i])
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
    d0 = _rates(x, y, steer, speed, yaw, 0.0, 0.0, 0.0, 0.0, p, False)
    dr = _rates(x, y, steer, speed, yaw, 1.0, 0.0, 0.0, 0.0, p, False)
    db = _rates(x, y, steer, speed, yaw, 0.0, 1.0, 0.0, 0.0, p, False)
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
