"""The car's compute per control step: one `Actor.step` (observation, numpy policy,
exploration, the supervisor's check, and the recipe's supervisor labels), per recipe.

    python benchmarks/actor_step.py [--map M.yaml] [--steps N]
    python benchmarks/actor_step.py --race --map M.yaml     # the racing recipe, on a map with a raceline

The simulated car drives the built-in track (or --map) under the supervisor with an
untrained policy (straight ahead plus exploration: the supervisor does much of the
steering, as early in training; racing: the middle of the speed range); each `step`
call is timed with perf_counter.  Prints one JSON object: per recipe, the median and
99th percentile in ms, and the supervisor rows per step (one `check` is a row, a batch
of n candidates n).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from shared.builtin_track import builtin_track
from shared.policy import NumpyPolicy
from shared.recipes import RACING, RECIPES
from shared.track import load_track
from vehicle.actor import Actor, ActorConfig
from vehicle.actor_node import untrained_policy
from vehicle.sim.car import SimCar
from vehicle.sim.platform import SimPlatform
from vehicle.supervisor import supervisor_for

CASES = {"paper": ("paper", {}),
         "fast without lap-time or margin labels": ("fast", {"progress_labels": 0.0, "label_margin": 0.0}),
         "fast without lap-time labels": ("fast", {"progress_labels": 0.0}),
         "fast": ("fast", {})}
RACE_CASES = {"race without references": ("race", {"reference_labels": False}),
              "race at the profile's speed alone": ("race", {"reference_faster": 0, "reference_slower": 0}),
              "race": ("race", {})}


class CountingSupervisor:
    """The supervisor, counting the rows it is asked about (a check, or each action of a batch)."""

    def __init__(self, supervisor):
        self.supervisor, self.calls = supervisor, 0

    def check(self, **kw):
        self.calls += 1
        return self.supervisor.check(**kw)

    def accepts(self, pose, speed, steering, actions, yaw_offsets=None):
        self.calls += len(actions)
        return self.supervisor.accepts(pose, speed, steering, actions, yaw_offsets)

    def predict(self, pose, speed, steering, actions, yaw_offsets=None):
        self.calls += len(actions)
        return self.supervisor.predict(pose, speed, steering, actions, yaw_offsets)

    def __getattr__(self, name):        # reference, racing, speed_range, ...: as the supervisor has them
        return getattr(self.supervisor, name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default=None)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--race", action="store_true", help="the racing recipe under the map's racing kernel")
    args = ap.parse_args()
    track = builtin_track() if args.map is None else load_track(args.map)
    supervisor = CountingSupervisor(supervisor_for(track, None, race=args.race))
    speeds = RECIPES[RACING].td3["speeds"] if args.race else None
    out = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "map": track.name, "steps": args.steps,
           "recipes": {}}
    for name, (recipe, changes) in (RACE_CASES if args.race else CASES).items():
        config = ActorConfig.from_recipe(recipe, seed=0, track_length=track.length, **changes)
        car = SimPlatform(SimCar(track), seed=0)
        actor = Actor(NumpyPolicy(untrained_policy(speeds)), supervisor, adder=lambda t: None, config=config)
        for _ in range(50):                                     # warm-up (numba, caches)
            s = actor.step(car.sensors())
            car.drive(s.steering, s.speed if args.race else None)
        supervisor.calls, times = 0, []
        for _ in range(args.steps):
            sensors = car.sensors()
            t0 = time.perf_counter()
            s = actor.step(sensors)
            times.append(time.perf_counter() - t0)
            car.drive(s.steering, s.speed if args.race else None)
        ms = np.asarray(times) * 1e3
        out["recipes"][name] = {"step_ms_p50": round(float(np.percentile(ms, 50)), 3),
                                "step_ms_p99": round(float(np.percentile(ms, 99)), 3),
                                "supervisor_rows_per_step": round(supervisor.calls / args.steps, 1)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
