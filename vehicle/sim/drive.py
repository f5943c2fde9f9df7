"""Drive one simulated car with a driver for a number of steps and report what happened.

A collision ends the episode: the car is put back at the start (or wherever `start`
says) and the count goes up.  With a supervisor, every action the driver picks is checked
first and the applied action may be the supervisor's; the report then counts its
interventions and emergencies.  A driver with a speed target of its own (`raceline`,
or a driver given a speed range) drives it; a racing supervisor governs it, a
fixed-speed one cannot.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Callable

from vehicle.sim.car import SimCar

STALL_SPEED = 0.05      # m/s: stopped
STALL_STEPS = 50        # agent steps (5 s) stopped before the car is put back, counted as a stall


def drive(car: SimCar, driver, steps: int, seed: int | None = None,
          on_step: Callable[[int], None] | None = None, supervisor=None,
          start: Callable[[], dict] | None = None) -> dict:
    """Run `steps` agent steps; returns collisions, laps, lap times, progress and stalls (a
    car held stopped for 5 s, put back like a crashed one: a racing supervisor that braked
    a car to a stop outside its kernel does not drive it on), and, with a supervisor,
    interventions, emergencies and why.  `start()` gives the reset options of
    each episode (e.g. a random pose in the kernel); None starts at the track's start pose."""

    def reset(seed=None):
        out = car.reset(seed=seed, options=start() if start is not None else None)
        driver.reset()
        if supervisor is not None:
            supervisor.reset()
        return out

    obs, info = reset(seed)
    collisions = laps = emergencies = 0
    lap_times: list[float] = []
    progress = 0.0          # metres along the centerline, summed over episodes
    reasons: Counter[str] = Counter()
    distance = speeds = 0.0
    stalls = still = 0      # a car held stopped for STALL_STEPS (a supervisor's braking) is put back too
    begin = time.perf_counter()
    for step in range(steps):
        action, speed = driver.act(obs, info), driver.speed(info)
        if supervisor is not None and not supervisor.racing and speed is not None:
            raise ValueError("a fixed-speed supervisor cannot govern a driver's own speed")
        if supervisor is not None:
            if supervisor.racing:       # it governs the speed too: the driver's, or the car's constant one
                action = (action, car.config.speed if speed is None else speed)
            decision = supervisor.check(info["pose"], info["speed"], info["steering"], action, info["yaw_rate"])
            reasons[decision.reason] += 1
            emergencies += decision.emergency
            action = decision.action
            speed = decision.speed if supervisor.racing else speed
        obs, _, terminated, truncated, info = car.step(action, speed=speed)
        speeds += info["speed"]
        distance += info["speed"] * car.config.agent_dt
        if info["lap_completed"]:
            laps += 1
            lap_times.append(round(info["lap_time_s"], 3))
        still = still + 1 if info["speed"] < STALL_SPEED else 0
        if still >= STALL_STEPS and not terminated:
            stalls, truncated = stalls + 1, True
        if terminated or truncated:
            collisions += int(terminated)
            still = 0
            progress += info["progress_m"]
            obs, info = reset()
        if on_step is not None:
            on_step(step)
    progress += info["progress_m"]
    wall = time.perf_counter() - begin
    result = {"steps": steps, "collisions": collisions, "laps": laps, "lap_times_s": lap_times,
              "mean_lap_time_s": round(sum(lap_times) / len(lap_times), 3) if lap_times else None,
              "progress_m": round(progress, 3), "mean_speed_mps": round(speeds / steps, 3) if steps else None,
              "stalls": stalls, "wall_s": round(wall, 3), "steps_per_s": round(steps / wall, 1) if wall > 0 else None}
    if supervisor is not None:
        interventions = steps - reasons["safe"]
        laps_driven = distance / car.track.length           # track lengths driven
        result |= {"interventions": interventions,
                   "interventions_per_lap": round(interventions / laps_driven, 2) if laps_driven > 0 else None,
                   "emergencies": emergencies,
                   "agent_action_fraction": round(reasons["safe"] / steps, 4) if steps else None,
                   "reasons": dict(reasons)}
    return result
