"""Simulator speed: agent steps per second (10 physics steps, the footprint tested after
each, + one 1080-beam scan + progress) and the time of one 1080-beam scan, on one core.

    python benchmarks/sim_speed.py [--maps DIR] [--steps N]

Prints one JSON object.  Poses come from a pure-pursuit lap so the scans see what a
racing car sees.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

from tracks import MAPS_DIR, benchmark_tracks
from vehicle.pure_pursuit import PurePursuit
from vehicle.sim import SimCar

def bench_track(track, steps: int) -> dict:
    car = SimCar(track)
    pp = PurePursuit(track)
    _, info = car.reset(seed=0)
    car.step(0.0)                                   # compile / warm up
    car.reset(seed=0)
    pp.reset()
    _, info = car.reset(seed=0)
    poses = []
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, _, info = car.step(pp.steer(*info["pose"]))
        poses.append(car.map_pose())
        if terminated:
            _, info = car.reset()
            pp.reset()
    wall = time.perf_counter() - start

    res, lidar, rng = track.resolution, car.lidar, np.random.default_rng(0)
    per_scan = []
    for p in poses[: min(len(poses), 2000)]:
        t = time.perf_counter_ns()
        lidar.scan(car.grid, res, *p, rng)
        per_scan.append((time.perf_counter_ns() - t) / 1000)
    return {
        "agent_steps_per_s": round(steps / wall),
        "scan_us_median": round(statistics.median(per_scan), 1),
        "scan_us_p99": round(float(np.percentile(per_scan, 99)), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(MAPS_DIR))
    ap.add_argument("--steps", type=int, default=5000)
    args = ap.parse_args()
    tracks = benchmark_tracks(args.maps)
    results = {name: bench_track(t, args.steps) for name, t in tracks.items()}
    print(json.dumps({
        "benchmark": "sim_speed",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "steps_per_map": args.steps,
        "bar": {"agent_steps_per_s_min": 5000, "scan_us_max": 50},
        "maps": results,
        "min_agent_steps_per_s": min(r["agent_steps_per_s"] for r in results.values()),
        "max_scan_us_median": max(r["scan_us_median"] for r in results.values()),
    }))


if __name__ == "__main__":
    main()
