"""The simulated car as a `gymnasium.Env` (the `gym` extra), for off-the-shelf RL libraries.

    env = gymnasium.make("viable/F1Tenth-v0", map="M.yaml")     # registered by `import viable`

One step is `SimPlatform.step`, the same call the actor loop drives through: the
steering held for 0.1 s of the vehicle model at the fixed speed, then the scan, the
collision test and the lap count.  The observation is our agent's (20 beams over 4.7
rad, / 10 m, in [0, 1]); the action is the steering angle in rad, within our actor's
range (±0.4).  The reward is the conventional one (progress / track length, +1 a lap, -1
on a crash); `terminated` means the car hit a wall; `truncated` only comes from a
`max_episode_steps` given to `gymnasium.make` (no time limit otherwise: a good policy
never ends an episode).  `info` is the simulator's: pose (as localised), yaw_rate (as a gyro
reads it, as old as the pose), true_pose, speed, steering, progress_m, laps, lap_completed,
lap_time_s, collision, time_s, step, plus `reset` after a reset.

`reset(seed=...)` reseeds everything random (the LiDAR noise, any pose noise), so a seed
gives the same episode every time; `options` takes pose=(x, y, yaw), speed, steering,
or continue=True: keep the car where it is (what `SupervisedEnv` asks after an
intervention; a car that crashed is put back at the start anyway).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces

from shared.errors import InputError
from shared.observation import OBS_BEAMS
from shared.policy import ACTION_SCALE
from shared.track import Track, TrackSource
from shared.vehicle_model import MAX_SPEED
from vehicle.sim.car import SimCar, SimConfig
from vehicle.sim.platform import SimPlatform
from vehicle.sim.top_view import TopView


def steering_of(action, low: float, high: float) -> float:
    """The steering angle in an action (an array of one, or a number), clipped to
    [low, high]; NaN reads as straight on, as in the simulator."""
    if type(action) is np.ndarray and action.size == 1:      # the usual case, in a tenth of a µs
        steer = action.item()
    else:
        steer = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
    if steer != steer:
        return 0.0
    return low if steer < low else (high if steer > high else float(steer))


class F1TenthEnv(gymnasium.Env):
    """The bare simulated car: no supervisor (see vehicle/sim/supervised_env.py).

    `map` is a map_server YAML (its centerline beside it, or `centerline=` / `raceline=`),
    a loaded `Track`, or None for the built-in track; a missing or malformed file is an
    `InputError` naming it.  `sim` changes the simulator's settings (a `SimConfig` or a
    dict of its fields: noise, friction, integrator...)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, map: str | Path | Track | None = None, centerline: str | Path | None = None,
                 raceline: str | Path | None = None, speed: float = 2.0, sim: SimConfig | dict | None = None,
                 render_mode: str | None = None, speeds: tuple[float, float] | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, "
                             f"got {render_mode!r}")
        if not 0 < speed <= MAX_SPEED:
            raise InputError("speed", f"must be in (0, {MAX_SPEED:g}] m/s, got {speed!r}")
        if speeds is not None:
            lo, hi = (float(v) for v in speeds)
            if not 0 <= lo < hi <= MAX_SPEED:
                raise InputError("speeds", f"must be (low, high) m/s with 0 <= low < high <= {MAX_SPEED:g}, "
                                           f"got {speeds!r}")
            speed = max(lo, min(speed, hi))
        self.track = map if isinstance(map, Track) else TrackSource(map, centerline, raceline).load()
        config = sim if isinstance(sim, SimConfig) else SimConfig(**(sim or {}))
        config = replace(config, speed=float(speed), max_steps=0)    # time limits are TimeLimit's job
        self.car = SimCar(self.track, config)
        self.platform = SimPlatform(self.car, seed=0)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1 / config.agent_dt)}
        self.observation_space = spaces.Box(0.0, 1.0, (OBS_BEAMS,), np.float32)
        self.speeds = None if speeds is None else (lo, hi)
        if speeds is None:
            self.action_space = spaces.Box(-ACTION_SCALE, ACTION_SCALE, (1,), np.float32)
        else:       # racing: the speed target is the second action
            self.action_space = spaces.Box(np.array([-ACTION_SCALE, lo], np.float32),
                                           np.array([ACTION_SCALE, hi], np.float32), dtype=np.float32)
        self._info: dict | None = None            # the last step's or reset's
        self._view: TopView | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.car.rng = self.np_random          # one generator for everything random, seeded by `seed`
        options = dict(options or {})
        if options.pop("continue", False) and self._info is not None and not self.car.collided:
            self._info = {**self._info, "reset": "continued"}          # no time passes, nothing moves
            return self.platform.sensors().observation(), dict(self._info)
        sensors = self.platform.reset(options=options)
        self._info = {**sensors.info, "reset": "pose" if "pose" in options else "start"}
        return sensors.observation(), dict(self._info)

    def step(self, action):
        out = self.platform.step(steering_of(action, -ACTION_SCALE, ACTION_SCALE), self.speed_of(action))
        self._info = out[4]
        return out

    def speed_of(self, action) -> float | None:
        """The speed target of a racing action (its second entry, at most the top of
        `speeds`; NaN: the lowest), or None: the fixed speed.  Below the space's low end,
        down to 0, passes: that is a stop, what a supervisor's hardest braking commands
        through this step."""
        if self.speeds is None:
            return None
        speed = float(np.asarray(action, dtype=np.float64).reshape(-1)[1])
        lo, hi = self.speeds
        return min(hi, max(0.0, speed)) if speed == speed else lo

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._view is None:
            self._view = TopView(self.track)
        lidar, v = self.car.lidar, self.car.vehicle
        return self._view.frame(self.car.true_pose(), self.car.scan, lidar.angle_min, lidar.angle_increment,
                                lidar.max_range, v.length / 2, v.width / 2)
