"""`viable learner`: the laptop's half of training on a car — the learner node on its own.

Opens the Zenoh session a config file describes (deploy/laptop.json5, or a plain
loopback config from deploy/loopback/), takes the fleet from its `metadata.viable`,
and runs `LearnerNode`: experience in from every car of the fleet, TD3 continuously,
weights out, checkpoints in RUN_DIR.  A RUN_DIR that holds a checkpoint is resumed.
It runs until SIGTERM or Ctrl-C, then writes its final checkpoint and policy.npz and
exits 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from shared.recipes import DEFAULT, RACING, RECIPES, describe
from viable.commands.common import (Parser, Status, add_map_argument, add_recording_arguments, emit_json, load_map,
                                    map_name, positive_float, racing, track_source, writable_dir)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Train TD3 on the experience the fleet's cars send over Zenoh and push them new "
                           "weights, until Ctrl-C or SIGTERM (final checkpoint and policy.npz in RUN_DIR). "
                           "Resumes from RUN_DIR's checkpoint.")
    p.add_argument("--config", required=True, metavar="LAPTOP.json5",
                   help="the learner's Zenoh config (deploy/laptop.json5 from make-certs.sh, or "
                        "deploy/loopback/laptop.json5)")
    p.add_argument("--run-dir", metavar="RUN_DIR", default=None,
                   help="checkpoint.pt, policy.npz, recording.rrd and learner.json; resumed when it holds a "
                        "checkpoint (default: runs/<fleet>-learner)")
    add_map_argument(p, help="the track the recording draws the cars on (default: the built-in track)")
    p.add_argument("--recipe", choices=tuple(RECIPES), default=None,
                   help=f"TD3 settings; give the actor the same one ({describe()})")
    p.add_argument("--race", action="store_true",
                   help=f"train racing cars' policies (steering and speed, over the default racing kernel's "
                        f"range): the {RACING} recipe; give the cars --race too")
    p.add_argument("--seed", type=int, default=0, help="seed of the networks and replay sampling (default: 0)")
    p.add_argument("--flat-out", action="store_true",
                   help="train continuously instead of at the recipe's updates per driven step (a load test)")
    p.add_argument("--checkpoint-every", type=positive_float, default=30.0, metavar="S",
                   help="seconds between checkpoints while experience flows (default: 30)")
    add_recording_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object when it stops")
    return p


def run(args) -> int:
    from shared.atomic import write_json
    from shared.zenoh_session import load_config, session, shutdown_on_signals

    race = racing(args)
    node_config = load_config(args.config)
    source = track_source(args)
    track = load_map(source)
    run_dir = writable_dir(args.run_dir or Path("runs") / f"{node_config.fleet}-learner", "--run-dir")
    stop = shutdown_on_signals()

    from learner.learner_node import LearnerNode, LearnerNodeConfig

    # hand the GIL over often, so the receiver's and publisher's threads are not held up
    # behind a training chunk (weights reach the car sooner, acks go out on time)
    sys.setswitchinterval(0.0005)
    from learner.distributed import recording_path
    from learner.td3 import TD3Config

    td3 = TD3Config.from_recipe(args.recipe or (RACING if race else DEFAULT), seed=args.seed)
    config = LearnerNodeConfig(td3=td3, checkpoint_every_s=args.checkpoint_every, flat_out=args.flat_out)
    recorder = None
    rrd = recording_path(run_dir) if args.record else None      # a resumed run's earlier recordings are kept
    if args.record or args.rerun_connect:      # in a process of its own: no GIL shared with training
        from learner.recorder_process import RecorderProcess

        run_dir.mkdir(parents=True, exist_ok=True)
        recorder = RecorderProcess(track, rrd_path=str(rrd) if rrd else None, connect_url=args.rerun_connect)
    start = time.monotonic()
    try:
        with session(node_config) as s, Status("learner", unit="update") as status:
            def on_stats(row: dict) -> None:
                status.update(row["updates"], stored=row["stored"], updates_s=row["updates_per_s"],
                              version=row["policy_version"], lag=row["lag_p50"])

            with LearnerNode(s, node_config.fleet_keys, run_dir, config, recorder=recorder,
                             on_stats=on_stats) as node:
                resumed = node.resumed_from is not None     # the latest checkpoint, or the one before if damaged
                print(f"viable learner: fleet {node_config.fleet!r}, "
                      + (f"resumed from {run_dir / node.resumed_from} (version {node.version}, "
                         f"{len(node.replay)} transitions)" if resumed else f"a new run in {run_dir}")
                      + (f", recording to {rrd}" if rrd else "") + "; Ctrl-C to stop", file=sys.stderr,
                      flush=True)
                figures = node.run(stop)
                summary = json.loads(json.dumps({"fleet": node_config.fleet, "run_dir": str(run_dir),
                                                 "resumed": resumed, "recording": str(rrd) if rrd else None,
                                                 "map": map_name(source),
                                                 "wall_s": round(time.monotonic() - start, 2), **figures},
                                                default=float))
                # written before the node and the session close: a close that hangs loses no figure
                write_json(run_dir / "learner.json", summary)
    finally:
        if recorder is not None:
            recorder.close()
            if args.record:
                write_json(rrd.with_suffix(".json"), recorder.stats.as_dict())
    if args.json:
        emit_json(summary)
    else:
        print(f"learner: {summary['transitions_stored']} transitions from {len(summary['by_car'])} car(s), "
              f"{summary['learner_updates']} updates, policy version {summary['policy_version']}, "
              f"lag p50 {summary['policy_lag']['p50']} -> {run_dir}")
    return 0
