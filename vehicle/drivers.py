"""Scripted drivers for `viable sim`: the first driver (pure pursuit) and agents meant
to break the supervisor (random, bang-bang, straight)."""

from __future__ import annotations

import numpy as np

from shared.track import Track
from shared.vehicle_model import VehicleParams
from vehicle.pure_pursuit import PurePursuit


class Straight:
    """Wheels straight: drives into the first wall ahead."""

    def reset(self) -> None:
        pass

    def act(self, obs, info) -> float:
        return 0.0


class RandomSteer:
    """A uniformly random steering angle every step."""

    def __init__(self, max_steer: float, rng: np.random.Generator):
        self.max_steer, self.rng = max_steer, rng

    def reset(self) -> None:
        pass

    def act(self, obs, info) -> float:
        return float(self.rng.uniform(-self.max_steer, self.max_steer))


class BangBang:
    """Full lock, switching sides at random (on average every `mean_hold` steps)."""

    def __init__(self, max_steer: float, rng: np.random.Generator, mean_hold: float = 5.0):
        self.max_steer, self.rng, self.p_switch = max_steer, rng, 1.0 / mean_hold
        self.side = 1.0

    def reset(self) -> None:
        self.side = 1.0 if self.rng.random() < 0.5 else -1.0

    def act(self, obs, info) -> float:
        if self.rng.random() < self.p_switch:
            self.side = -self.side
        return self.side * self.max_steer


class PurePursuitDriver:
    """Pure pursuit on the centerline from the reported pose."""

    def __init__(self, track: Track, lookahead: float = 1.5):
        self.pp = PurePursuit(track, lookahead)

    def reset(self) -> None:
        self.pp.reset()

    def act(self, obs, info) -> float:
        return self.pp.steer(*info["pose"])


DRIVERS = ("pure-pursuit", "random", "bang-bang", "straight")


def make_driver(name: str, track: Track, seed: int | None = None,
                vehicle: VehicleParams = VehicleParams()):
    rng = np.random.default_rng(seed)
    if name == "pure-pursuit":
        return PurePursuitDriver(track)
    if name == "random":
        return RandomSteer(vehicle.s_max, rng)
    if name == "bang-bang":
        return BangBang(vehicle.s_max, rng)
    if name == "straight":
        return Straight()
    raise ValueError(f"unknown driver {name!r}; choose from {', '.join(DRIVERS)}")
