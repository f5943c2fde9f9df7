"""The actor node's loop on a platform that holds the car (the real car's watchdog):
no action, no experience, speed 0 while held; and the car and the learner take one
recipe table."""

from __future__ import annotations

import threading
from dataclasses import asdict

import pytest

from fakes import LookaheadSupervisor, constant_policy
from shared.keys import CarKeys
from shared.zenoh_session import make_config, session
from vehicle.actor import Actor, ActorConfig
from vehicle.actor_loop import LoopConfig
from vehicle.actor_node import ActorNodeConfig, run_node
from vehicle.sim import SimCar
from vehicle.sim.platform import SimPlatform


class HeldAt:
    """The simulated car, held (info["stop"]) on the iterations in `held`; a held car
    does not move.  Records every drive command."""

    def __init__(self, platform: SimPlatform, held: set[int]):
        self.platform, self.held, self.i, self.commands = platform, held, 0, []

    def sensors(self):
        s = self.platform.sensors()
        s.info["stop"] = "stale-scan: 0.3 s" if self.i in self.held else None
        return s

    def drive(self, steering, speed):
        self.commands.append((self.i in self.held, speed))
        if self.i not in self.held:
            self.platform.drive(steering, speed)
        self.i += 1


def test_a_held_car_is_driven_at_speed_0_and_records_nothing(ring, tmp_path):
    actor = Actor(constant_policy(0.0), LookaheadSupervisor(ring), None, ActorConfig(exploration_noise=0.0))
    platform = HeldAt(SimPlatform(SimCar(ring), seed=0), held={5, 6, 7})
    endpoint = f"unixsock-stream/{tmp_path}/z.sock"
    config = ActorNodeConfig(LoopConfig(period_s=0.001, steps=20), spool_dir=str(tmp_path / "spool"),
                             fetch_timeout_s=0.1, drain_timeout_s=0.1)
    with session(make_config("peer", listen=[endpoint])) as s:
        result = run_node(platform, actor, s, CarKeys("t", "car1"), config, threading.Event())
    assert result["steps"] == 20 and result["held_steps"] == 3
    assert result["held_by_reason"] == {"stale-scan": 3}
    assert [speed for held, speed in platform.commands if held] == [0.0, 0.0, 0.0]
    assert all(speed == 2.0 for held, speed in platform.commands if not held)
    assert result["crashes"] == 0, result
    # the hold ends the episode: the step before it is never closed by the step after
    assert result["transitions_produced"] == 20 - 2


@pytest.mark.parametrize("recipe", ["fast", "paper"])
def test_the_car_and_the_trainer_build_one_recipe(recipe, ring):
    """`viable actor --recipe R` and `viable train --recipe R` give the car the same settings."""
    from learner.config import TrainConfig
    from shared.recipes import RECIPES

    trained = TrainConfig.from_recipe(recipe, seed=3).actor_for(ring)
    car = ActorConfig.from_recipe(recipe, seed=trained.seed, track_length=ring.length)
    assert car == trained
    assert {k: getattr(car, k) for k in RECIPES[recipe].actor} == RECIPES[recipe].actor


def test_a_recipe_change_is_refused_by_name():
    with pytest.raises(TypeError, match="no_such_field"):
        ActorConfig.from_recipe("fast", no_such_field=1)
    with pytest.raises(ValueError, match="choose from"):
        ActorConfig.from_recipe("slow")
