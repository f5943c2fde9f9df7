"""Supervisor speed: the time of one `Supervisor.check` call, through the public Python
API, on the actions of agents meant to break it (a realistic mix of safe actions, pure
pursuit, mode fallbacks and, with pose noise, emergencies).

    python benchmarks/supervisor_speed.py [--maps DIR] [--steps N] [--race [--race-grip F]]

Prints one JSON object.  For each map: `random` and `bang-bang` drive the simulated car
(pose noise 0.02 m, 10 % less grip) for N steps each under the supervisor; every check is
timed with perf_counter_ns.  With --race: under the default racing kernel
(`KernelParams.race()`, which governs speed too), `random`, `bang-bang` and `full-speed`
drive its speed range, on the racing benchmark's faulty car (benchmarks/race_safety.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import Counter
import numpy as np

from kernels import KernelParams, build_kernel
from race_safety import CONDITIONS as RACE_CONDITIONS
from tracks import MAPS_DIR, PAPER_MAPS, benchmark_tracks
from vehicle.drivers import make_driver
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.drive import STALL_SPEED, STALL_STEPS
from vehicle.supervisor import Supervisor, SupervisorConfig

FAULTY = {"pose_noise": 0.02, "friction_scale": 0.9}
RACE_FAULTY = RACE_CONDITIONS["faulty"]         # the racing safety run's faulty car


def time_checks(track, supervisor: Supervisor, agent: str, steps: int, seed: int) -> tuple[list[float], Counter]:
    speeds = supervisor.speed_range if supervisor.racing else None
    car = SimCar(track, SimConfig(speed=supervisor.speed, **(RACE_FAULTY if supervisor.racing else FAULTY)))
    driver = make_driver(agent, track, seed=seed, speeds=speeds)
    obs, info = car.reset(seed=seed)
    supervisor.reset()
    times, reasons, still = [], Counter(), 0
    for _ in range(steps):
        action = driver.act(obs, info)
        if speeds is not None:
            action = (action, driver.speed(info))
        start = time.perf_counter_ns()
        decision = supervisor.check(info["pose"], info["speed"], info["steering"], action, info["yaw_rate"])
        times.append((time.perf_counter_ns() - start) / 1000)
        reasons[decision.reason] += 1
        obs, _, terminated, _, info = car.step(decision.action, speed=decision.speed if speeds else None)
        still = still + 1 if info["speed"] < STALL_SPEED else 0
        if terminated or still >= STALL_STEPS:       # a crash, or a stall (as vehicle/sim/drive.py counts it)
            obs, info = car.reset()
            supervisor.reset()
            still = 0
    return times, reasons


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(MAPS_DIR))
    ap.add_argument("--steps", type=int, default=10000, help="steps per agent and map")
    ap.add_argument("--race", action="store_true", help="the default racing kernel, speed governed too")
    ap.add_argument("--race-grip", type=float, default=SupervisorConfig.race_grip,
                    help="racing: the share of the friction every check is also safe on (default %(default)s)")
    args = ap.parse_args()
    tracks = benchmark_tracks(args.maps, names=PAPER_MAPS + (("BrandsHatch",) if args.race else ()))
    agents = ("random", "bang-bang", "full-speed") if args.race else ("random", "bang-bang")
    per_map, everything, reasons = {}, [], Counter()
    for name, track in tracks.items():
        supervisor = Supervisor(build_kernel(track, KernelParams.race() if args.race else KernelParams()), track,
                                config=SupervisorConfig(race_grip=args.race_grip))
        time_checks(track, supervisor, "random", 200, seed=99)          # compile / warm up
        times = []
        for seed, agent in enumerate(agents):
            t, r = time_checks(track, supervisor, agent, args.steps, seed)
            times += t
            reasons += r
        per_map[name] = {"median_us": round(float(np.median(times)), 2),
                         "p99_us": round(float(np.percentile(times, 99)), 2),
                         "max_us": round(float(np.max(times)), 1), "checks": len(times)}
        everything += times
    print(json.dumps({
        "benchmark": "supervisor_speed", "python": platform.python_version(), "machine": platform.machine(),
        "kernel": "race" if args.race else "fixed-speed", "race_grip": args.race_grip,
        "load": [round(v, 2) for v in os.getloadavg()],
        "conditions": {"agents": list(agents), **(RACE_FAULTY if args.race else FAULTY)},
        "bar": {"median_us_max": 30, "p99_us_max": 150} if args.race else {"median_us_max": 20, "p99_us_max": 100},
        "median_us": round(float(np.median(everything)), 2),
        "p99_us": round(float(np.percentile(everything, 99)), 2),
        "checks_per_s": round(1e6 / float(np.mean(everything))),
        "reasons": {k: round(v / sum(reasons.values()), 4) for k, v in reasons.most_common()},
        "maps": per_map,
    }))


if __name__ == "__main__":
    main()
