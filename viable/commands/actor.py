"""`viable actor`: the car's half of training — the 10 Hz control loop under the supervisor.

Opens the Zenoh session a config file describes (deploy/car.json5, or a plain
loopback config from deploy/loopback/), takes the fleet and car from its
`metadata.viable`, and runs the actor loop (`run_node`) on a platform:
- `--platform ros2`: the real car through zenoh-bridge-ros2dds (`Ros2Platform`, the
  config's `metadata.viable.ros2` topics), or `viable fake-car` standing in for it; the
  supervisor checks every action from the particle filter's pose, and while the
  platform's watchdog holds the car at speed 0 the actor records nothing;
- `--platform sim`: the simulated car, in real time (10 Hz) or `--speedup` times faster;
  faster than real time its clock may wait, so by default it is flow-controlled: it
  pauses while more than `--flow-window` of its transitions are not yet stored at the
  learner, running as fast as the learner takes them (a real car's loop never waits).
Experience goes to the learner, weights come back; without a learner the car drives on
under the supervisor.  It stops on SIGTERM or Ctrl-C (or after `--steps`): the car is
parked at speed 0, the learner gets a few seconds to acknowledge what it was sent (the
rest stays in the spool for the next run), and it exits 0.  Car side: no torch, no rerun.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

from shared.recipes import DEFAULT, RACING, RECIPES, describe
from shared.vehicle_model import MAX_SPEED
from viable.commands.common import (Parser, Status, add_map_argument, emit_json, load_map, map_name, non_negative_float,
                                    non_negative_int, positive_float, racing, speed_arg, track_source, writable_dir)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Drive a car under the viability-kernel supervisor, streaming experience to "
                           "`viable learner` and taking its weights, until Ctrl-C or SIGTERM.")
    p.add_argument("--platform", choices=("sim", "ros2"), required=True,
                   help="ros2: the car through zenoh-bridge-ros2dds (or `viable fake-car`); sim: the simulator")
    p.add_argument("--config", required=True, metavar="CAR.json5",
                   help="the actor's Zenoh config (deploy/car.json5 from make-certs.sh, or deploy/loopback/*.json5)")
    p.add_argument("--kernel", metavar="M.kernel", default=None,
                   help="the map's viability kernel (required with ros2; sim default: built for the map, cached)")
    add_map_argument(p, help="the map the kernel was built for, the one the particle filter localises in "
                             "(default: the built-in track)")
    p.add_argument("--steps", type=non_negative_int, default=0,
                   help="stop after N control steps (default: 0 = until stopped)")
    p.add_argument("--clean-laps", type=non_negative_int, default=0, metavar="N",
                   help="stop after N laps in a row without an intervention, the last of them on one set of "
                        "weights (default: 0 = never)")
    p.add_argument("--speed", type=speed_arg, default=None, metavar="M/S",
                   help=f"speed, m/s: the kernel's, at most {MAX_SPEED:g} (default: 2.0; not with --race)")
    p.add_argument("--race", action="store_true",
                   help=f"the policy picks speed as well as steering, under a racing kernel (--kernel K; sim "
                        f"default: the map's, built and cached): the {RACING} recipe; give the learner --race too")
    p.add_argument("--speedup", type=positive_float, default=1.0, metavar="X",
                   help="run the control loop X times faster: the simulator, or a `viable fake-car --speedup X`; "
                        "never a real car (default: 1 = 10 Hz)")
    p.add_argument("--flow-window", type=non_negative_int, default=None, metavar="N",
                   help="sim only: pause while more than N transitions are not yet stored at the learner (0: never; "
                        "default with --speedup > 1: the learner's receiver queue less one step, 4063 with the fast "
                        "recipe, for a car alone; with C such cars, 4096/C - 33 keeps that queue from ever "
                        "overflowing; else 0)")
    p.add_argument("--recipe", choices=tuple(RECIPES), default=None,
                   help=f"what the actor labels per step; give the learner the same one ({describe()})")
    p.add_argument("--seed", type=int, default=0, help="seed of the exploration noise (and the simulator)")
    p.add_argument("--spool", metavar="DIR", default=None,
                   help="where unacknowledged experience waits, kept across restarts "
                        "(default: $VIABLE_CACHE/spool/<fleet>/<car>, VIABLE_CACHE=~/.cache/viable)")
    p.add_argument("--drain", type=non_negative_float, default=3.0, metavar="S",
                   help="at the end, wait up to S seconds for the learner to acknowledge everything (default: 3)")
    p.add_argument("--wait-ready", type=positive_float, default=30.0, metavar="S",
                   help="ros2: give up if no scan and pose arrive within S seconds (default: 30)")
    p.add_argument("--json", action="store_true", help="print one JSON object when it stops")
    return p


def run(args) -> int:
    from shared.errors import InputError
    from shared.flow import default_flow_window
    from shared.zenoh_session import load_config, session, shutdown_on_signals
    from vehicle.actor import Actor, ActorConfig
    from vehicle.actor_loop import LoopConfig
    from vehicle.actor_node import ActorNodeConfig, run_node, untrained_policy

    if args.platform == "ros2" and args.flow_window:
        raise InputError("--flow-window", "only a simulated car may wait for the learner; a car's (and the fake "
                                          "car's) clock does not stop")
    race = racing(args)
    recipe = args.recipe or (RACING if race else DEFAULT)
    node_config = load_config(args.config)
    source = track_source(args)
    track = load_map(source)
    keys = node_config.car_keys
    spool = writable_dir(args.spool or Path(os.environ.get("VIABLE_CACHE", Path.home() / ".cache" / "viable"))
                         / "spool" / keys.fleet / keys.car, "--spool")
    supervisor = _supervisor(args, track, race)
    speed = supervisor.speed                    # the kernel's (racing: its lowest level, what the car starts at)
    actor = Actor(untrained_policy(supervisor.speed_range if race else None), supervisor, None,
                  ActorConfig.from_recipe(recipe, speed=speed, seed=args.seed, track_length=track.length))
    window = args.flow_window
    if window is None:
        window = default_flow_window(args.platform, args.speedup, 1, 1 + actor.config.counterfactuals)
    loop = ActorNodeConfig(LoopConfig(period_s=0.1 / args.speedup, steps=args.steps,
                                      stop_after_clean_laps=args.clean_laps, flow_window=window),
                           spool_dir=str(spool), drain_timeout_s=args.drain)
    stop = shutdown_on_signals()

    with session(node_config) as s:
        platform = _platform(args, s, node_config, track, speed)
        try:
            if args.platform == "ros2" and not _wait_ready(platform, args.wait_ready, stop):
                print(f"viable actor: error: no scan and pose from the car within {args.wait_ready:g} s; "
                      f"check the bridge with `viable ros2-check --config {args.config}`", file=sys.stderr)
                return 1
            print(f"viable actor: car {keys.car!r} of fleet {keys.fleet!r} on {args.platform} "
                  f"({map_name(source)}), spool {spool}; Ctrl-C to stop", file=sys.stderr, flush=True)
            interventions = collections.deque(maxlen=21)        # the count at each of the last 20 steps

            with Status("actor", total=args.steps or None) as status:
                def on_step(step, _s, _info):
                    interventions.append(actor.stats.interventions)
                    held = getattr(platform, "stop", None)
                    status.update(step, laps=actor.stats.laps, int_per_20=interventions[-1] - interventions[0],
                                  version=actor.policy_version, **({"held": held.kind} if held else {}))

                result = run_node(platform, actor, s, keys, loop, stop, on_step=on_step,
                                  reset=platform.reset if args.platform == "sim" else None,
                                  park=platform.close if args.platform == "ros2" else None)
            extra = {"ros2": platform.stats()} if args.platform == "ros2" else {}
        finally:
            platform.close()
    result.pop("weight_latency_ms_all", None)
    summary = json.loads(json.dumps({"fleet": keys.fleet, "car": keys.car, "platform": args.platform,
                                     "map": map_name(source), "spool": str(spool), **result, **extra},
                                    default=float))
    if args.json:
        emit_json(summary)
    else:
        print(f"actor {keys.car}: {summary['steps']} steps, {summary['laps']} laps, {summary['interventions']} "
              f"interventions, {summary['transitions_produced']} transitions "
              f"({summary['unacked_at_exit']} unacknowledged, kept in the spool), policy version "
              f"{summary['policy_version']}; control period p99 {summary['control_period_ms']['p99']} ms"
              + (f"; paused {summary['flow_waits']} times ({summary['flow_wait_s']} s) for the learner"
                 if summary["flow_waits"] else ""))
    return 0


def _supervisor(args, track, race: bool):
    """The kernel file (checked against the map and the speed), or, for the simulator,
    one built for the map and cached."""
    from shared.errors import InputError
    from vehicle.supervisor import Supervisor

    speed = 2.0 if args.speed is None else args.speed
    if args.kernel is None:
        if args.platform == "ros2":
            raise InputError("--kernel", "the car needs its map's kernel: viable kernel build --map M.yaml "
                                         f"{'--race ' if race else ''}-o M.kernel")
        from vehicle.supervisor import supervisor_for     # builds on the laptop; imports no torch

        return supervisor_for(track, None, speed=speed, race=race)
    from kernels.file import load_kernel

    kernel = load_kernel(args.kernel, track)
    if kernel.params.racing != race:
        raise InputError("--race", f"{args.kernel} is a racing kernel: give --race" if kernel.params.racing else
                                   f"{args.kernel} holds one speed; --race needs a racing kernel "
                                   f"(viable kernel build --race)")
    if not race and abs(kernel.params.speed - speed) > 1e-9:
        raise InputError("--speed", f"{args.kernel} was built for {kernel.params.speed:g} m/s, not {speed:g}")
    return Supervisor(kernel, track, kernel_file=args.kernel)


def _platform(args, session, node_config, track, speed: float):
    if args.platform == "sim":
        from vehicle.sim import SimCar, SimConfig
        from vehicle.sim.platform import SimPlatform

        return SimPlatform(SimCar(track, SimConfig(speed=speed)), seed=args.seed)
    from vehicle.laps import LapCounting
    from vehicle.ros2 import Ros2Config, Ros2Platform

    return LapCounting(Ros2Platform(session, Ros2Config.from_node_config(node_config)), track)


def _wait_ready(platform, timeout: float, stop) -> bool:
    """Until a scan and a pose have arrived (or the timeout, or a stop)."""
    waited = 0.0
    while not stop.is_set() and waited < timeout:
        if platform.wait_ready(min(0.5, timeout - waited)):
            return True
        waited += 0.5
    return stop.is_set()
