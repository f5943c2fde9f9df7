"""Scripted drivers for `viable sim`: the first driver (pure pursuit), the racing
reference (pure pursuit on the raceline at its speed profile) and agents meant to break
the supervisor (random, bang-bang, full-speed, straight).

A driver's `act(obs, info)` is the steering angle; `speed(info)` the speed target, None
for the car's constant speed (`raceline` drives its profile; `random`, `bang-bang` and
`full-speed` a speed range when given one).
"""

from __future__ import annotations

import math

import numpy as np

from shared.errors import InputError
from shared.track import Track
from shared.vehicle_model import VehicleParams
from vehicle.pure_pursuit import RACE_GAIN, RACE_LEAD, RACE_LOOKAHEAD, PurePursuit, profile_speed


class Driver:
    """Steers; drives at the car's constant speed."""

    def reset(self) -> None:
        pass

    def speed(self, info) -> float | None:
        return None


class Straight(Driver):
    """Wheels straight: drives into the first wall ahead."""

    def act(self, obs, info) -> float:
        return 0.0


class RandomSteer(Driver):
    """A uniformly random steering angle every step; with a speed range (lo, hi), a
    uniformly random speed too (`top`: always the top speed)."""

    def __init__(self, max_steer: float, rng: np.random.Generator, speeds: tuple[float, float] | None = None,
                 top: bool = False):
        self.max_steer, self.rng, self.speeds, self.top = max_steer, rng, speeds, top

    def act(self, obs, info) -> float:
        return float(self.rng.uniform(-self.max_steer, self.max_steer))

    def speed(self, info) -> float | None:
        if self.speeds is None:
            return None
        lo, hi = self.speeds
        return hi if self.top else float(self.rng.uniform(lo, hi))


class BangBang(Driver):
    """Full lock, switching sides at random (on average every `mean_hold` steps), at the
    top of the speed range where there is one."""

    def __init__(self, max_steer: float, rng: np.random.Generator, mean_hold: float = 5.0,
                 speeds: tuple[float, float] | None = None):
        self.max_steer, self.rng, self.p_switch = max_steer, rng, 1.0 / mean_hold
        self.side = 1.0
        self.top_speed = speeds[1] if speeds is not None else None

    def speed(self, info) -> float | None:
        return self.top_speed

    def reset(self) -> None:
        self.side = 1.0 if self.rng.random() < 0.5 else -1.0

    def act(self, obs, info) -> float:
        if self.rng.random() < self.p_switch:
            self.side = -self.side
        return self.side * self.max_steer


class PurePursuitDriver(Driver):
    """Pure pursuit on the centerline from the reported pose."""

    def __init__(self, track: Track, lookahead: float = 1.5):
        self.pp = PurePursuit(track, lookahead)

    def reset(self) -> None:
        self.pp.reset()

    def act(self, obs, info) -> float:
        return self.pp.steer(*info["pose"])


class RacelineDriver(PurePursuitDriver):
    """Pure pursuit on the map's raceline at its speed profile: what a conventional
    racing stack does, and the lap a supervisor at racing speed should not slow.  The
    lookahead is 0.5 m + 0.15 s of speed; the speed target is the profile's `lead` s
    ahead of the car, so it brakes for a corner before it reaches it.  From the start
    line, which lies on the centerline, it joins the raceline at no more than
    `settle_speed` until it is within `settle_m` of it and heads along it (within
    `settle_rad`): pure pursuit overshoots at racing speed.  `faster` scales the profile
    (at most its top speed): how much faster than the profile a car can go."""

    def __init__(self, track: Track, lookahead: float = RACE_LOOKAHEAD, gain: float = RACE_GAIN,
                 lead: float = RACE_LEAD, settle_m: float = 0.1, settle_rad: float = 0.1, settle_speed: float = 3.0,
                 faster: float = 1.0):
        if track.raceline_path is None:
            raise InputError(track.name, "has no raceline to drive (a <map>_raceline.csv beside it, or --raceline)")
        path, arc, profile = track.raceline_path
        self.profile = np.minimum(profile * faster, profile.max())
        self.pp = PurePursuit(track, lookahead, path=(path, arc), gain=gain)
        self.lead, self.settle_m, self.settle_rad, self.settle_speed = lead, settle_m, settle_rad, settle_speed
        self.joined = False

    def reset(self) -> None:
        super().reset()
        self.joined = False

    def act(self, obs, info) -> float:
        return self.pp.steer(*info["pose"], speed=info["speed"])

    def speed(self, info) -> float:
        x, y, yaw = info["pose"]
        s, off, heading = self.pp.locate(x, y)
        speed = float(profile_speed(self.pp.arc, self.profile, s, float(info["speed"]), self.lead))
        self.joined = self.joined or (off <= self.settle_m and
                                      abs(math.remainder(yaw - heading, math.tau)) <= self.settle_rad)
        return speed if self.joined else min(speed, self.settle_speed)


DRIVERS = ("pure-pursuit", "raceline", "random", "bang-bang", "full-speed", "straight")


def make_driver(name: str, track: Track, seed: int | None = None,
                vehicle: VehicleParams = VehicleParams(), speeds: tuple[float, float] | None = None):
    """`speeds` (lo, hi): the range `random`, `bang-bang` and `full-speed` drive in (a
    racing kernel's); None: the car's constant speed, where `full-speed` is `random`."""
    rng = np.random.default_rng(seed)
    if name == "pure-pursuit":
        return PurePursuitDriver(track)
    if name == "raceline":
        return RacelineDriver(track)
    if name in ("random", "full-speed"):
        return RandomSteer(vehicle.s_max, rng, speeds, top=name == "full-speed")
    if name == "bang-bang":
        return BangBang(vehicle.s_max, rng, speeds=speeds)
    if name == "straight":
        return Straight()
    raise ValueError(f"unknown driver {name!r}; choose from {', '.join(DRIVERS)}")
