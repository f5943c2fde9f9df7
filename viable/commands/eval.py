"""`viable eval`: drive a trained policy (or pure pursuit) for N laps without the
supervisor and report the paper's metrics."""

from __future__ import annotations

import argparse

from shared.vehicle_model import MAX_SPEED
from viable.commands.common import (Parser, add_map_argument, emit_json, load_map, map_name, positive_int, progress,
                                    speed_arg, track_source, writable_file)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Evaluate a policy for N laps on the simulated car: success rate, lap times, "
                           "steering, curvature, distance (and interventions with --supervisor).")
    p.add_argument("--policy", required=True, metavar="RUN_DIR",
                   help="a training run directory, a policy.npz file, or 'pure-pursuit'")
    add_map_argument(p)
    p.add_argument("--laps", type=positive_int, default=20, metavar="N", help="laps to drive (default: 20)")
    p.add_argument("--supervisor", metavar="M.kernel", nargs="?", const="", default=None,
                   help="drive under the supervisor and count interventions; with this kernel, or without "
                        "one the map's default kernel (built once and cached, as viable train does)")
    p.add_argument("--plot", metavar="OUT.png", default=None,
                   help="draw the driven paths over the track into this PNG (with a legend)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the simulator's noise (default: 0)")
    p.add_argument("--speed", type=speed_arg, default=None, metavar="M/S",
                   help=f"constant speed, m/s, at most {MAX_SPEED:g} (default: 2.0); a racing policy drives its own")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args) -> int:
    from learner.evaluate import evaluate, plot_paths, policy_driver, pure_pursuit_driver
    from shared.errors import InputError
    from shared.policy import NumpyPolicy, load_policy

    if args.plot:
        writable_file(args.plot, "--plot")
    source = track_source(args)
    track = load_map(source)
    racing = False
    if args.policy == "pure-pursuit":
        driver = pure_pursuit_driver(track)
    else:
        policy = NumpyPolicy(load_policy(args.policy))
        racing = policy.racing
        if racing and args.speed is not None:
            raise InputError("--speed", f"{args.policy} is a racing policy: it drives its own speed; leave --speed out")
        driver = policy_driver(policy)
    speed = args.speed if args.speed is not None else 2.0
    supervisor = None
    if args.supervisor is not None:
        from vehicle.supervisor import supervisor_for

        supervisor = supervisor_for(track, args.supervisor or None, speed=speed, race=racing)
        if supervisor.racing != racing:
            raise InputError(args.supervisor, f"a {'racing' if supervisor.racing else 'fixed-speed'} kernel, for a "
                                              f"{'racing' if racing else 'steering'} driver")
    with progress(args.laps, "eval") as bar:
        bar.unit = "lap"
        ev = evaluate(track, driver, laps=args.laps, supervisor=supervisor, speed=speed, seed=args.seed,
                      on_lap=lambda rec: bar.update())
    result = {"policy": args.policy, "map": map_name(source), **{k: v for k, v in ev.summary.items() if k != "map"}}
    if args.plot:
        plot_paths(track, ev, args.plot)
        result["plot"] = args.plot
    if args.json:
        emit_json(result)
    else:
        r = result
        laps = (f"mean lap {r['mean_lap_time_s']} s (normalised {r['normalised_lap_time']}), "
                f"total curvature {r['total_curvature']}" if r["laps_completed"] else "no lap completed")
        line = (f"{r['map']}: {r['laps_completed']}/{r['laps']} laps (success {r['success_rate']:.2f}), {laps}, "
                f"mean |steering| {r['mean_abs_steering_rad']} rad, {r['distance_m']} m")
        if "interventions_per_lap" in r:
            line += f", {r['interventions_per_lap']} interventions/lap"
        print(line)
    return 0
