"""The simulated F1Tenth car with a Gymnasium-style API (no gymnasium needed).

One `step` is one agent step (0.1 s): the steering action is held for 10 physics steps
of the shared vehicle model at a constant speed target, the footprint tested against the
map after every one of them, then the LiDAR scans and progress along the centerline is
updated.  A crash ends the step at the physics step that hit, so the car is reported at
the wall (at most one physics step, speed x 0.01 s, inside it) and a car moving 0.8 m
per agent step at 8 m/s cannot pass a corner between two tests.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from shared.observation import beam_indices, observe
from shared.track import LapCounter, Track
from shared.vehicle_model import (INTEGRATORS, SPEED, STATE_SIZE, STEER, X, Y, YAW, YAW_RATE, VehicleParams,
                                  advance_until_contact, initial_state)
from shared.collision import collides_at, map_frame
from shared.lidar import Lidar, step_grid


# The fault knobs' ranges: a localiser a second late, or a servo a second behind, is
# broken rather than slow (and the history either keeps is bounded).
MAX_POSE_LATENCY = 1.0            # s
MAX_STEER_DELAY = 100             # physics steps


@dataclass(frozen=True)
class SimConfig:
    """How the simulated car and its sensors behave.  Noise and friction knobs exist to
    test the supervisor against a car that is not the model it predicts with."""

    speed: float = 2.0            # m/s, the constant speed target
    physics_dt: float = 0.01      # s
    agent_dt: float = 0.1         # s, the planner period
    integrator: str = "rk4"       # or "euler"
    steer_delay: int = 0          # physics steps between command and steering servo (the gym's: 2)
    lidar_beams: int = 1080
    lidar_fov: float = 4.7        # rad
    lidar_range: float = 30.0     # m
    lidar_noise: float = 0.01     # m, Gaussian
    pose_noise: float = 0.0       # m, Gaussian on the reported position
    heading_noise: float = 0.0    # rad, Gaussian on the reported heading
    pose_latency: float = 0.0     # s: the reported pose is the true one this long ago (between two physics
                                  # steps: interpolated)
    yaw_rate_noise: float = 0.0   # rad/s, Gaussian on the reported yaw rate (a gyro's; as old as the pose)
    friction_scale: float = 1.0   # the car's mu relative to the model's
    max_steps: int = 0            # truncate an episode after this many steps (0: never)

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {self.integrator!r}")
        ratio = self.agent_dt / self.physics_dt
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("agent_dt must be a whole multiple of physics_dt")
        if not (isinstance(self.steer_delay, numbers.Integral) and not isinstance(self.steer_delay, bool)
                and 0 <= self.steer_delay <= MAX_STEER_DELAY):
            raise ValueError(f"steer_delay must be a whole number of physics steps in [0, {MAX_STEER_DELAY}], "
                             f"got {self.steer_delay!r}")
        if not (math.isfinite(self.pose_latency) and 0 <= self.pose_latency <= MAX_POSE_LATENCY):
            raise ValueError(f"pose_latency must be in [0, {MAX_POSE_LATENCY:g}] s, got {self.pose_latency!r}")
        if not (math.isfinite(self.yaw_rate_noise) and self.yaw_rate_noise >= 0):
            raise ValueError(f"yaw_rate_noise must be a finite number >= 0, got {self.yaw_rate_noise!r}")

    @property
    def substeps(self) -> int:
        return int(round(self.agent_dt / self.physics_dt))

    @property
    def pose_latency_steps(self) -> int:
        """The physics steps of true poses to keep for the latency: it rounded up."""
        return math.ceil(self._latency_in_steps)

    @property
    def pose_latency_weight(self) -> float:
        """The weight of the oldest pose kept, against the next one, in the reported pose: 1
        for a latency of whole physics steps, 0.5 for 25 ms at 0.01 s steps."""
        steps = self._latency_in_steps
        return 1.0 if steps == math.ceil(steps) else steps - math.floor(steps)

    @property
    def _latency_in_steps(self) -> float:
        return round(self.pose_latency / self.physics_dt, 9)      # (0.1 / 0.01 is 10, not 10.000000000000002)


class SimCar:
    """reset(seed=, options=) -> (obs, info); step(steering) -> obs, reward, terminated,
    truncated, info.

    The reward is the conventional one (progress / track length, +1 per lap, -1 on a
    crash); supervised training ignores it.  `info["pose"]` is what a localiser would
    report (`pose_latency` old, with pose noise); `info["true_pose"]` is the ground truth.
    `info["yaw_rate"]` is what a gyro would report, as old as the pose.
    """

    def __init__(self, track: Track, config: SimConfig = SimConfig(),
                 vehicle: VehicleParams = VehicleParams()):
        self.track, self.config, self.vehicle = track, config, vehicle
        self.params = vehicle.replace(mu=vehicle.mu * config.friction_scale).array()
        self.lidar = Lidar(config.lidar_beams, config.lidar_fov, config.lidar_range, config.lidar_noise)
        self._obs_idx = beam_indices(self.lidar.angle_min, self.lidar.angle_increment, config.lidar_beams)
        self._integrator = INTEGRATORS[config.integrator]
        self._dist = track.distance
        self.grid = step_grid(track.free)
        self._frame = map_frame(track, vehicle.length / 2, vehicle.width / 2)
        self._trace = np.empty((config.substeps, STATE_SIZE))
        self.laps = LapCounter(track.length)
        self.rng = np.random.default_rng()
        self.state = initial_state(*track.start_pose(), speed=config.speed)
        self.scan = np.zeros(config.lidar_beams, dtype=np.float32)

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Place the car at the start pose, or at options["pose"] = (x, y, yaw), moving at
        options.get("speed", config.speed) with options.get("steering", 0)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        options = options or {}
        x, y, yaw = options.get("pose", self.track.start_pose())
        self.state = initial_state(x, y, yaw, speed=options.get("speed", self.config.speed),
                                   steer=options.get("steering", 0.0))
        self._pending = np.full(self.config.steer_delay, self.state[STEER])
        # true poses and yaw rates of the last pose_latency_steps + 1 physics steps, oldest
        # first (before the reset the car is taken to have been where it starts)
        self._poses = np.tile([x, y, yaw, 0.0], (self.config.pose_latency_steps + 1, 1)).astype(np.float64)
        self._late = self._late_sample()
        self.steps = 0
        self.time = self._lap_start = 0.0
        self._hint = -1
        self.laps.reset(self._progress())
        self._last_total = 0.0
        self.collided = bool(collides_at(self._dist, self.track.resolution, self._frame, *self.true_pose()))
        return self._sense(), self._info(lap=False, lap_time=None)

    def step(self, action, speed: float | None = None):
        """One agent step steering `action`; `speed` overrides the constant speed
        target for this step (the ROS 2 fake car drives at the commanded speed)."""
        steer = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        if not math.isfinite(steer):
            steer = 0.0
        cfg = self.config
        speed = cfg.speed if speed is None or not math.isfinite(speed) else float(speed)
        targets = np.concatenate([self._pending, np.full(cfg.substeps, steer)])
        self._pending = targets[cfg.substeps:]
        hit = advance_until_contact(self.state, targets[:cfg.substeps], speed, self.params, cfg.physics_dt,
                                    self._integrator, self._dist, self.track.resolution, self._frame, self._trace)
        if cfg.pose_latency_steps:
            ran = self._trace[:cfg.substeps if hit < 0 else hit + 1]
            self._poses = np.concatenate([self._poses, ran[:, [X, Y, YAW, YAW_RATE]]])[-len(self._poses):]
            self._late = self._late_sample()
        self.steps += 1
        self.time += cfg.agent_dt

        lap = self.laps.update(self._progress())
        lap_time = None
        if lap:
            lap_time = self.time - self._lap_start
            self._lap_start = self.time
        self.collided = hit >= 0
        obs = self._sense()
        reward = (-1.0 if self.collided else self._reward_progress()) + (1.0 if lap else 0.0)
        truncated = bool(cfg.max_steps and self.steps >= cfg.max_steps)
        return obs, reward, self.collided, truncated, self._info(lap, lap_time)

    # ------------------------------------------------------------- internals
    def map_pose(self):
        """The pose in the map's frame (what the LiDAR and the collision test take)."""
        mx, my = self.track.world_to_map(self.state[X], self.state[Y])
        return float(mx), float(my), float(self.state[YAW] - self.track.origin[2])

    def _progress(self) -> float:
        s, self._hint = self.track.progress(self.state[X], self.state[Y], self._hint)
        return s

    def _reward_progress(self) -> float:
        r = (self.laps.total - self._last_total) / self.track.length
        self._last_total = self.laps.total
        return r

    def _sense(self) -> np.ndarray:
        mx, my, myaw = self.map_pose()
        self.scan = self.lidar.scan(self.grid, self.track.resolution, mx, my, myaw, self.rng)
        return observe(self.scan, self._obs_idx)

    def true_pose(self) -> tuple[float, float, float]:
        return float(self.state[X]), float(self.state[Y]), float(self.state[YAW])

    def _late_sample(self) -> tuple[float, float, float, float]:
        """The true (x, y, yaw, yaw rate) `pose_latency` ago, taken once each time the kept
        poses move on: the oldest pose kept, or for a latency between physics steps, a
        blend of it and the next one."""
        w = self.config.pose_latency_weight
        old = self._poses[0]
        if w == 1.0:
            return float(old[0]), float(old[1]), float(old[2]), float(old[3])
        new = self._poses[1]
        turn = math.remainder(new[2] - old[2], math.tau)
        return (float(w * old[0] + (1 - w) * new[0]), float(w * old[1] + (1 - w) * new[1]),
                float(old[2] + (1 - w) * turn), float(w * old[3] + (1 - w) * new[3]))

    def measured_pose(self) -> tuple[float, float, float]:
        cfg = self.config
        x, y, yaw = self._late[:3] if cfg.pose_latency_steps else self.true_pose()
        if cfg.pose_noise > 0:
            x, y = x + self.rng.normal(0, cfg.pose_noise), y + self.rng.normal(0, cfg.pose_noise)
        if cfg.heading_noise > 0:
            yaw += self.rng.normal(0, cfg.heading_noise)
        return x, y, yaw

    def measured_yaw_rate(self) -> float:
        cfg = self.config
        r = self._late[3] if cfg.pose_latency_steps else float(self.state[YAW_RATE])
        return r + self.rng.normal(0, cfg.yaw_rate_noise) if cfg.yaw_rate_noise > 0 else r

    def _info(self, lap: bool, lap_time: float | None) -> dict:
        return {"pose": self.measured_pose(), "yaw_rate": self.measured_yaw_rate(), "true_pose": self.true_pose(),
                "speed": float(self.state[SPEED]),
                "steering": float(self.state[STEER]), "progress_m": self.laps.total, "laps": self.laps.laps,
                "lap_completed": lap, "lap_time_s": lap_time, "collision": self.collided, "time_s": self.time,
                "step": self.steps}
