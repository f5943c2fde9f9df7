"""The supervisor: every steering action the agent picks is checked against the viability
kernel before it reaches the car, and replaced when it is unsafe.

From the car's state now (pose, speed, steering angle) the shared vehicle model predicts
where the action takes the car over the planning period (0.1 s), and, with the second
check, over two periods holding it (0.2 s).  Every predicted state must be in the kernel.
Then, in this order:

1. the agent's action, if its prediction is safe ("safe");
2. else pure pursuit's action, if its prediction is safe ("pure-pursuit");
3. else the kernel mode closest to pure pursuit whose prediction is safe ("mode") — a
   state inside the kernel always has one in the discrete model; the paper applies pure
   pursuit unchecked, we do not;
4. if the car is already outside the kernel (a disturbance, a bad pose), or no mode is
   safe (the continuous car is not the discrete model), the best recovery mode: the one
   that gets back into the kernel soonest, else the one that stays clear of the walls
   longest; flagged as an emergency ("emergency", "no-safe-mode").

The whole decision is one compiled call (numpy and numba only, no torch): a few
microseconds when the agent's action is safe.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from kernels.check import check_start
from kernels.kernel import Kernel, MapInfo, contains
from shared.collision import collides_at, map_frame
from shared.errors import InputError
from shared.track import PROJECT_WINDOW, Track, project
from shared.vehicle_model import (INTEGRATORS, SLIP, STATE_SIZE, STEER, X, Y, YAW, YAW_RATE, VehicleParams, hold,
                                  steady_state)
from vehicle.pure_pursuit import LOOKAHEAD, pure_pursuit


@dataclass(frozen=True)
class SupervisorConfig:
    horizon: float = 0.1              # s: the prediction, one planning period
    second_check: bool = True         # also hold the action for a second period and check at 0.2 s
    physics_dt: float = 0.01          # s: the vehicle model's step (the simulator's)
    integrator: str = "rk4"
    lookahead: float = LOOKAHEAD      # m: the pure-pursuit fallback's
    recovery_periods: int = 10        # how far (in periods) an emergency looks for a way back

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {self.integrator!r}")
        ratio = self.horizon / self.physics_dt
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("horizon must be a whole multiple of physics_dt")
        if self.recovery_periods < 1:
            raise ValueError("recovery_periods must be >= 1")


@dataclass(frozen=True)
class Decision:
    action: float        # steering (rad) to apply
    intervened: bool     # True when the agent's action was replaced
    emergency: bool      # True when the car was outside the kernel, or nothing was safe
    reason: str          # "safe", "pure-pursuit", "mode", "emergency", "no-safe-mode"


REASONS = ("safe", "pure-pursuit", "mode", "emergency", "no-safe-mode")
_SAFE, _PURE_PURSUIT, _MODE, _EMERGENCY, _NO_SAFE_MODE = range(5)


@numba.njit(cache=True)
def _start_state(p, x, y, yaw, speed, steer, yaw_rate, slip, carried):
    """The model state a decision starts from: steady cornering, or the yaw rate and slip
    the last decision predicted."""
    state = steady_state(x, y, yaw, speed, steer, p)
    if carried:
        state[YAW_RATE], state[SLIP] = yaw_rate, slip
    return state


@numba.njit(cache=True)
def _safe_under(lut, state, target, speed, p, dt, n, periods, integrator, first):
    """Holding steering `target`, is the car in the kernel after each of `periods` periods?
    The state after the first period is left in `first`."""
    first[:] = state
    if periods < 1:
        return True
    hold(first, target, speed, p, dt, n, integrator)
    if not contains(lut, first[X], first[Y], first[YAW], first[STEER]):
        return False
    s = first.copy()
    for _ in range(periods - 1):
        hold(s, target, speed, p, dt, n, integrator)
        if not contains(lut, s[X], s[Y], s[YAW], s[STEER]):
            return False
    return True


@numba.njit(cache=True)
def _recovery_score(lut, dist, res, frame, state, target, speed, p, dt, n, periods, integrator):
    """Lower is better: the period at which holding `target` gets back into the kernel, or
    past `periods` less the periods it stays clear of walls."""
    s = state.copy()
    for k in range(periods):
        hold(s, target, speed, p, dt, n, integrator)
        if contains(lut, s[X], s[Y], s[YAW], s[STEER]):
            return k
        if collides_at(dist, res, frame, s[X], s[Y], s[YAW]):
            return 2 * periods - k
    return periods


@numba.njit(cache=True)
def _choose(lut, dist, res, frame, path, arc, hint, p, modes, state, action, speed_target,
            dt, n, periods, integrator, lookahead, recovery_periods, first):
    """(applied steering, reason code, pure pursuit's new hint) for the car in `state`;
    `first` is left holding the state one period after the applied steering."""
    x, y, yaw, steer = state[X], state[Y], state[YAW], state[STEER]
    inside = contains(lut, x, y, yaw, steer)
    if inside and _safe_under(lut, state, action, speed_target, p, dt, n, periods, integrator, first):
        return action, _SAFE, hint
    pp, hint = pure_pursuit(x, y, yaw, path, arc, hint, lookahead, p[3] + p[4], p[9])
    if inside and _safe_under(lut, state, pp, speed_target, p, dt, n, periods, integrator, first):
        return pp, _PURE_PURSUIT, hint
    order = np.argsort(np.abs(modes - pp), kind="mergesort")
    if inside:
        for j in order:
            if _safe_under(lut, state, modes[j], speed_target, p, dt, n, periods, integrator, first):
                return modes[j], _MODE, hint
    # emergency: the best way back
    best, best_score = pp, _recovery_score(lut, dist, res, frame, state, pp, speed_target, p, dt, n,
                                           recovery_periods, integrator)
    for j in order:
        score = _recovery_score(lut, dist, res, frame, state, modes[j], speed_target, p, dt, n, recovery_periods,
                                integrator)
        if score < best_score:
            best, best_score = modes[j], score
    first[:] = state
    hold(first, best, speed_target, p, dt, n, integrator)
    return best, (_EMERGENCY if not inside else _NO_SAFE_MODE), hint


@numba.njit(cache=True)
def _decide(lut, dist, res, frame, path, arc, hint, p, modes, x, y, yaw, speed, steer, yaw_rate, slip, carried,
            action, speed_target, dt, n, periods, integrator, lookahead, recovery_periods):
    """One whole decision: the model state now, the choice, and the yaw rate and slip the
    model expects one period later (for the next decision).  Returns (applied steering,
    reason code, hint, yaw rate, slip)."""
    state = _start_state(p, x, y, yaw, speed, steer, yaw_rate, slip, carried)
    hint = project(x, y, path, arc, hint, PROJECT_WINDOW)[1]     # pure pursuit's place, kept current
    first = np.empty_like(state)
    applied, code, hint = _choose(lut, dist, res, frame, path, arc, hint, p, modes, state, action, speed_target,
                                  dt, n, periods, integrator, lookahead, recovery_periods, first)
    return applied, code, hint, first[YAW_RATE], first[SLIP]


@numba.njit(cache=True)
def _accepts(lut, p, x, y, yaw, speed, steer, yaw_rate, slip, carried, actions, yaw_offsets, speed_target, dt, n,
             periods, integrator):
    """Per action: would `_decide` let it through from this state, the heading off by its
    `yaw_offsets` entry?  The decision's first branch alone."""
    out = np.zeros(actions.shape[0], dtype=np.bool_)
    first = np.empty(STATE_SIZE)
    for i in range(actions.shape[0]):
        h = yaw + yaw_offsets[i]
        if np.isfinite(actions[i]) and contains(lut, x, y, h, steer):
            state = _start_state(p, x, y, h, speed, steer, yaw_rate, slip, carried)
            out[i] = _safe_under(lut, state, actions[i], speed_target, p, dt, n, periods, integrator, first)
    return out


@numba.njit(cache=True)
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
    """Checks the agent's steering against a kernel; see the module docstring.

    `check` is the only call on the control loop that drives the car; `accepts` asks
    about an action without driving it (the learner's supervisor labels); `reset` forgets
    pure pursuit's place on the centerline (call it when the car is put somewhere else).
    A kernel for another map, vehicle or model step, or with no safe start state, is
    refused here, before a car drives under it; `kernel_file` names it in the error.
    `start_state=False` skips the start check, for a track whose reference path is not
    one a car starts on (a test's deliberately bad path).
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
        self._modes = kernel.mode_angles().astype(np.float64)
        self._n = int(round(config.horizon / config.physics_dt))
        self._periods = 2 if config.second_check else 1
        self._integrator = INTEGRATORS[config.integrator]
        self._frame = map_frame(track, vehicle.length / 2, vehicle.width / 2)
        self._dist = track.distance
        self.reset()

    @property
    def speed(self) -> float:
        """The speed the kernel was built for (the car's constant speed target)."""
        return self.kernel.params.speed

    def reset(self) -> None:
        """Forget where the car was: pure pursuit's place on the centerline, and the yaw
        rate and slip carried from the last decision."""
        self.hint = -1
        self._carried = (0.0, 0.0, False)
        self._last_start = self._carried

    def check(self, pose: tuple[float, float, float], speed: float, steering: float, action: float) -> Decision:
        x, y, yaw = (float(v) for v in pose)
        action = float(action)
        if not np.isfinite(action):
            action = 0.0               # a broken agent is just unsafe, never a crash of the loop
        # A localiser reports pose, speed and steering but not yaw rate or slip: those come
        # from the last decision's prediction (exact when the car is the model), or, after a
        # reset, the values of steady cornering.
        cfg = self.config
        self._last_start = self._carried
        applied, code, self.hint, r, b = _decide(
            self.kernel.lut, self._dist, self.track.resolution, self._frame, self.track.centerline, self.track.arc,
            self.hint, self._p, self._modes, x, y, yaw, float(speed), float(steering), *self._carried, action,
            self.speed, cfg.physics_dt, self._n, self._periods, self._integrator, cfg.lookahead, cfg.recovery_periods)
        self._carried = (r, b, True)
        return Decision(action=float(applied), intervened=code != _SAFE, emergency=code >= _EMERGENCY,
                        reason=REASONS[code])

    def accepts(self, pose: tuple[float, float, float], speed: float, steering: float, actions,
                yaw_offsets=None):
        """Would the last `check` have let each action through (a non-finite action:
        never)?  A bool for one action, a bool array for an array of them.  The same
        state (the yaw rate and slip that check started from; the heading off by
        `yaw_offsets`, rad, per action, if given), and nothing about the supervisor changes: the next `check` starts from the prediction of the action
        that was driven, not from these.  One compiled call for all of them, and cheaper
        than `check` for a rejected action (no fallback is sought)."""
        x, y, yaw = (float(v) for v in pose)
        one = np.ndim(actions) == 0
        actions = np.atleast_1d(np.asarray(actions, np.float64))
        offsets = np.zeros(len(actions)) if yaw_offsets is None else np.asarray(yaw_offsets, np.float64)
        cfg = self.config
        out = _accepts(self.kernel.lut, self._p, x, y, yaw, float(speed), float(steering), *self._last_start,
                       actions, offsets, self.speed, cfg.physics_dt, self._n, self._periods, self._integrator)
        return bool(out[0]) if one else out

    def progress_gain(self, pose: tuple[float, float, float], speed: float, steering: float, actions: np.ndarray,
                      seconds: float, heading_margin: float = 0.0) -> np.ndarray:
        """How much farther along the centerline (m) each action takes the car than pure
        pursuit's action does, in `seconds`, by the model: the action held one period,
        then pure pursuit (the fallback) for the rest, each rollout cut short where the
        car would leave the kernel, or would leave it were its heading `heading_margin`
        rad off (a line that skims the kernel's edge gains nothing from there on).  From
        the state the last `check` started from; nothing about the supervisor changes.
        The lap-time labels (vehicle/actor.py)."""
        x, y, yaw = (float(v) for v in pose)
        cfg = self.config
        state = _start_state(self._p, x, y, yaw, float(speed), float(steering), *self._last_start)
        periods = max(0, int(round(seconds / cfg.horizon)) - 1)
        return _progress(self.kernel.lut, self.track.centerline, self.track.arc, self.hint, self._p, state,
                         np.asarray(actions, np.float64), self.speed, cfg.physics_dt, self._n, self._integrator,
                         cfg.lookahead, periods, float(heading_margin))


def supervisor_for(track: Track, kernel_path: str | Path | None = None, speed: float = 2.0,
                   cache: str | Path | None = None, on_stage=None) -> Supervisor:
    """The supervisor for `track`: under the kernel file `kernel_path` (checked against
    the track), or the map's kernel at `speed`, built and cached on first use."""
    from kernels.cache import kernel_for

    return Supervisor(kernel_for(track, kernel_path, speed, cache, on_stage=on_stage), track,
                      kernel_file=kernel_path)
