"""`viable train --sim`: the main job — a learner process and simulated cars over Zenoh,
in real time, until the agent drives two supervisor-free laps (or a step limit).
`--inline` runs actor and learner in one deterministic process, as fast as the CPU allows."""

from __future__ import annotations

import argparse
import sys

from viable.commands.common import (Parser, Status, add_map_argument, add_recording_arguments, emit_json,
                                    load_map, map_name, non_negative_int, positive_int, progress)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Train a TD3 steering policy on the simulated car, under the viability-kernel "
                           "supervisor (the paper's method) or, with --baseline, conventional crash-and-reset TD3.")
    p.add_argument("--sim", action="store_true", help="train on the simulated car (the only trainer here)")
    p.add_argument("--inline", action="store_true",
                   help="actor and learner in one process, synchronously, as fast as the CPU allows")
    add_map_argument(p)
    p.add_argument("--steps", type=positive_int, default=None,
                   help="agent steps (0.1 s each) (default: 3000 supervised, 40000 --baseline)")
    p.add_argument("--seed", type=int, default=0, help="seed of the whole run (default: 0)")
    p.add_argument("--baseline", action="store_true",
                   help="conventional TD3: no supervisor, progress reward, crash -> reset to the start")
    p.add_argument("--kernel", metavar="M.kernel", default=None,
                   help="viability kernel for the supervisor (default: build one for the map, cached)")
    p.add_argument("--recipe", choices=("fast", "paper"), default=None,
                   help="fast: 4 updates/step, 10-step returns, 32 supervisor labels/step with a 0.1 rad margin, "
                        "asked with the heading a little off and valued by lap progress, averaged actor, spatial "
                        "smoothness, the greedy pull (default, supervised); "
                        "paper: the paper's settings (default with --baseline)")
    p.add_argument("--updates-per-step", type=float, default=None, metavar="X",
                   help="TD3 updates per agent step (fast: 4, paper: 2)")
    p.add_argument("--n-step", type=positive_int, default=None, metavar="N",
                   help="n-step returns (fast: 10, paper: 1)")
    p.add_argument("--counterfactuals", type=non_negative_int, default=None, metavar="K",
                   help="candidate actions the supervisor labels per step (fast: 32, paper: 0)")
    p.add_argument("--critics", type=positive_int, default=None, metavar="N",
                   help="critics in the ensemble (default: 2, TD3's twins; more: REDQ-style)")
    p.add_argument("--random-steps", type=non_negative_int, default=0, metavar="N",
                   help="uniform random actions for the first N steps (default: 0)")
    p.add_argument("--speed", type=float, default=2.0, help="constant speed, m/s (default: 2.0)")
    p.add_argument("--eval-laps", type=non_negative_int, default=0, metavar="N",
                   help="evaluate the final policy for N laps without the supervisor (default: 0, skip)")
    p.add_argument("--out", metavar="RUN_DIR", default=None,
                   help="where the policy, checkpoint, logs and summary.json go (default: runs/<map>-<mode>-s<seed>)")
    p.add_argument("--actors", type=positive_int, default=1, metavar="N",
                   help="simulated cars feeding one learner (distributed only; default: 1)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="X",
                   help="run the simulated cars X times faster than real time (distributed only; default: 1)")
    p.add_argument("--flow-window", type=non_negative_int, default=None, metavar="N",
                   help="a car faster than real time pauses while more than N of its transitions are not yet "
                        "stored at the learner, so it runs only as fast as the learner takes them (0: never pause; "
                        "default: sized for --actors when --speedup > 1, else 0; distributed only)")
    p.add_argument("--clean-laps", type=non_negative_int, default=2, metavar="N",
                   help="stop once a car drives N laps in a row without an intervention (0: run all steps; "
                        "distributed only; default: 2)")
    add_recording_arguments(p, " (distributed only)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    return p


def run(args) -> int:
    from pathlib import Path

    from shared.errors import InputError

    if not args.sim:
        raise InputError("--sim", "only simulated training exists here; give --sim (the real car trains with "
                                  "viable actor and viable learner)")
    if args.speed <= 0:
        raise InputError("--speed", f"must be > 0, got {args.speed}")
    if args.updates_per_step is not None and args.updates_per_step < 0:
        raise InputError("--updates-per-step", f"must be >= 0, got {args.updates_per_step}")

    from learner.inline import recipe_config, train_inline

    if args.critics is not None and args.critics < 2:
        raise InputError("--critics", f"must be >= 2, got {args.critics}")
    track = load_map(args.map)
    if not args.inline:
        return _run_distributed(args, track)
    mode = "baseline" if args.baseline else "supervised"
    recipe = args.recipe or ("paper" if args.baseline else "fast")
    out = Path(args.out) if args.out else Path("runs") / f"{Path(map_name(args.map)).stem}-{mode}-s{args.seed}"
    td3 = {k: v for k, v in (("updates_per_step", args.updates_per_step), ("n_step", args.n_step),
                             ("n_critics", args.critics)) if v is not None}
    train = {"counterfactuals": args.counterfactuals} if args.counterfactuals is not None else {}
    steps = args.steps or (40000 if args.baseline else 3000)
    config = recipe_config(recipe, steps=steps, seed=args.seed, baseline=args.baseline, speed=args.speed,
                           random_steps=args.random_steps, td3=td3, **train)
    supervisor = None
    if not args.baseline:
        from learner.supervision import load_supervisor
        supervisor = load_supervisor(track, args.kernel, speed=args.speed)

    with progress(steps, f"train {mode}") as bar:
        def on_step(step, row):
            bar.update(step - bar.n)
            bar.set_postfix(laps=row["laps"], interventions_20=row["interventions"], crashes_20=row["crashes"],
                            version=row["policy_version"], refresh=False)
        summary = train_inline(track, config, supervisor, out, on_step)
    summary["run_dir"] = str(out)
    summary["recipe"] = recipe
    if args.eval_laps:
        from learner.evaluate import evaluate, policy_driver
        from shared.atomic import write_json
        from shared.policy import NumpyPolicy, load_policy

        ev = evaluate(track, policy_driver(NumpyPolicy(load_policy(out))), laps=args.eval_laps, speed=args.speed,
                      seed=args.seed)
        summary["eval"] = ev.summary
        write_json(out / "summary.json", summary)
    if args.json:
        emit_json(summary)
    else:
        line = (f"{summary['map']} {mode} seed {args.seed}: {summary['steps']} steps in {summary['wall_s']} s, "
                f"{summary['laps']} laps, {summary['interventions']} interventions, {summary['crashes']} crashes, "
                f"{summary['learner_updates']} updates -> {out}")
        if "eval" in summary:
            e = summary["eval"]
            line += (f"\neval: {e['laps_completed']}/{e['laps']} laps, mean lap {e['mean_lap_time_s']} s "
                     f"(normalised {e['normalised_lap_time']})")
        print(line, file=sys.stdout)
    return 0


def _run_distributed(args, track) -> int:
    from pathlib import Path

    from learner.distributed import DistributedConfig, train_distributed
    from shared.errors import InputError

    if args.baseline:
        raise InputError("--baseline", "the baseline crashes by design; it trains only with --inline")
    if args.speedup <= 0:
        raise InputError("--speedup", f"must be > 0, got {args.speedup}")
    td3 = {k: v for k, v in (("updates_per_step", args.updates_per_step), ("n_step", args.n_step),
                             ("n_critics", args.critics)) if v is not None}
    cfg = DistributedConfig(map=args.map, kernel=args.kernel, steps=args.steps, clean_laps=args.clean_laps,
                            actors=args.actors, speedup=args.speedup, seed=args.seed, recipe=args.recipe or "fast",
                            eval_laps=args.eval_laps if args.eval_laps else 20, record=args.record,
                            rerun_connect=args.rerun_connect, td3=td3,
                            flow_window=args.flow_window)      # None: LocalRun's default for the cars
    out = Path(args.out) if args.out else Path("runs") / f"{Path(map_name(args.map)).stem}-distributed-s{args.seed}"
    cars: dict = {}
    learner: dict = {}
    window: dict = {}
    with Status("train", total=args.steps * args.actors) as status:     # a bar, or a line every 10 s in a log
        def on_status(who, row):
            if who == "learner":
                learner.update(row)
            else:
                prev = cars.get(who, {"step": 0, "interventions": 0})
                window[who] = row["interventions"] - prev["interventions"]
                cars[who] = row
            status.update(sum(c["step"] for c in cars.values()), laps=sum(c["laps"] for c in cars.values()),
                          int_per_20=2 * sum(window.values()), version=learner.get("policy_version", 0),
                          lag=learner.get("lag_p50", 0), updates_s=learner.get("updates_per_s", 0))
        summary = train_distributed(cfg, out, on_status)
    summary["run_dir"] = str(out)
    if summary["interrupted"]:
        print(f"interrupted: what was learned so far is in {out}", file=sys.stderr)
        if args.json:
            emit_json(summary)
        return 130
    if args.json:
        emit_json(summary)
    else:
        e = summary.get("eval", {})
        cp, wl = summary["control_period_ms"], summary["weight_latency_ms"]
        print(f"{summary['map']}: {summary['steps']} steps in {summary['wall_s']} s over Zenoh, "
              f"{summary['laps']} laps, {summary['interventions']} interventions, {summary['collisions']} collisions; "
              f"control period p99 {cp['p99']} ms, weights in use p50 {wl['p50']} ms, "
              f"lag p50 {summary['policy_lag']['p50']}; "
              f"eval {e.get('laps_completed')}/{e.get('laps')} laps -> {out}")
    return 0
