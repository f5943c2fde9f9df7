"""The supervisor: every action the agent picks is checked against the viability kernel
before it reaches the car, and replaced when it is unsafe.

An action is a steering target (rad) under a fixed-speed kernel, where the car holds the
kernel's speed, or a (steering, speed) target pair under a racing kernel, which governs
both.  From the car's state now (pose, speed, steering angle) the shared vehicle model
predicts where the action takes the car over the planning period (0.1 s), and, with the
second check, over two periods holding it (0.2 s).  Every predicted state must be in the
kernel, looked up at its predicted speed.  Under a racing kernel, which promises only the
ends of its 0.2 s periods, the footprint must instead be clear of walls at every physics
step on the way (0.08 m apart at 8 m/s) and the end of the 0.2 s in the kernel, by the
model and by the model with 20 % less friction (a floor slipperier than the model's), each
from its own yaw rate and slip carried from the last decision (the one whose heading
came out nearer the car's replaces the other's; a measured yaw rate, a gyro's, replaces
both predictions of it); and the agent's own action must not make
the car slide (its slip angle at most 0.2 rad at the end of each period):
docs/kernels.md, "The supervisor at speed".  A racing action whose 0.2 s does not end in
the kernel is safe all the same when it is near the fallback's (steering within 0.05 rad,
speed at most the profile's), clear of walls by a footprint 0.1 m wider, and the *braking
way on* after it reaches the kernel: pure pursuit on the centerline, slowing 1.5 m/s a
period, clear of walls at every physics step until, two periods on at the soonest, the
end of one is in the kernel (within 1 s), by both models.  That way on is itself a
fallback below, so a car let through on it always has one: docs/safety.md, "The braking
way on".
Then, in this order:

1. the agent's action, if its prediction is safe ("safe");
2. else the fallback driver's action, if its prediction is safe ("pure-pursuit"): pure
   pursuit on the centerline at the kernel's speed (fixed-speed), or on the map's raceline
   at its speed profile (racing; a map with no raceline: the centerline at the kernel's
   lowest speed level);
3. else the kernel mode nearest to the fallback's action whose prediction is safe
   ("mode") - a state inside the kernel always has one in the discrete model; the paper
   applies pure pursuit unchecked, we do not.  A racing mode is a steering angle of the
   kernel with a speed target one level down, the same or one level up from the car's
   (a car well under the level it is looked up at: up to that level only; or 0, the
   hardest braking, tried last), faster than the fallback's only when no
   slower one is safe; the last decision's action, for what is left of its checked 0.2 s,
   comes after the modes (racing: or that action, then its braking way on), then the
   braking way on from here, and then, by the model alone (what the kernel promises),
   not also with less grip: a mode, the last action and its way on, the way on;
4. if the car is already outside the kernel (a disturbance, a bad pose), or no mode is
   safe (the continuous car is not the discrete model), the best recovery mode: the one
   that gets back into the kernel soonest, else the one that stays clear of the walls
   longest; under a racing kernel at the hardest braking or a level down from the car's
   speed, scored by the worse of the two models.  Flagged as an emergency ("emergency",
   "no-safe-mode").

The whole decision is one compiled call (numpy and numba only, no torch): a few
microseconds when the agent's action is safe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from kernels.check import check_start
from kernels.kernel import Kernel, MapInfo, contains
from kernels.params import speed_level_index
from shared.collision import collides_at, map_frame
from shared.errors import InputError
from shared.jit import direct, jit
from shared.track import PROJECT_WINDOW, Track, project
from shared.vehicle_model import (INTEGRATORS, MAX_SPEED, SLIP, SPEED, STATE_SIZE, STEER, X, Y, YAW, YAW_RATE,
                                  VehicleParams, hold, hold_until_contact, steady_state)
from vehicle.pure_pursuit import LOOKAHEAD, RACE_GAIN, RACE_LEAD, RACE_LOOKAHEAD, profile_speed, pure_pursuit

@dataclass(frozen=True)
class SupervisorConfig:
    horizon: float = 0.1              # s: the prediction, one planning period
    second_check: bool = True         # also hold the action for a second period and check at 0.2 s
    physics_dt: float = 0.01          # s: the vehicle model's step (the simulator's)
    integrator: str = "rk4"
    race_grip: float = 0.8            # racing: an action must also be safe by the model with this share of its
                                      # friction (a car on a slipperier floor than the model's; 0.8 and not
                                      # the faulty car's own 0.9 leaves room for a late, noisy pose as well:
                                      # docs/safety.md, "At racing speed")
    braking_way: bool = True          # racing: an action near the fallback's may pass on its braking way on
                                      # (docs/safety.md, "The braking way on"); False: the 0.2 s end alone

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {self.integrator!r}")
        ratio = self.horizon / self.physics_dt
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("horizon must be a whole multiple of physics_dt")
        if not 0 < self.race_grip <= 1:
            raise ValueError("race_grip must be in (0, 1]")


class Decision(NamedTuple):        # (a named tuple: built on every check, and a dataclass costs ~2 us)
    action: float        # steering (rad) to apply
    intervened: bool     # True when the agent's action was replaced
    emergency: bool      # True when the car was outside the kernel, or nothing was safe
    reason: str          # "safe", "pure-pursuit", "mode", "emergency", "no-safe-mode"
    speed: float | None = None   # m/s to command: the kernel's (fixed-speed) or the decided one (racing)


REASONS = ("safe", "pure-pursuit", "mode", "emergency", "no-safe-mode")
_decision = tuple.__new__           # a Decision from its tuple, without the named tuple's Python-level __new__
_SAFE, _PURE_PURSUIT, _MODE, _EMERGENCY, _NO_SAFE_MODE = range(5)

# What one decision leaves for the next, in the supervisor's `memory` (float64): the
# fallback's place on its path; each model's (yaw rate, slip) one period on and whether
# they are carried; the same as this decision started from; each model's expected
# heading; the plan (the applied steering and speed, periods of its check still ahead);
# the periods of the braking way on driven so far; the braking way's place on its path.
_HINT, _CARRIED, _STARTED, _HEADINGS, _PLAN, _WAY, _WAY_HINT = 0, 1, 6, 11, 13, 16, 17
_MEMORY_SIZE = 18
_NO_GYRO = math.nan


@jit
def _angle_off(a):
    """|a| wrapped to [0, pi]: math.remainder(a, tau)'s size, which numba lacks (exact
    as it is: fmod and one subtraction of tau from a number within tau of it)."""
    r = np.fmod(a, math.tau)
    if r > math.pi:
        r -= math.tau
    elif r < -math.pi:
        r += math.tau
    return abs(r)


@jit
def _start_state(p, x, y, yaw, speed, steer, yaw_rate, slip, carried):
    """The model state a decision starts from: steady cornering, or the yaw rate and slip
    the last decision predicted."""
    state = steady_state(x, y, yaw, speed, steer, p)
    if carried:
        state[YAW_RATE], state[SLIP] = yaw_rate, slip
    return state


# m/s under the level below that a between-levels car brakes for, so that the proportional
# speed controller ends the period at or under the level, not a hair above it
_UNDERSHOOT = 0.15
# rad: an agent's racing action whose predicted slip angle passes this at the end of a
# period makes the car slide, where the kernel models steady cornering (held at the limit,
# the friction-limited model settles under 0.16 rad; beyond it the car is spinning).  Full
# throttle from low speed at a steering angle does it.  The fallbacks are not held to it:
# they are what brings a sliding car back.
_MAX_SLIP = 0.2
# m/s: a racing car more than this under the speed level it is looked up at may speed up
# to that level, not to the one above it, in one decision
_LEVEL_REACHED = 0.5
_SAFE_MODEL, _SAFE_BOTH = 1, 2     # `_safety`: by the model alone, or also with less grip
_RECOVERY_PERIODS = 10      # how far (in periods) an emergency looks for a way back
_HEADING_MATCH = 0.01       # rad: how much nearer one model's heading must be for it to be the car's
# The braking way on (racing): pure pursuit on the centerline (away from the walls, where
# the kernel holds most) with the fallback's lookahead, slowing `_BRAKE_STEP` m/s a period
# (the kernel's own level per 0.2 s), for at most `_BRAKE_PERIODS`, until the end of a
# period is in the kernel, `_WAY_SETTLE` periods on at the soonest (the end of a swerve
# is not yet a state the kernel's transient bound covers).  An agent's action may take it
# when it is near the fallback's (steering within `_WAY_NEAR`, speed at most the
# fallback's) and clear of walls by a footprint `_WAY_MARGIN` wider on every side: room
# for a car that is not the model (docs/safety.md, "The braking way on").
_BRAKE_PERIODS, _BRAKE_STEP, _WAY_SETTLE = 10, 1.5, 2
_WAY_LOOKAHEAD, _WAY_GAIN = RACE_LOOKAHEAD, RACE_GAIN
_WAY_NEAR, _WAY_MARGIN = 0.05, 0.1         # rad, m


@jit
def _in_kernel(lut, dist, res, frame, s, target, p, dt, n, integrator, sweep):
    """Is the car in state `s` safe by the kernel?  A kernel state at its speed (looked up
    at the level at or above it); or, for a racing kernel's car between two levels, one
    whose braking to the level below, steering `target`, is clear of walls and ends a
    kernel period (2n physics steps) later in the kernel: the kernel's promise one braking
    period on, checked by the model, instead of the faster level's."""
    if contains(lut, s[X], s[Y], s[YAW], s[STEER], s[SPEED]):
        return True
    if not sweep:
        return False
    levels = lut[5]
    below = -1
    for i in range(levels.shape[0]):
        if levels[i] < s[SPEED] - 1e-6:
            below = i
    if below < 0 or below == levels.shape[0] - 1:
        return False           # under the lowest level (looked up there already), or above the top
    t = s.copy()
    if not hold_until_contact(t, target, levels[below] - _UNDERSHOOT, p, dt, 2 * n, integrator, dist, res, frame):
        return False
    return contains(lut, t[X], t[Y], t[YAW], t[STEER], t[SPEED])


# `_safe_under`, `_safety`, `_safe` and `_choose` are inlined into `_decide` (compiled
# longer, once): a call passes some twenty arrays, and numba counts a reference to each
# on the way in and out, atomically, which was a quarter of the compiled call's time
@jit(inline="always")
def _safe_under(lut, dist, res, frame, state, target, speed, p, dt, n, periods, integrator, sweep,
                first, max_slip=np.inf):
    """Holding (steering `target`, `speed`) for `periods` periods, is the car safe: in the
    kernel after each period (fixed-speed), or, with `sweep` (racing), clear of walls at
    every physics step, its slip angle at most `max_slip` at the end of each period, and
    in the kernel at the end (a racing kernel promises the ends of its 0.2 s periods, not
    the states between)?  The state after the first period is left in `first`."""
    first[:] = state
    s = first
    for k in range(periods):
        if k == 1:
            s = first.copy()
        if sweep:
            if not hold_until_contact(s, target, speed, p, dt, n, integrator, dist, res, frame):
                return False
            if abs(s[SLIP]) > max_slip:
                return False
            if k == periods - 1 and not _in_kernel(lut, dist, res, frame, s, target, p, dt, n, integrator, sweep):
                return False
        else:
            hold(s, target, speed, p, dt, n, integrator)
            if not contains(lut, s[X], s[Y], s[YAW], s[STEER], s[SPEED]):
                return False
    return True


@jit(inline="always")
def _safety(lut, dist, res, frame, state, state_low, target, speed, p, p_low, dt, n, periods, integrator, sweep,
            first, first_low, max_slip=np.inf):
    """`_safe_under` by the model from `state`, and, racing, by the model with less grip
    (`p_low`) from `state_low` (that model's own yaw rate and slip) as well: SAFE_BOTH
    (fixed-speed: safe by the model), SAFE_MODEL (racing: by the model but not also on the
    slipperier tyres) or 0.  The states after the first period are left in `first` and,
    racing, `first_low` (complete only when it is SAFE_BOTH; fixed-speed: not written)."""
    if not _safe_under(lut, dist, res, frame, state, target, speed, p, dt, n, periods, integrator, sweep, first,
                       max_slip):
        return 0
    if not sweep or _safe_under(lut, dist, res, frame, state_low, target, speed, p_low, dt, n, periods, integrator,
                                sweep, first_low, max_slip):
        return _SAFE_BOTH
    return _SAFE_MODEL


@jit(inline="always")
def _safe(lut, dist, res, frame, state, state_low, target, speed, p, p_low, dt, n, periods, integrator, sweep, first,
          first_low, max_slip=np.inf):
    """Safe on both tyres (`_safety`)."""
    return _safety(lut, dist, res, frame, state, state_low, target, speed, p, p_low, dt, n, periods, integrator,
                   sweep, first, first_low, max_slip) == _SAFE_BOTH


@jit(inline="always")
def _widened(frame):
    """A collision frame whose footprint is `_WAY_MARGIN` wider on every side."""
    return (frame[0], frame[1], frame[2], frame[3], frame[4], frame[5] + _WAY_MARGIN, frame[6] + _WAY_MARGIN)


@jit(inline="always")
def _brakes_in(lut, dist, res, frame, way, hint, s, p, dt, n, integrator, periods, first, done):
    """From state `s` (changed), the braking way on: pure pursuit on `way`'s path, slowing
    `_BRAKE_STEP` a period down to the lowest level.  Is it clear of walls at every
    physics step until the end of a period is in the kernel, within `periods` and, with
    the `done` periods of it already driven, `_WAY_SETTLE` on at the soonest?  The state
    after its first period is left in `first`."""
    path, arc, lookahead, gain = way
    lowest = lut[5][0]
    for k in range(periods):
        steer, hint = pure_pursuit(s[X], s[Y], s[YAW], path, arc, hint, lookahead + gain * s[SPEED], p[3] + p[4],
                                   p[9])
        if not hold_until_contact(s, steer, max(lowest - _UNDERSHOOT, s[SPEED] - _BRAKE_STEP), p, dt, n,
                                  integrator, dist, res, frame):
            return False
        if k == 0:
            first[:] = s
        if done + k + 1 >= _WAY_SETTLE and _in_kernel(lut, dist, res, frame, s, steer, p, dt, n, integrator, True):
            return True
    return False


@jit(inline="always")
def _then_brakes(lut, dist, res, frame, way, hint, state, state_low, target, speed, p, p_low, dt, n, integrator,
                 periods, first, first_low, max_slip, both=True):
    """Racing: holding (steering `target`, `speed`) for `periods` periods, clear of walls
    with a footprint `_WAY_MARGIN` wider and not sliding at the end of each, and then the
    braking way on (`_brakes_in`), by the model and (`both`) the low-grip model too?  Each
    model's state after the first period is left in `first` and `first_low`."""
    scratch = np.empty_like(state)
    wide = _widened(frame)
    for which in range(2 if both else 1):
        s, q, out = (state, p, first) if which == 0 else (state_low, p_low, first_low)
        out[:] = s
        t = out
        for k in range(periods):
            if k == 1:
                t = out.copy()
            if not hold_until_contact(t, target, speed, q, dt, n, integrator, dist, res, wide):
                return False
            if abs(t[SLIP]) > max_slip:
                return False
        if not _brakes_in(lut, dist, res, frame, way, hint, t if periods > 1 else t.copy(), q, dt, n, integrator,
                          _BRAKE_PERIODS, scratch, 0):
            return False
    return True


@jit
def _recovery_score(lut, dist, res, frame, state, target, speed, p, dt, n, periods, integrator, sweep):
    """Lower is better: the period at which holding (`target`, `speed`) gets back into the
    kernel, or past `periods` less the periods it stays clear of walls."""
    s = state.copy()
    for k in range(periods):
        if sweep:
            if not hold_until_contact(s, target, speed, p, dt, n, integrator, dist, res, frame):
                return 2 * periods - k
        else:
            hold(s, target, speed, p, dt, n, integrator)
        if contains(lut, s[X], s[Y], s[YAW], s[STEER], s[SPEED]):
            return k
        if collides_at(dist, res, frame, s[X], s[Y], s[YAW]):
            return 2 * periods - k
    return periods


@jit
def _fallback(x, y, yaw, speed, route, hint, p):
    """The fallback driver's (steering, speed target, hint): pure pursuit on the route's
    path, its lookahead `lookahead + gain x speed`, at the route's profile `lead` s ahead
    (or its fixed speed when the profile is empty)."""
    path, arc, profile, lookahead, gain, lead, fixed_speed = route
    steer, hint = pure_pursuit(x, y, yaw, path, arc, hint, lookahead + gain * speed, p[3] + p[4], p[9])
    if profile.shape[0] == 0:
        return steer, fixed_speed, hint
    s = project(x, y, path, arc, hint, PROJECT_WINDOW)[0]
    return steer, profile_speed(arc, profile, s, speed, lead), hint


@jit(inline="always")
def _choose(lut, dist, res, frame, route, hint, p, p_low, modes, speeds, steer_per_speed, brake, state, state_low,
            action, speed_target, agent_ok, plan, done, way, way_hint, dt, n, periods, integrator, sweep,
            recovery_periods, way_on, first, first_low):
    """(applied steering, speed target, reason code, the fallback's new hint, periods of
    the applied action's check still ahead after this one, or -1 for a period of the
    braking way on) for the car in `state` (racing: in `state_low`
    by the low-grip model); `first` and `first_low` are left holding each model's state
    one period after the applied action (fixed-speed: `first_low` is `first`, and only the
    model runs).  `speeds` are the speed targets a mode may take (the fixed speed alone,
    or 0 and the racing levels); `steer_per_speed` weighs a speed difference against a
    steering one when ordering modes by nearness to the fallback; `brake` is the
    emergency's speed target (racing: also a level down from the car's, or the lowest
    level from under it); `plan` the last decision's (steering, speed, periods of its
    check still ahead); `done` the periods of the braking way on driven so far, `way`
    its path, arc, lookahead and gain, and `way_hint` its place on that path."""
    x, y, yaw, steer = state[X], state[Y], state[YAW], state[STEER]
    # fixed-speed: only from a kernel state; racing: any action whose whole prediction is
    # checked, since between the ends of its periods the car is not expected to be in it
    # (whether it is, is asked only to name an emergency)
    may = sweep or contains(lut, x, y, yaw, steer, state[SPEED])
    if may and agent_ok and _safe(lut, dist, res, frame, state, state_low, action, speed_target, p, p_low, dt, n,
                                  periods, integrator, sweep, first, first_low, _MAX_SLIP):
        return action, speed_target, _SAFE, hint, periods - 1.0
    pp, pp_speed, hint_pp = _fallback(x, y, yaw, state[SPEED], route, hint, p)
    if (sweep and way_on and agent_ok and abs(action - pp) <= _WAY_NEAR and speed_target <= pp_speed
            and _then_brakes(lut, dist, res, frame, way, way_hint, state, state_low, action, speed_target, p, p_low,
                             dt, n, integrator, periods, first, first_low, _MAX_SLIP)):
        return action, speed_target, _SAFE, hint_pp, periods - 1.0
    hint = hint_pp
    # racing: the fallback and the modes change speed by at most a level per decision, as
    # the kernel's modes do (a target far above the car's speed is full throttle in a turn)
    lo_v, hi_v = 0.0, np.inf
    if speeds.shape[0] > 1:
        level = speed_level_index(state[SPEED], speeds[1:])     # (speeds[0] is the hardest braking's 0)
        cur = speeds.shape[0] - 1 if level < 0 else level + 1    # the level it is looked up at; above the top: the top
        # a car well under the level it is looked up at has not reached it: that level is
        # as far up as it may go (the one above is more than a level's acceleration away)
        up = 0 if speeds[cur] > state[SPEED] + _LEVEL_REACHED else 1
        lo_v, hi_v = speeds[max(cur - 1, 1)], speeds[min(cur + up, speeds.shape[0] - 1)]
        pp_speed = min(pp_speed, hi_v)
    if may and _safe(lut, dist, res, frame, state, state_low, pp, pp_speed, p, p_low, dt, n, periods, integrator,
                     sweep, first, first_low):
        return pp, pp_speed, _PURE_PURSUIT, hint, periods - 1.0
    m = modes.shape[0]
    if may:
        cost = np.empty(m * speeds.shape[0])
        for j in range(speeds.shape[0]):
            # no faster than the fallback while a slower mode is safe, then at most a level up
            rank = 0.0 if speeds[j] <= max(pp_speed, speeds[0]) + 1e-9 else (1e2 if speeds[j] <= hi_v else np.inf)
            # stopping (racing: speed 0, the first of `speeds`) only when no mode moves on
            if speeds.shape[0] > 1 and speeds[j] == 0.0:
                rank = 1e3
            elif speeds[j] < lo_v:
                rank = np.inf
            for i in range(m):
                cost[j * m + i] = rank + abs(modes[i] - pp) + steer_per_speed * abs(speeds[j] - pp_speed)
        nominal, kept = -1, np.empty_like(first)     # the first mode safe by the model alone, and its `first`
        for k in np.argsort(cost, kind="mergesort"):
            if not np.isfinite(cost[k]):
                break
            target, v = modes[k % m], speeds[k // m]
            safety = _safety(lut, dist, res, frame, state, state_low, target, v, p, p_low, dt, n, periods,
                             integrator, sweep, first, first_low)
            if safety == _SAFE_BOTH:
                return target, v, _MODE, hint, periods - 1.0
            if safety == _SAFE_MODEL and nominal < 0:
                nominal = k
                kept[:] = first
        if sweep:
            # racing: the last decision's action for what is left of its checked periods, to
            # the kernel state its check ended in (where the kernel promises a mode)
            left = int(plan[2])
            if left > 0 and (_safe(lut, dist, res, frame, state, state_low, plan[0], plan[1], p, p_low, dt, n, left,
                                   integrator, sweep, first, first_low)
                             or way_on and _then_brakes(lut, dist, res, frame, way, way_hint, state, state_low,
                                                        plan[0], plan[1], p, p_low, dt, n, integrator, left, first,
                                                        first_low, np.inf)):
                return plan[0], plan[1], _MODE, hint, left - 1.0
            # then the fallback's braking way on, from here, by both models
            steer_b, _ = pure_pursuit(x, y, yaw, way[0], way[1], way_hint, way[2] + way[3] * state[SPEED],
                                      p[3] + p[4], p[9])
            brake_v = max(speeds[1] - _UNDERSHOOT, state[SPEED] - _BRAKE_STEP)
            braked = way_on and _brakes_in(lut, dist, res, frame, way, way_hint, state.copy(), p, dt, n,
                                           integrator, _BRAKE_PERIODS, first, done)
            if braked and _brakes_in(lut, dist, res, frame, way, way_hint, state_low.copy(), p_low, dt, n,
                                     integrator, _BRAKE_PERIODS, first_low, done):
                return steer_b, brake_v, _MODE, hint, -1.0
            # then a mode safe by the model alone: what the kernel promises, without the
            # margin of the slipperier tyres (near the edge a car may have to give that up)
            if nominal >= 0:
                first[:] = kept
                first_low[:] = state_low
                hold(first_low, modes[nominal % m], speeds[nominal // m], p_low, dt, n, integrator)
                return modes[nominal % m], speeds[nominal // m], _MODE, hint, periods - 1.0
            # and, by the model alone, the last decision's action and then its braking way on, or
            # the braking way on from here
            if way_on and left > 0 and _then_brakes(lut, dist, res, frame, way, way_hint, state, state_low, plan[0],
                                                    plan[1], p, p_low, dt, n, integrator, left, first, first_low,
                                                    np.inf, False):
                first_low[:] = state_low
                hold(first_low, plan[0], plan[1], p_low, dt, n, integrator)
                return plan[0], plan[1], _MODE, hint, left - 1.0
            if braked:
                first[:] = state
                hold(first, steer_b, brake_v, p, dt, n, integrator)
                first_low[:] = state_low
                hold(first_low, steer_b, brake_v, p_low, dt, n, integrator)
                return steer_b, brake_v, _MODE, hint, -1.0
    # emergency: the best way back by both tyres' reckoning, braking as hard as a racing car
    # can or, racing, a level down from the car's speed: on a slipperier floor the hardest
    # braking leaves the tyres nothing to steer with (and a car stopped outside the kernel
    # may move on at the lowest level)
    best, best_v, best_score = pp, brake, np.inf
    order = np.argsort(np.abs(modes - pp), kind="mergesort")
    for c in range(2 if sweep else 1):
        v = brake if c == 0 else lo_v
        for j in range(-1, m):
            target = pp if j < 0 else modes[order[j]]
            score = _recovery_score(lut, dist, res, frame, state, target, v, p, dt, n, recovery_periods, integrator,
                                    sweep)
            if sweep and score < best_score:       # (the worse of the two can only be worse still)
                score = max(score, _recovery_score(lut, dist, res, frame, state_low, target, v, p_low, dt, n,
                                                   recovery_periods, integrator, sweep))
            if score < best_score:
                best, best_v, best_score = target, v, score
    first[:] = state
    hold(first, best, best_v, p, dt, n, integrator)
    if sweep:
        first_low[:] = state_low
        hold(first_low, best, best_v, p_low, dt, n, integrator)
    inside = _in_kernel(lut, dist, res, frame, state, steer, p, dt, n, integrator, sweep) if sweep else may
    return best, best_v, (_NO_SAFE_MODE if inside else _EMERGENCY), hint, 0.0


# numba unboxes every array argument at every call (~40 ns and a heap block apiece), and
# `_decide` has fourteen that never change: they travel as four, the kernel's bitset and
# the distance map as they are and the others, 8-byte numbers all, end to end in one
# float64 and one int64 array, the ints led by where each array starts and the kernel's
# speed level count
_FLOATS, _INTS = 11, 3
_LAYOUT = _FLOATS + _INTS + 3


def _packed(lut, route, p, p_low, modes, speeds, way) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ints, floats, the kernel's bitset): what `_unpacked` takes apart again."""
    words, rank, safe, geom, substates, levels = lut
    floats = (geom, levels, route[0], route[1], route[2], p, p_low, modes, speeds, way[0], way[1])
    # (the bitmask words as their bits; the rest converted, so that nothing promotes the
    # buffer to floats)
    ints = (words.view(np.int64), rank.astype(np.int64), substates.astype(np.int64))
    starts = np.cumsum([0] + [a.size for a in floats])
    int_starts = _LAYOUT + np.cumsum([0] + [a.size for a in ints])
    head = np.concatenate([starts, int_starts, [substates.shape[0]]])
    return (np.concatenate([head, *(a.ravel() for a in ints)]).astype(np.int64),
            np.concatenate([a.ravel() for a in floats]).astype(np.float64), safe)


@jit(inline="always")
def _unpacked(ints, floats, safe):
    """The kernel's lookup table, the fallback route's path, arc and profile, the two
    models' parameters, the modes, the speeds and the braking way's path and arc, from
    `_packed`'s arrays (views)."""
    f, i, rows = ints[:_FLOATS + 1], ints[_FLOATS + 1:_LAYOUT - 1], ints[_LAYOUT - 1]
    substates = ints[i[2]:i[3]].reshape((rows, (i[3] - i[2]) // rows))
    lut = (ints[i[0]:i[1]].view(np.uint64), ints[i[1]:i[2]], safe, floats[f[0]:f[1]], substates, floats[f[1]:f[2]])
    path = floats[f[2]:f[3]].reshape(((f[3] - f[2]) // 2, 2))
    way = floats[f[9]:f[10]].reshape(((f[10] - f[9]) // 2, 2))
    return (lut, path, floats[f[3]:f[4]], floats[f[4]:f[5]], floats[f[5]:f[6]], floats[f[6]:f[7]],
            floats[f[7]:f[8]], floats[f[8]:f[9]], way, floats[f[10]:f[11]])


@jit
def _decide(ints, floats, safe, dist, res, frame, gains, steer_per_speed, brake, dt, n, periods, integrator, sweep,
            recovery_periods, way_on, memory, x, y, yaw, speed, steer, gyro, action, speed_target, agent_ok):
    """One whole decision (the arguments the same at every check first, `memory` last of
    them; `gains` the fallback route's lookahead, gain, lead and fixed speed): the model
    states now (the model's and, racing, the low-grip model's), the choice, and, into
    `memory`, what the next decision carries from it.  Returns (applied steering, speed
    target, reason code)."""
    if not np.isfinite(x + y + yaw + speed + steer):
        raise ValueError("check: the pose, speed and steering angle must be finite numbers")
    lut, path, arc, profile, p, p_low, modes, speeds, way_path, way_arc = _unpacked(ints, floats, safe)
    route = (path, arc, profile) + gains
    way = (way_path, way_arc, _WAY_LOOKAHEAD, _WAY_GAIN)
    # A localiser reports pose, speed and steering but not slip, and not always the yaw
    # rate: those come from the last decision's prediction, each model's from its own
    # (exact when the car is that model), or, after a reset, the values of steady cornering.
    yaw_rate, slip = memory[_CARRIED], memory[_CARRIED + 1]
    yaw_rate_low, slip_low = memory[_CARRIED + 2], memory[_CARRIED + 3]
    carried = memory[_CARRIED + 4] != 0.0
    if carried and sweep:
        # the heading the car reached tells which tyres it is on: the one model's yaw
        # rate and slip replace the other's when its heading was clearly nearer
        miss, miss_low = _angle_off(yaw - memory[_HEADINGS]), _angle_off(yaw - memory[_HEADINGS + 1])
        if miss_low + _HEADING_MATCH < miss:
            yaw_rate, slip = yaw_rate_low, slip_low
        elif miss + _HEADING_MATCH < miss_low:
            yaw_rate_low, slip_low = yaw_rate, slip
        # a measured yaw rate (a gyro) replaces both predictions of it: a car sliding at
        # its limit turns in ways neither model's open-loop prediction keeps up with
        # (docs/safety.md, "At racing speed"); at 2 m/s the prediction is kept, exact enough
        if np.isfinite(gyro):
            yaw_rate = yaw_rate_low = gyro
    memory[_STARTED], memory[_STARTED + 1], memory[_STARTED + 2] = yaw_rate, slip, yaw_rate_low
    memory[_STARTED + 3], memory[_STARTED + 4] = slip_low, memory[_CARRIED + 4]
    plan = (memory[_PLAN], memory[_PLAN + 1], memory[_PLAN + 2])
    hint = int(memory[_HINT])
    state = _start_state(p, x, y, yaw, speed, steer, yaw_rate, slip, carried)
    state_low = _start_state(p_low, x, y, yaw, speed, steer, yaw_rate_low, slip_low, carried) if sweep else state
    hint = project(x, y, route[0], route[1], hint, PROJECT_WINDOW)[1]     # the fallback's place, kept current
    way_hint = int(memory[_WAY_HINT])
    if sweep:
        way_hint = project(x, y, way_path, way_arc, way_hint, PROJECT_WINDOW)[1]
    memory[_WAY_HINT] = way_hint
    first = np.empty_like(state)
    first_low = np.empty_like(state) if sweep else first
    applied, v, code, hint, left = _choose(lut, dist, res, frame, route, hint, p, p_low, modes, speeds,
                                           steer_per_speed, brake, state, state_low, action, speed_target, agent_ok,
                                           plan, memory[_WAY], way, way_hint, dt, n, periods, integrator, sweep,
                                           recovery_periods, way_on, first, first_low)
    memory[_HINT] = hint
    memory[_CARRIED], memory[_CARRIED + 1] = first[YAW_RATE], first[SLIP]
    memory[_CARRIED + 2], memory[_CARRIED + 3], memory[_CARRIED + 4] = first_low[YAW_RATE], first_low[SLIP], 1.0
    memory[_HEADINGS], memory[_HEADINGS + 1] = first[YAW], first_low[YAW]
    memory[_PLAN], memory[_PLAN + 1] = applied, v
    # what is left of the applied action's check after this period (racing: the fallback
    # of the next decision)
    memory[_PLAN + 2] = max(left, 0.0)
    # (-1: a period of the braking way on, counted until it settles)
    memory[_WAY] = memory[_WAY] + 1.0 if left < 0.0 else 0.0
    return applied, v, code


@jit
def _accepts(lut, dist, res, frame, route, hint, way, way_hint, p, p_low, x, y, yaw, speed, steer, yaw_rate, slip,
             yaw_rate_low, slip_low, carried, actions, speed_targets, yaw_offsets, dt, n, periods, integrator, sweep,
             way_on, firsts):
    """Per action: would `_decide` let it through from this state, the heading off by its
    `yaw_offsets` entry?  The decision's first branches alone.  `firsts[i]` is left holding
    the model's state one period after action i, where it was let through."""
    out = np.zeros(actions.shape[0], dtype=np.bool_)
    scratch = np.empty(firsts.shape[1])
    if sweep:       # (the fallback's and the way on's places: asked only of a racing action)
        hint = project(x, y, route[0], route[1], hint, PROJECT_WINDOW)[1]
        way_hint = project(x, y, way[0], way[1], way_hint, PROJECT_WINDOW)[1]
    for i in range(actions.shape[0]):
        h = yaw + yaw_offsets[i]
        if not (np.isfinite(actions[i]) and np.isfinite(speed_targets[i])):
            continue
        state = _start_state(p, x, y, h, speed, steer, yaw_rate, slip, carried)
        state_low = _start_state(p_low, x, y, h, speed, steer, yaw_rate_low, slip_low, carried) if sweep else state
        if sweep or contains(lut, x, y, h, steer, speed):
            out[i] = _safe(lut, dist, res, frame, state, state_low, actions[i], speed_targets[i], p, p_low, dt, n,
                           periods, integrator, sweep, firsts[i], scratch, _MAX_SLIP)
            if sweep and way_on and not out[i]:
                pp, pp_speed, _ = _fallback(x, y, h, speed, route, hint, p)
                if abs(actions[i] - pp) > _WAY_NEAR or speed_targets[i] > pp_speed:
                    continue
                out[i] = _then_brakes(lut, dist, res, frame, way, way_hint, state, state_low, actions[i],
                                      speed_targets[i], p, p_low, dt, n, integrator, periods, firsts[i], scratch,
                                      _MAX_SLIP)
    return out


@jit
def _progress(lut, path, arc, hint, p, state, actions, speed_target, dt, n, integrator, lookahead, periods,
              heading_margin):
    """Per action: centerline progress (m) after holding it one period, then following
    pure pursuit for `periods` more, the rollout cut short where the car leaves the
    kernel or would leave it were its heading `heading_margin` off; less the same for pure
    pursuit's own action."""
    length = arc[path.shape[0]]
    s0, hint, _ = project(state[X], state[Y], path, arc, hint, PROJECT_WINDOW)
    pp, _ = pure_pursuit(state[X], state[Y], state[YAW], path, arc, hint, lookahead, p[3] + p[4], p[9])
    out = np.empty(actions.shape[0] + 1)
    for i in range(actions.shape[0] + 1):
        s = state.copy()
        hold(s, actions[i] if i < actions.shape[0] else pp, speed_target, p, dt, n, integrator)
        h = hint
        for _ in range(periods):
            if not (contains(lut, s[X], s[Y], s[YAW], s[STEER])
                    and contains(lut, s[X], s[Y], s[YAW] - heading_margin, s[STEER])
                    and contains(lut, s[X], s[Y], s[YAW] + heading_margin, s[STEER])):
                break
            u, h = pure_pursuit(s[X], s[Y], s[YAW], path, arc, h, lookahead, p[3] + p[4], p[9])
            hold(s, u, speed_target, p, dt, n, integrator)
        ds = project(s[X], s[Y], path, arc, h, PROJECT_WINDOW)[0] - s0
        out[i] = (ds + length / 2) % length - length / 2       # across the start line either way
    return out[:-1] - out[-1]


class Supervisor:
    """Checks the agent's actions against a kernel; see the module docstring.

    `check` is the only call on the control loop that drives the car; `accepts` asks
    about an action without driving it (the learner's supervisor labels); `reset` forgets
    the fallback's place on its path (call it when the car is put somewhere else).
    A kernel for another map, vehicle or model step, or with no safe start state, is
    refused here, before a car drives under it; `kernel_file` names it in the error.
    `start_state=False` skips the start check, for a track whose reference path is not
    one a car starts on (a test's deliberately bad path).

    Under a racing kernel (`racing`) an action is (steering, speed) and the decision's
    `speed` is what to command; the fallback drives the raceline at its profile; and
    `check`'s `yaw_rate`, where the car measures one (rad/s, as old as the pose),
    replaces the yaw rate carried from the last decision (after a reset the first check
    starts from steady cornering, as without one; a fixed-speed check keeps its own
    prediction).
    """

    def __init__(self, kernel: Kernel, track: Track, vehicle: VehicleParams = VehicleParams(),
                 config: SupervisorConfig = SupervisorConfig(), kernel_file: str | None = None,
                 start_state: bool = True):
        where = str(kernel_file) if kernel_file else f"the kernel for {kernel.map.name}"
        if not kernel.map.same_map(MapInfo.of(track)):
            raise InputError(where, f"the kernel was built for map '{kernel.map.name}', not for '{track.name}'")
        if kernel.vehicle != vehicle:
            raise InputError(where, "the kernel was built for other vehicle parameters")
        if (kernel.params.physics_dt, kernel.params.integrator) != (config.physics_dt, config.integrator):
            raise InputError(where, f"the kernel steps the model at {kernel.params.physics_dt} s with "
                                    f"{kernel.params.integrator}, the supervisor at {config.physics_dt} s "
                                    f"with {config.integrator}")
        if start_state:
            check_start(kernel, track, where, "rebuild it with a lower --speed or --margin")
        self.kernel, self.track, self.vehicle, self.config = kernel, track, vehicle, config
        self._p = vehicle.array()
        self._p_low = vehicle.replace(mu=vehicle.mu * config.race_grip).array()     # racing: also safe on these tyres
        self._modes = kernel.mode_angles().astype(np.float64)
        self._n = int(round(config.horizon / config.physics_dt))
        self._periods = 2 if config.second_check else 1
        self._integrator = INTEGRATORS[config.integrator]
        self._frame = map_frame(track, vehicle.length / 2, vehicle.width / 2)
        self._dist = track.distance
        self.racing = kernel.params.racing
        levels = kernel.params.speed_levels()
        self._lowest_speed = float(levels[0])
        # the fallback's route: pure pursuit on the centerline at the lowest (or only) speed,
        # or, racing on a map with a raceline, on the raceline at its profile (as the raceline driver)
        self._route = (track.centerline, track.arc, np.zeros(0), LOOKAHEAD, 0.0, 0.0, self._lowest_speed)
        if not self.racing:        # today's supervisor, exactly: one speed, the centerline, no sweep
            self._speeds, self._steer_per_speed, self._brake = levels, 0.0, self._lowest_speed
        else:
            self._speeds, self._brake = np.concatenate([[0.0], levels]), 0.0
            # a speed level's gap weighs as much as a steering mode's
            self._steer_per_speed = (float(self._modes[1] - self._modes[0]) / float(np.min(np.diff(levels))))
            race = track.raceline_path
            if race is not None:
                path, arc, profile = race
                self._route = (path, arc, np.minimum(profile, levels[-1]), RACE_LOOKAHEAD, RACE_GAIN, RACE_LEAD, 0.0)
        # `_decide`'s arguments that are the same at every check, gathered (and its arrays
        # packed) once, and the compiled `_decide` called directly: looking them up one by
        # one and numba's dispatch were a fifth of a 2 m/s check
        self._decide = None
        # (the last six, compiled in as constants: steps a period, periods, integrator, racing, recovery
        # periods, the braking way on)
        self._constants = (self._n, self._periods, self._integrator, self.racing, _RECOVERY_PERIODS,
                           bool(config.braking_way))
        self._memory = np.zeros(_MEMORY_SIZE)         # what each decision leaves the next (`_decide`)
        # the braking way on: pure pursuit on the centerline, with the fallback's lookahead
        self._way = (track.centerline, track.arc, _WAY_LOOKAHEAD, _WAY_GAIN)
        self._fixed = (*_packed(kernel.lut, self._route, self._p, self._p_low, self._modes, self._speeds, self._way),
                       self._dist, track.resolution, self._frame, self._route[3:], self._steer_per_speed,
                       self._brake, config.physics_dt, *self._constants)
        self.reset()

    def _compiled_decide(self):
        """`_decide` compiled for the types its arguments have at every check: the car's
        numbers (pose, speed, steering, gyro, action) as floats, so that numba takes any
        number given for one as float() would."""
        end = len(self._fixed)
        return direct(_decide, (*self._fixed, self._memory, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True),
                      constant=range(end - len(self._constants), end))

    def __getstate__(self) -> dict:
        """Pickled without the compiled decision (a process's own code): the copy compiles
        it again, or loads it from the cache, at its first check."""
        return {**self.__dict__, "_decide": None}

    def __copy__(self) -> "Supervisor":
        """A copy that checks on its own from here (what-if checks): its own memory of the
        last decision, the rest shared."""
        twin = object.__new__(type(self))
        twin.__dict__.update(self.__dict__)
        twin._memory = self._memory.copy()
        return twin

    @property
    def hint(self) -> int:
        """The fallback's place on its path (a segment index; -1: not known, search it all)."""
        return int(self._memory[_HINT])

    @hint.setter
    def hint(self, value: int) -> None:
        self._memory[_HINT] = int(value)

    @property
    def _last_start(self) -> tuple[float, float, float, float, bool]:
        """The yaw rate and slip the last check started from (the model's, the low-grip
        model's) and whether they were carried from the decision before (else steady
        cornering)."""
        m = self._memory[_STARTED:_STARTED + 5].tolist()
        return m[0], m[1], m[2], m[3], m[4] != 0.0

    @property
    def speed(self) -> float:
        """The speed the kernel was built for (the car's constant speed target); a racing
        kernel's lowest level."""
        return self._lowest_speed

    @property
    def speed_range(self) -> tuple[float, float]:
        """The speeds the kernel holds safe (m/s): its lowest and top level."""
        return self.kernel.params.speed_range

    def reset(self, yaw_rate_slip: tuple[float, float] | None = None) -> None:
        """Forget where the car was: the fallback's place on its path, the yaw rate and slip
        each model carried from the last decision and the headings they expected (or start
        the next decision of both models from `yaw_rate_slip`, to replay a recorded one)."""
        m = self._memory
        m[:] = 0.0                  # (headings and the plan too: no action checked yet)
        m[_HINT] = m[_WAY_HINT] = -1
        if yaw_rate_slip is not None:
            r, b = map(float, yaw_rate_slip)
            m[_CARRIED:_CARRIED + 5] = r, b, r, b, 1.0
        m[_STARTED:_STARTED + 5] = m[_CARRIED:_CARRIED + 5]

    def _targets(self, action, speed: float) -> tuple[float, float, bool]:
        """(steering, speed target, usable) of an action: a fixed-speed kernel drives its
        own speed whatever the action says; a racing kernel's action is (steering, speed)
        (a bare steering angle holds the car's speed).  A non-finite steering angle is 0
        (a broken agent is just unsafe, never a crash of the loop); under a racing kernel a
        non-finite action is never let through."""
        if (type(action) is tuple and len(action) == 2) or (type(action) is np.ndarray and action.shape == (2,)):
            steer, target = float(action[0]), float(action[1])      # a racing action, without numpy's ~4 us
        elif isinstance(action, (float, int)) or np.ndim(action) == 0:
            steer, target = float(action), speed
        else:
            steer, target = (float(v) for v in np.asarray(action, dtype=np.float64).reshape(-1)[:2])
        if not self.racing:
            return (steer if math.isfinite(steer) else 0.0), self._lowest_speed, True
        ok = math.isfinite(steer) and math.isfinite(target)
        return (steer if ok else 0.0), (min(max(target, 0.0), MAX_SPEED) if ok else 0.0), ok

    def check(self, pose: tuple[float, float, float], speed: float, steering: float, action,
              yaw_rate: float | None = None) -> Decision:
        x, y, yaw = pose            # (numbers: the compiled call takes each as a float)
        if type(action) is float and not self.racing:          # the usual fixed-speed action, without a call
            steer, target, ok = (action if math.isfinite(action) else 0.0), self._lowest_speed, True
        else:
            steer, target, ok = self._targets(action, float(speed))
        if self._decide is None:
            self._decide = self._compiled_decide()
        gyro = _NO_GYRO if yaw_rate is None else yaw_rate
        try:
            applied, v, code = self._decide(*self._fixed, self._memory, x, y, yaw, speed, steering, gyro, steer,
                                            target, ok)
        except TypeError:
            for value in (x, y, yaw, speed, steering, gyro):
                float(value)        # not a number: float()'s own error says what was given
            raise
        return _decision(Decision, (applied, code != _SAFE, code >= _EMERGENCY, REASONS[code], v))

    def accepts(self, pose: tuple[float, float, float], speed: float, steering: float, actions,
                yaw_offsets=None):
        """Would the last `check` have let each action through (a non-finite action:
        never)?  A bool for one action, a bool array for an array of them (racing: rows of
        (steering, speed)).  The same state (the yaw rate and slip that check started
        from; the heading off by `yaw_offsets`, rad, per action, if given), and nothing
        about the supervisor changes: the next `check` starts from the prediction of the
        action that was driven, not from these.  One compiled call for all of them, and
        cheaper than `check` for a rejected action (no fallback is sought)."""
        ok, _ = self.predict(pose, speed, steering, actions, yaw_offsets)
        return ok

    def predict(self, pose: tuple[float, float, float], speed: float, steering: float, actions, yaw_offsets=None):
        """`accepts`, and for each action the model's state (x, y, steering, speed, yaw,
        yaw rate, slip: `shared.vehicle_model`'s order) one period after it, where it
        was let through (rows of the others are undefined): what the actor's predicted
        labels continue from."""
        x, y, yaw = (float(v) for v in pose)
        actions = np.asarray(actions, np.float64)
        one = actions.ndim == (1 if self.racing else 0)
        if self.racing:
            pairs = np.atleast_2d(actions)
            steers, targets = np.ascontiguousarray(pairs[:, 0]), np.clip(pairs[:, 1], 0.0, MAX_SPEED)
        else:
            steers = np.atleast_1d(actions)
            targets = np.full(len(steers), self.speed)
        offsets = np.zeros(len(steers)) if yaw_offsets is None else np.asarray(yaw_offsets, np.float64)
        firsts = np.empty((len(steers), STATE_SIZE))
        out = _accepts(self.kernel.lut, self._dist, self.track.resolution, self._frame, self._route, self.hint,
                       self._way, int(self._memory[_WAY_HINT]), self._p, self._p_low, x, y,
                       yaw, float(speed), float(steering), *self._last_start, steers, targets, offsets,
                       self.config.physics_dt, self._n, self._periods, self._integrator, self.racing,
                       self.config.braking_way, firsts)
        return (bool(out[0]), firsts[0]) if one else (out, firsts)

    def reference(self, pose: tuple[float, float, float], speed: float) -> tuple[float, float] | None:
        """The raceline's own action from `pose` at `speed`: pure pursuit on the raceline at
        its profile (steering rad, speed target m/s), as the fallback drives it first; None
        unless racing on a map with a raceline.  Nothing about the supervisor changes.  The
        actor's reference labels (vehicle/actor.py) ask `predict` about it."""
        if not self.racing or self.track.raceline_path is None:
            return None
        x, y, yaw = (float(v) for v in pose)
        steer, target, _ = _fallback(x, y, yaw, float(speed), self._route, self.hint, self._p)
        return float(steer), float(target)

    def progress_gain(self, pose: tuple[float, float, float], speed: float, steering: float, actions: np.ndarray,
                      seconds: float, heading_margin: float = 0.0) -> np.ndarray:
        """How much farther along the centerline (m) each action takes the car than pure
        pursuit's action does, in `seconds`, by the model: the action held one period,
        then pure pursuit (the fallback) for the rest, each rollout cut short where the
        car would leave the kernel, or would leave it were its heading `heading_margin`
        rad off (a line that skims the kernel's edge gains nothing from there on).  From
        the state the last `check` started from; nothing about the supervisor changes.
        The lap-time labels (vehicle/actor.py), for a fixed-speed kernel."""
        if self.racing:
            raise ValueError("progress_gain steers at one speed; a racing kernel's labels are not built yet")
        x, y, yaw = (float(v) for v in pose)
        cfg = self.config
        r, b, _, _, carried = self._last_start
        state = _start_state(self._p, x, y, yaw, float(speed), float(steering), r, b, carried)
        periods = max(0, int(round(seconds / cfg.horizon)) - 1)
        return _progress(self.kernel.lut, self.track.centerline, self.track.arc, self.hint, self._p, state,
                         np.asarray(actions, np.float64), self.speed, cfg.physics_dt, self._n, self._integrator,
                         LOOKAHEAD, periods, float(heading_margin))


def supervisor_for(track: Track, kernel_path: str | Path | None = None, speed: float = 2.0,
                   cache: str | Path | None = None, on_stage=None, race: bool = False) -> Supervisor:
    """The supervisor for `track`: under the kernel file `kernel_path` (checked against
    the track), or the map's kernel at `speed` (`race`: its default racing kernel), built
    and cached on first use."""
    from kernels.cache import kernel_for

    return Supervisor(kernel_for(track, kernel_path, speed, cache, on_stage=on_stage, race=race), track,
                      kernel_file=kernel_path)
