"""Drive one simulated car with a driver for a number of steps and report what happened.

A collision ends the episode: the car is put back at the start and the count goes up.
"""

from __future__ import annotations

import time
from typing import Callable

from vehicle.sim.car import SimCar


def drive(car: SimCar, driver, steps: int, seed: int | None = None,
          on_step: Callable[[int], None] | None = None) -> dict:
    """Run `steps` agent steps; returns collisions, laps, lap times and progress."""
    obs, info = car.reset(seed=seed)
    driver.reset()
    collisions = 0
    lap_times: list[float] = []
    progress = 0.0          # metres along the centerline, summed over episodes
    laps = 0
    start = time.perf_counter()
    for step in range(steps):
        obs, _, terminated, truncated, info = car.step(driver.act(obs, info))
        if info["lap_completed"]:
            laps += 1
            lap_times.append(round(info["lap_time_s"], 3))
        if terminated or truncated:
            collisions += int(terminated)
            progress += info["progress_m"]
            obs, info = car.reset()
            driver.reset()
        if on_step is not None:
            on_step(step)
    progress += info["progress_m"]
    wall = time.perf_counter() - start
    return {
        "steps": steps,
        "collisions": collisions,
        "laps": laps,
        "lap_times_s": lap_times,
        "mean_lap_time_s": round(sum(lap_times) / len(lap_times), 3) if lap_times else None,
        "progress_m": round(progress, 3),
        "wall_s": round(wall, 3),
        "steps_per_s": round(steps / wall, 1) if wall > 0 else None,
    }
