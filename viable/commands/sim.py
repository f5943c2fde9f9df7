"""`viable sim`: drive one simulated car with a scripted driver and report what happened."""

from __future__ import annotations

import argparse

from viable.commands.common import (Parser, add_map_argument, emit_json, load_map, map_name, positive_int,
                                    progress)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Drive a simulated car and report collisions, laps and lap times.")
    add_map_argument(p)
    from vehicle.drivers import DRIVERS
    p.add_argument("--policy", choices=DRIVERS, default="pure-pursuit", help="the driver (default: pure-pursuit)")
    p.add_argument("--steps", type=positive_int, default=3000, help="agent steps at 10 Hz (default: 3000)")
    p.add_argument("--seed", type=int, default=0, help="seed for noise and random drivers (default: 0)")
    p.add_argument("--speed", type=float, default=2.0, help="constant speed target, m/s (default: 2.0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args) -> int:
    from vehicle.drivers import make_driver
    from vehicle.sim import SimCar, SimConfig
    from vehicle.sim.drive import drive

    track = load_map(args.map)
    car = SimCar(track, SimConfig(speed=args.speed))
    driver = make_driver(args.policy, track, seed=args.seed)
    with progress(args.steps, "sim", enabled=True) as bar:
        result = drive(car, driver, args.steps, seed=args.seed, on_step=lambda _: bar.update())
    result = {"map": map_name(args.map), "policy": args.policy, "seed": args.seed,
              "track_length_m": round(track.length, 3), **result}
    if args.json:
        emit_json(result)
    else:
        lap = f", mean lap {result['mean_lap_time_s']} s" if result["laps"] else ""
        print(f"{result['map']}: {args.policy}, {result['steps']} steps, {result['collisions']} collisions, "
              f"{result['laps']} laps{lap}, {result['progress_m']} m")
    return 0
