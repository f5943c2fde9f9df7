"""`viable sim`: drive one simulated car with a scripted driver and report what happened,
optionally under the supervisor, with the faults a real car has (noise, less grip, a late
pose, a slow steering servo)."""

from __future__ import annotations

import argparse
import dataclasses

from shared.vehicle_model import MAX_SPEED
from vehicle.sim.car import MAX_POSE_LATENCY, MAX_STEER_DELAY
from viable.commands.common import (Parser, add_map_argument, emit_json, float_arg, int_arg, load_map, map_name,
                                    non_negative_float, positive_float, positive_int, progress, speed_arg,
                                    track_source)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Drive a simulated car and report collisions, laps and lap times "
                           "(and, with --supervisor, interventions and emergencies).")
    add_map_argument(p)
    from vehicle.drivers import DRIVERS
    p.add_argument("--policy", choices=DRIVERS, default="pure-pursuit",
                   help="the driver (default: pure-pursuit); raceline: pure pursuit on the map's raceline at its "
                        "speed profile (under a racing --supervisor only)")
    p.add_argument("--steps", type=positive_int, default=3000, metavar="N", help="agent steps at 10 Hz (default: 3000)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed for noise and random drivers (default: 0)")
    p.add_argument("--speed", type=speed_arg, default=2.0, metavar="M/S",
                   help=f"constant speed target, m/s, at most {MAX_SPEED:g} (default: 2.0)")
    p.add_argument("--supervisor", metavar="M.kernel", default=None,
                   help="check every action against this kernel (built for the same map) and replace unsafe ones; "
                        "a racing kernel (kernel build --race) governs the speed too: the agents drive its speed "
                        "range and --speed is not used")
    p.add_argument("--start-in-kernel", action="store_true",
                   help="start each episode at a random pose of the kernel (needs --supervisor)")
    faults = p.add_argument_group("faults of a real car")
    faults.add_argument("--pose-noise", type=non_negative_float, default=0.0, metavar="M",
                        help="σ of the Gaussian noise on the reported position, m (default: 0)")
    faults.add_argument("--heading-noise", type=non_negative_float, default=0.0, metavar="RAD",
                        help="σ of the Gaussian noise on the reported heading, rad (default: 0)")
    faults.add_argument("--lidar-noise", type=non_negative_float, default=0.01, metavar="M",
                        help="σ of the Gaussian noise on each LiDAR range, m (default: 0.01)")
    faults.add_argument("--friction-scale", type=positive_float, default=1.0, metavar="X",
                        help="the car's tyre friction relative to the model's (default: 1.0)")
    faults.add_argument("--pose-latency", type=float_arg(0, MAX_POSE_LATENCY, unit=" s"), default=0.0, metavar="S",
                        help="the reported pose (and gyro) is the true one S seconds old, interpolated between "
                             f"0.01 s physics steps (at most {MAX_POSE_LATENCY:g}; default: 0)")
    faults.add_argument("--steer-delay", type=int_arg(0, MAX_STEER_DELAY, unit=" physics steps"), default=0,
                        metavar="N", help="physics steps (0.01 s) between a steering command and the servo "
                                          f"(the F1Tenth gym's: 2; at most {MAX_STEER_DELAY}; default: 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args) -> int:
    from shared.errors import InputError
    from vehicle.drivers import make_driver
    from vehicle.sim import SimCar, SimConfig
    from vehicle.sim.drive import drive

    source = track_source(args)
    track = load_map(source)
    config = SimConfig(speed=args.speed, pose_noise=args.pose_noise, heading_noise=args.heading_noise,
                       lidar_noise=args.lidar_noise, friction_scale=args.friction_scale,
                       pose_latency=args.pose_latency, steer_delay=args.steer_delay)
    supervisor, start, speeds = None, None, None
    if args.supervisor is not None:
        import numpy as np

        from kernels import load_kernel
        from vehicle.supervisor import Supervisor

        kernel = load_kernel(args.supervisor, track=track)
        if not kernel.params.racing and args.policy == "raceline":
            raise InputError("--policy raceline", "drives the raceline's speed profile; a fixed-speed --supervisor "
                                                  "cannot govern it (build one with `viable kernel build --race`)")
        if not kernel.params.racing and abs(kernel.params.speed - args.speed) > 1e-9:
            raise InputError(args.supervisor, f"built for {kernel.params.speed} m/s, but --speed is {args.speed}")
        supervisor = Supervisor(kernel, track, kernel_file=args.supervisor)
        if supervisor.racing:           # the agents drive the kernel's speeds, the car starts at its lowest
            speeds = supervisor.speed_range
            config = dataclasses.replace(config, speed=speeds[0])
        if args.start_in_kernel:
            rng = np.random.default_rng(args.seed)
            start = lambda: {"pose": kernel.random_pose(rng)}          # noqa: E731
    elif args.start_in_kernel:
        raise InputError("--start-in-kernel", "needs --supervisor (the kernel to start in)")
    car = SimCar(track, config)
    driver = make_driver(args.policy, track, seed=args.seed, speeds=speeds)
    with progress(args.steps, "sim", enabled=True) as bar:
        result = drive(car, driver, args.steps, seed=args.seed, on_step=lambda _: bar.update(),
                       supervisor=supervisor, start=start)
    result = {"map": map_name(source), "policy": args.policy, "seed": args.seed,
              "track_length_m": round(track.length, 3), "supervisor": args.supervisor,
              "faults": {"pose_noise": args.pose_noise, "heading_noise": args.heading_noise,
                         "lidar_noise": args.lidar_noise, "friction_scale": args.friction_scale,
                         "pose_latency": args.pose_latency, "steer_delay": args.steer_delay}, **result}
    if args.json:
        emit_json(result)
    else:
        lap = f", mean lap {result['mean_lap_time_s']} s" if result["laps"] else ""
        print(f"{result['map']}: {args.policy}, {result['steps']} steps, {result['collisions']} collisions, "
              f"{result['laps']} laps{lap}, {result['progress_m']} m, mean speed {result['mean_speed_mps']} m/s")
        if result["stalls"]:
            print(f"stalls: {result['stalls']} (the car held stopped for 5 s was put back)")
        if supervisor is not None:
            print(f"supervisor: {result['interventions']} interventions ({result['interventions_per_lap']} per lap), "
                  f"{result['emergencies']} emergencies, agent's own action {100 * result['agent_action_fraction']:.1f} %"
                  " of steps")
    return 0
