"""`SupervisedEnv`: the supervisor on every action, with the paper's reformulation, as a
plain `gymnasium.Wrapper` (docs/gymnasium.md).

    env = gymnasium.make("viable/F1TenthSupervised-v0", map="M.yaml")   # the map's default kernel

Each step the supervisor checks the agent's steering (under a racing kernel, its steering
and speed) from the car's state (the pose,
speed and steering angle in the last `info`, as our actor reads them from the sensors).
An action it lets through is driven and rewarded as the `reward` option says.  An action
it replaces earns `intervention_reward` (-1) with `terminated=True`: that is the outcome
of the *agent's* action, the one an off-the-shelf algorithm stores with it, while the car
drives on under the supervisor's action.  The next `reset()` then continues from where
the car is (no teleport, as on the real car); a seeded reset, a reset with a pose, or a
car that crashed all the same, starts at the start pose.

Rewards (`reward=`):
- "supervised" (the paper): 0 a step; the only signal is the -1 of an intervention.
- "conventional": the bare env's (progress / track length, +1 a lap, -1 on a crash).
- "racing": the metres of progress along the track this step.
A crash (the car is not the supervisor's model, so it is rare, not impossible) is -1 and
terminal in all three.

`info` adds: agent_action (what the agent asked, clipped to the action space),
applied_action (what the car drove), intervened, emergency, reason (the supervisor's:
"safe", "pure-pursuit", "mode", "emergency", "no-safe-mode").
"""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np

from shared.errors import InputError
from shared.track import Track, TrackSource
from shared.vehicle_model import MAX_SPEED
from vehicle.sim.gym_env import F1TenthEnv, steering_of
from vehicle.supervisor import Supervisor, supervisor_for

REWARDS = ("supervised", "conventional", "racing")


class SupervisedEnv(gymnasium.Wrapper):
    """Wraps an env whose `info` has pose, speed, steering and collision (and progress_m
    for the racing reward) in `supervisor`; see the module docstring.  `interventions`
    and `collisions` count them over the wrapper's life."""

    def __init__(self, env: gymnasium.Env, supervisor: Supervisor, reward: str = "supervised",
                 intervention_reward: float = -1.0):
        super().__init__(env)
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        if supervisor.racing != (getattr(env.unwrapped, "speeds", None) is not None):
            raise ValueError("a racing kernel's supervisor needs an env with a speed action (speeds=...), "
                             "a fixed-speed one an env without")
        self.supervisor, self.reward_mode, self.intervention_reward = supervisor, reward, float(intervention_reward)
        self._low = float(np.asarray(env.action_space.low).reshape(-1)[0])
        self._high = float(np.asarray(env.action_space.high).reshape(-1)[0])
        self._state: dict | None = None          # the last info: where the car is now
        self.interventions = self.collisions = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        restart = self._state is None or seed is not None or "pose" in options or self._state.get("collision", False)
        if not restart:
            options["continue"] = True
        obs, info = self.env.reset(seed=seed, options=options)
        if info.get("reset") != "continued":
            self.supervisor.reset()              # the car was put somewhere: forget where it was
        self._state = info
        return obs, info

    def step(self, action):
        s = self._state
        if s is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        racing = self.supervisor.racing
        agent = steering_of(action, self._low, self._high)
        if racing:                  # (steering, speed): the supervisor governs both
            agent = (agent, self.env.unwrapped.speed_of(action))
        steer, intervened, emergency, reason, speed = self.supervisor.check(s["pose"], s["speed"], s["steering"],
                                                                            agent, s.get("yaw_rate"))
        applied = (steer, speed) if racing else steer
        # an action let through goes on as the agent gave it (the env reads it as the supervisor did)
        obs, reward, terminated, truncated, info = self.env.step(
            np.array(applied if racing else (steer,)) if intervened else action)
        collision = info["collision"]
        if self.reward_mode == "supervised":
            reward = 0.0
        elif self.reward_mode == "racing":
            reward = info["progress_m"] - s["progress_m"]
        if collision:               # (the supervisor's model is not the car: rare, not never)
            reward = -1.0
            self.collisions += 1
        if intervened:
            reward, terminated = self.intervention_reward, True
            self.interventions += 1
        self._state = info
        info = dict(info, agent_action=agent, applied_action=applied, intervened=intervened, emergency=emergency,
                    reason=reason)
        return obs, float(reward), bool(terminated), bool(truncated), info


def make_supervised_env(map: str | Path | Track | None = None, kernel: str | Path | None = None,
                        reward: str = "supervised", speed: float = 2.0, cache: str | Path | None = None,
                        **env_kwargs) -> SupervisedEnv:
    """`SupervisedEnv(F1TenthEnv(map, ...))` under the kernel file `kernel`, or the map's
    default kernel at `speed`, built and cached on first use as `viable train` does
    (kernels/cache.py).  A racing kernel (`viable kernel build --race`) makes the action
    (steering, speed) over its speed range.  The registered `viable/F1TenthSupervised-v0`."""
    if not 0 < speed <= MAX_SPEED:
        raise InputError("speed", f"must be in (0, {MAX_SPEED:g}] m/s, got {speed!r}")
    track = map if isinstance(map, Track) else TrackSource(map, env_kwargs.pop("centerline", None),
                                                           env_kwargs.pop("raceline", None)).load()
    supervisor = supervisor_for(track, kernel, speed=speed, cache=cache)
    if supervisor.racing:       # the kernel's speed range is the agent's second action
        env = F1TenthEnv(track, speed=supervisor.speed, speeds=supervisor.speed_range, **env_kwargs)
        return SupervisedEnv(env, supervisor, reward=reward)
    env = F1TenthEnv(track, speed=speed, **env_kwargs)
    if abs(supervisor.speed - speed) > 1e-9:
        raise InputError(kernel, f"the kernel was built for {supervisor.speed:g} m/s, the car drives at "
                                 f"{speed:g} m/s; give speed={supervisor.speed:g} or another kernel")
    return SupervisedEnv(env, supervisor, reward=reward)
