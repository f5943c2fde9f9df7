"""The transition table: where one planning period of each mode takes the car, as cell
offsets, from any cell.

The model is translation invariant, so one rollout of the shared vehicle model per
(heading, state within the heading, mode), started at a cell centre, serves every cell.
Each transition records `checks` points along the way (evenly spaced in time, the last at
the end of the period): a state is safe under a mode only if every checked point is, so a
transition cannot jump a wall thinner than a step.

With `steering=False` (the paper's kernel) the car is assumed to hold the mode's angle
already.  With `steering=True` the state holds the current angle (a mode), a transition
starts from it, and only modes the steering can reach within the period at the model's
rate limit are allowed; the next state holds the mode's angle.

A racing kernel's state also holds a speed level.  The (speed, steering) pairs a state
can hold are those whose steady cornering stays within `grip` of the tyres' friction
(`substate_map`; at 8 m/s only the gentlest steering); a mode is (speed choice, steering
target) with the speed choice one level down, hold or one level up, and its speed command
is the one that brings the car from the level's speed to exactly the next level at the
end of the period (`_speed_commands`, by bisection on the model), or no mode where the
model's acceleration and braking limits cannot.  A checked point's state is its speed's
level (rounded up: a car between two levels counts as the faster) and its steering's
nearest mode; a mode whose checked point is a pair the tyres cannot hold is not allowed.
The successor arrays then hold the successor's index within its heading (speed level and
steering together, `substate_map`) rather than a steering state alone.

The yaw rate and slip the state leaves out: every transition starts at the steady
cornering of its (speed, steering), but a car that just changed steering or speed is not
there yet.  `transient_margin` is how far, at most, the car's footprint at a checked point
can be from the steady start's, over every transient a transition of the table leaves it
in; K0 grows the footprint by it (docs/kernels.md, "What the state leaves out").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import prange

from kernels.params import KernelParams, heading_index, speed_level_index, steering_state_index
from shared.jit import jit
from shared.vehicle_model import (GRAVITY, INTEGRATORS, SPEED, STEER, X, Y, YAW, YAW_RATE, VehicleParams, rollout,
                                  steady_state)

# The margin is measured one transition deep and scaled by this: sampled two and three
# transitions deep, checked points stray at most 1.38 times as far (tests check 1.5).
TRANSIENT_DEPTH = 1.5


@dataclass
class Transitions:
    """Arrays indexed [heading, state within the heading, mode, check]: the state within a
    heading is the steering state (size 1 when not tracked), or for a racing kernel the
    (speed, steering) pair's index; the mode is speed choice x modes + steering target."""

    d_row: np.ndarray        # int16 cell offsets
    d_col: np.ndarray        # int16
    heading: np.ndarray      # int16 heading bin at the checked point
    steer: np.ndarray        # int16 state within the heading at the checked point
    valid: np.ndarray        # bool [heading, state, mode]: the mode is allowed
    transient: np.ndarray | None = None   # m per speed level: the transient margin (racing; not stored, rebuilt)

    ARRAYS = ("d_row", "d_col", "heading", "steer", "valid")

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.d_row.shape

    def equal(self, other: "Transitions") -> bool:
        return all(np.array_equal(getattr(self, n), getattr(other, n)) for n in self.ARRAYS)


def steering_state(steer: float, params: KernelParams) -> int:
    """The mode whose angle is nearest to `steer`."""
    return int(steering_state_index(steer, params.max_steer, params.modes))


def cornering(params: KernelParams, vehicle: VehicleParams = VehicleParams()) -> np.ndarray:
    """float [speed level, steering state]: the lateral acceleration (m/s^2) of steady
    cornering at each (speed, steering), by the shared model."""
    p = vehicle.array()
    return np.array([[abs(v * steady_state(0.0, 0.0, 0.0, v, a, p)[YAW_RATE]) for a in params.mode_angles()]
                     for v in params.speed_levels()])


def substate_map(params: KernelParams, vehicle: VehicleParams = VehicleParams()) -> np.ndarray:
    """int64 [speed level, steering state]: the index within a heading of each (speed,
    steering) pair, speed-major, or -1 for a pair whose steady cornering needs more than
    `grip` x mu g (a car cannot hold it: it would slide).  A fixed-speed kernel holds
    every steering state: [[0, 1, ..., S - 1]]."""
    if not params.racing:
        return np.arange(params.steering_states, dtype=np.int64)[None, :]
    held = cornering(params, vehicle) <= params.grip * vehicle.mu * GRAVITY
    out = np.full(held.shape, -1, dtype=np.int64)
    out[held] = np.arange(int(held.sum()))
    return out


def transition_table(params: KernelParams, vehicle: VehicleParams = VehicleParams()) -> Transitions:
    qmap = substate_map(params, vehicle)
    Q = int(qmap.max()) + 1
    H, M, C = params.headings, params.table_modes, params.table_checks
    shape = (H, Q, M, C)
    d_row, d_col = np.zeros(shape, np.int16), np.zeros(shape, np.int16)
    heading, steer = np.zeros(shape, np.int16), np.zeros(shape, np.int16)
    valid = np.zeros((H, Q, M), dtype=bool)
    p, angles, levels = vehicle.array(), params.mode_angles(), params.speed_levels()
    model = (p, params.physics_dt, params.physics_steps, INTEGRATORS[params.integrator])
    commands = np.full((Q, M), np.nan)
    # the friction circle: a mode that changes speed leaves less grip for cornering
    lateral = cornering(params, vehicle) if params.racing else np.zeros(qmap.shape)
    grip = params.grip * vehicle.mu * GRAVITY if params.racing else np.inf
    friction = vehicle.mu * GRAVITY if params.racing else np.inf
    _speed_commands(angles, params.steering, levels, qmap, vehicle.sv_max * params.period + 1e-9, lateral, grip,
                    friction, params.period, *model, commands)
    at = params.check_steps() - 1
    edges = np.array([-0.5, 0.5]) * params.spread * params.heading_bin if params.spread else np.zeros(0)
    _rollouts(angles, params.steering, levels, qmap, commands, params.heading_bin, params.cell, *model, at,
              params.max_steer, edges, d_row, d_col, heading, steer, valid)
    transient = None
    if params.racing:
        radius = math.hypot(0.5 * vehicle.length + params.margin, 0.5 * vehicle.width + params.margin)
        transient = np.zeros(len(levels))
        _transient_deviation(angles, levels, qmap, commands, *model, at, params.max_steer, radius, transient)
        transient *= TRANSIENT_DEPTH
    return Transitions(d_row, d_col, heading, steer, valid, transient)


@jit
def _command(state, steer_target, speed, p, dt, n_steps, integrator):
    """The speed command that takes `state` to exactly `speed` at the end of the period,
    by bisection (the end speed grows with the command), or NaN if the model's
    acceleration or braking limit cannot get there."""
    up = speed > state[SPEED]
    lo, hi = (speed, speed + 40.0) if up else (speed - 40.0, speed)
    reach = rollout(state, steer_target, hi if up else lo, p, dt, n_steps, integrator)[n_steps - 1, SPEED]
    if (up and reach < speed - 1e-9) or (not up and reach > speed + 1e-9):
        return np.nan
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        if rollout(state, steer_target, mid, p, dt, n_steps, integrator)[n_steps - 1, SPEED] < speed:
            lo = mid
        else:
            hi = mid
    return hi if up else lo


@jit
def _speed_commands(angles, steering, levels, qmap, reach, lateral, grip, friction, period, p, dt, n_steps, integrator,
                    out):
    """out[state, mode]: the mode's speed command from the state, NaN where the mode is not
    allowed (steering out of the period's reach, a target pair the tyres cannot hold, a
    speed change whose deceleration or acceleration, with the steady cornering of the pair
    it starts or ends at (`lateral`), needs more than `grip` of the friction circle, a
    rollout that leaves the tyres' circle, `friction` = mu g, on the way (`_within_grip`:
    the controller brakes at its full 9.51 m/s^2 for most of a period), a level the acceleration
    limits cannot reach).  Speed does not depend on heading, so
    once for all headings."""
    V, S = qmap.shape
    M = angles.shape[0]
    D = out.shape[1] // M
    for v in range(V):
        for s in range(S):
            q = qmap[v, s]
            if q < 0:
                continue
            for d in range(D):
                w = v + d - 1 if D == 3 else v
                if w < 0 or w >= V:
                    continue
                along = (levels[w] - levels[v]) / period
                for u in range(M):
                    start_angle = angles[s] if steering else angles[u]
                    if qmap[w, u if steering else 0] < 0 or abs(angles[u] - start_angle) > reach:
                        continue
                    if along != 0.0 and max(lateral[v, s], lateral[w, u]) ** 2 + along ** 2 > grip ** 2:
                        continue
                    state = steady_state(0.0, 0.0, 0.0, levels[v], start_angle, p)
                    command = levels[v] if w == v else _command(state, angles[u], levels[w], p, dt, n_steps,
                                                                 integrator)
                    if np.isfinite(command) and _within_grip(state, angles[u], command, friction, p, dt, n_steps,
                                                             integrator):
                        out[q, d * M + u] = command


@jit
def _within_grip(state, steer, command, limit, p, dt, n_steps, integrator):
    """Whether the car stays inside the friction circle all along the mode's rollout:
    sqrt(a_x^2 + a_y^2) <= limit at every physics step, a_x from the speed change and
    a_y = speed x yaw rate.  The pairs' steady cornering alone does not see a transient
    that brakes while it swings the steering in: load moves to the front axle, the yaw
    rate overshoots and a model with saturating tyres spins."""
    if not math.isfinite(limit):
        return True
    points = rollout(state, steer, command, p, dt, n_steps, integrator)
    speed = state[SPEED]
    for i in range(n_steps):
        along = (points[i, SPEED] - speed) / dt
        speed = points[i, SPEED]
        if along * along + (points[i, SPEED] * points[i, YAW_RATE]) ** 2 > limit * limit:
            return False
    return True


@jit(parallel=True)
def _rollouts(angles, steering, levels, qmap, commands, heading_bin, cell, p, dt, n_steps, integrator, at,
              max_steer, edges, d_row, d_col, heading, steer, valid):
    """One rollout per (heading, state, allowed mode), in compiled code: the table in
    milliseconds rather than a Python loop's tenth of a second; and one from each heading
    offset in `edges`, whose end is a further checked point.  A mode stays disallowed
    (and its row zero) if a checked point's (speed, steering) is not a state."""
    H, Q, Mt, C = d_row.shape
    V, S = qmap.shape
    M = angles.shape[0]
    for h in prange(H):
        row = np.empty((4, C), dtype=np.int64)
        yaw0 = h * heading_bin
        for v in range(V):
            for s in range(S):
                q = qmap[v, s]
                if q < 0:
                    continue
                for m in range(Mt):
                    if not np.isfinite(commands[q, m]):
                        continue
                    u = m % M
                    start_angle = angles[s] if steering else angles[u]
                    state = steady_state(0.5 * cell, 0.5 * cell, yaw0, levels[v], start_angle, p)
                    points = rollout(state, angles[u], commands[q, m], p, dt, n_steps, integrator)
                    ends = np.empty((edges.shape[0], points.shape[1]))
                    for e in range(edges.shape[0]):
                        edge = steady_state(0.5 * cell, 0.5 * cell, yaw0 + edges[e], levels[v], start_angle, p)
                        ends[e] = rollout(edge, angles[u], commands[q, m], p, dt, n_steps, integrator)[n_steps - 1]
                    ok = True
                    for k in range(C):
                        point = points[at[k]] if k < at.shape[0] else ends[k - at.shape[0]]
                        row[0, k] = math.floor(point[Y] / cell)
                        row[1, k] = math.floor(point[X] / cell)
                        row[2, k] = heading_index(point[YAW], H)
                        row[3, k] = 0
                        if steering:
                            level = speed_level_index(point[SPEED], levels)
                            sv = steering_state_index(point[STEER], max_steer, M)
                            row[3, k] = qmap[level, sv] if level >= 0 else -1
                            ok = ok and row[3, k] >= 0
                    if ok:
                        valid[h, q, m] = True
                        for k in range(C):
                            d_row[h, q, m, k], d_col[h, q, m, k] = row[0, k], row[1, k]
                            heading[h, q, m, k], steer[h, q, m, k] = row[2, k], row[3, k]


@jit
def _allowed(commands, q, m, levels, qmap, angles, cmd_state, p, dt, n_steps, integrator, max_steer, at):
    """Whether mode m from state q passes `_rollouts`' test (every checked point a state)."""
    M = angles.shape[0]
    if not np.isfinite(commands[q, m]):
        return False
    points = rollout(cmd_state, angles[m % M], commands[q, m], p, dt, n_steps, integrator)
    for k in range(at.shape[0]):
        level = speed_level_index(points[at[k], SPEED], levels)
        if level < 0 or qmap[level, steering_state_index(points[at[k], STEER], max_steer, M)] < 0:
            return False
    return True


@jit(parallel=True)
def _transient_deviation(angles, levels, qmap, commands, p, dt, n_steps, integrator, at, max_steer, radius, worst):
    """worst[level]: the farthest the footprint (a rectangle of half-diagonal `radius`) at a
    checked point of that speed level can be from the one the table assumes, in metres:
    over every allowed transition (from steady cornering) and every allowed mode after it,
    the distance between the checked points of that mode started from where the
    transition left the car (its yaw rate and slip) and started from steady cornering at
    the same speed and steering, plus `radius` x their heading difference."""
    V, S = qmap.shape
    M = angles.shape[0]
    Q, Mt = commands.shape
    per_state = np.zeros((V * S, V))
    for vs in prange(V * S):
        v, s = vs // S, vs % S
        q = qmap[v, s]
        if q < 0:
            continue
        start = steady_state(0.0, 0.0, 0.0, levels[v], angles[s], p)
        for m in range(Mt):
            if not _allowed(commands, q, m, levels, qmap, angles, start, p, dt, n_steps, integrator, max_steer, at):
                continue
            after = rollout(start, angles[m % M], commands[q, m], p, dt, n_steps, integrator)[n_steps - 1].copy()
            w = speed_level_index(after[SPEED], levels)
            u = steering_state_index(after[STEER], max_steer, M)
            q2 = qmap[w, u]
            after[X], after[Y], after[YAW] = 0.0, 0.0, 0.0
            steady = steady_state(0.0, 0.0, 0.0, levels[w], angles[u], p)
            for m2 in range(Mt):
                if not _allowed(commands, q2, m2, levels, qmap, angles, steady, p, dt, n_steps, integrator,
                                max_steer, at):
                    continue
                real = rollout(after, angles[m2 % M], commands[q2, m2], p, dt, n_steps, integrator)
                model = rollout(steady, angles[m2 % M], commands[q2, m2], p, dt, n_steps, integrator)
                for k in range(at.shape[0]):
                    a, b = real[at[k]], model[at[k]]
                    dev = math.hypot(a[X] - b[X], a[Y] - b[Y]) + radius * abs(a[YAW] - b[YAW])
                    level = speed_level_index(b[SPEED], levels)
                    per_state[vs, level] = max(per_state[vs, level], dev)
    for level in range(V):
        worst[level] = per_state[:, level].max()
