"""`viable train --sim`: the main job — a learner process and simulated cars over Zenoh,
in real time, until the agent drives two supervisor-free laps (or a step limit), then 20
laps without the supervisor.  `--inline` runs actor and learner in one deterministic
process, as fast as the CPU allows.  Both resume the run RUN_DIR holds, and both save
what was learned when stopped (Ctrl-C, SIGTERM: exit 130).

Every flag maps onto the run's `TrainConfig` in one place (`train_config`); a flag that
one mode cannot honour is refused there, never ignored.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading

from shared.recipes import RACING, RECIPES, describe
from viable.commands.common import (Parser, Status, add_map_argument, add_recording_arguments, emit_json,
                                    non_negative_float, non_negative_int, positive_float, positive_int, racing,
                                    speed_arg, track_source, writable_dir)

DISTRIBUTED_STEPS, INLINE_STEPS, BASELINE_STEPS, RACE_STEPS = 6000, 3000, 40000, 10000
DISTRIBUTED_ONLY = {"actors": "--actors", "speedup": "--speedup", "flow_window": "--flow-window",
                    "clean_laps": "--clean-laps", "record": "--no-recording", "rerun_connect": "--rerun-connect"}


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Train a TD3 steering policy on the simulated car, under the viability-kernel "
                           "supervisor (the paper's method) or, with --inline --baseline, conventional "
                           "crash-and-reset TD3.  A RUN_DIR that holds a run is resumed.")
    p.add_argument("--sim", action="store_true", help="train on the simulated car (the only trainer here)")
    p.add_argument("--inline", action="store_true",
                   help="actor and learner in one process, synchronously, as fast as the CPU allows")
    add_map_argument(p)
    p.add_argument("--steps", type=positive_int, default=None,
                   help=f"agent steps (0.1 s each), per car (default: {DISTRIBUTED_STEPS}, stopping at --clean-laps; "
                        f"--inline {INLINE_STEPS}, --inline --baseline {BASELINE_STEPS})")
    p.add_argument("--seed", type=int, default=0, help="seed of the whole run (default: 0)")
    p.add_argument("--baseline", action="store_true",
                   help="conventional TD3: no supervisor, progress reward, crash -> reset to the start (--inline only)")
    p.add_argument("--race", action="store_true",
                   help=f"learn speed as well as steering, under the map's racing kernel (or --kernel K, a racing "
                        f"one): the {RACING} recipe, its speed range the kernel's (default: {RACE_STEPS} steps, "
                        f"no stop at --clean-laps)")
    p.add_argument("--kernel", metavar="M.kernel", default=None,
                   help="viability kernel for the supervisor (default: build one for the map, cached)")
    p.add_argument("--recipe", choices=tuple(RECIPES), default=None,
                   help=f"{describe()}; --baseline defaults to paper")
    p.add_argument("--updates-per-step", type=non_negative_float, default=None, metavar="X",
                   help="TD3 updates per agent step (over the recipe's)")
    p.add_argument("--n-step", type=positive_int, default=None, metavar="N", help="n-step returns (over the recipe's)")
    p.add_argument("--counterfactuals", type=non_negative_int, default=None, metavar="K",
                   help="candidate actions the supervisor labels per step (over the recipe's)")
    p.add_argument("--critics", type=critics, default=None, metavar="N",
                   help="critics in the ensemble (default: 2, TD3's twins; more: REDQ-style)")
    p.add_argument("--random-steps", type=non_negative_int, default=None, metavar="N",
                   help="uniform random actions for the first N steps (default: 0)")
    p.add_argument("--speed", type=speed_arg, default=None, help="constant speed, m/s (default: 2.0; not with --race)")
    p.add_argument("--eval-laps", type=non_negative_int, default=None, metavar="N",
                   help="then drive the policy N laps without the supervisor (0: skip; default: 20, --inline 0)")
    p.add_argument("--out", metavar="RUN_DIR", default=None,
                   help="where the policy, checkpoint, logs and summary.json go; a run there is resumed "
                        "(default: runs/<map>-<mode>-s<seed>)")
    dist = p.add_argument_group("distributed only (not with --inline)")
    dist.add_argument("--actors", type=positive_int, default=None, metavar="N",
                      help="simulated cars feeding one learner (default: 1)")
    dist.add_argument("--speedup", type=positive_float, default=None, metavar="X",
                      help="run the simulated cars X times faster than real time (default: 1)")
    dist.add_argument("--flow-window", type=non_negative_int, default=None, metavar="N",
                      help="a car faster than real time pauses while more than N of its transitions are not yet "
                           "stored at the learner, so it runs only as fast as the learner takes them (0: never "
                           "pause; default: sized for --actors when --speedup > 1, else 0)")
    dist.add_argument("--clean-laps", type=non_negative_int, default=None, metavar="N",
                      help="stop once a car drives N laps in a row without an intervention, the last of them on "
                           "one set of weights, which are exported (0: run all steps; default: 2)")
    add_recording_arguments(dist)
    dist.set_defaults(record=None)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    return p


def critics(text: str) -> int:
    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"must be >= 2 (TD3's twins), got {value}")
    return value


def train_config(args):
    """The run's TrainConfig from the flags: the recipe, and each flag over it."""
    from learner.config import TrainConfig
    from shared.errors import InputError

    if args.baseline:
        for flag, value in (("--kernel", args.kernel), ("--counterfactuals", args.counterfactuals or None)):
            if value is not None:
                raise InputError(flag, "the baseline trains without the supervisor; leave it out with --baseline")
    race = racing(args)
    recipe = args.recipe or (RACING if race else "paper" if args.baseline else "fast")
    actor = {k: v for k, v in (("speed", args.speed), ("counterfactuals", args.counterfactuals),
                                ("random_steps", args.random_steps)) if v is not None}
    td3 = {k: v for k, v in (("updates_per_step", args.updates_per_step), ("n_step", args.n_step),
                             ("n_critics", args.critics)) if v is not None}
    steps = args.steps or (RACE_STEPS if race and not args.baseline else DISTRIBUTED_STEPS if not args.inline
                           else BASELINE_STEPS if args.baseline else INLINE_STEPS)
    eval_laps = args.eval_laps if args.eval_laps is not None else (0 if args.inline else 20)
    return TrainConfig.from_recipe(recipe, baseline=args.baseline, actor=actor, td3=td3, steps=steps,
                                   seed=args.seed, eval_laps=eval_laps)


def run(args) -> int:
    from pathlib import Path

    from shared.errors import InputError

    if not args.sim:
        raise InputError("--sim", "only simulated training exists here; give --sim (the real car trains with "
                                  "viable actor and viable learner)")
    if args.inline:
        given = [flag for name, flag in DISTRIBUTED_ONLY.items() if getattr(args, name) is not None]
        if given:
            raise InputError(given[0], "runs only in the distributed mode; leave it out with --inline")
    elif args.baseline:
        raise InputError("--baseline", "the baseline crashes by design; it trains only with --inline")
    source = track_source(args)
    config = train_config(args)
    mode = ("baseline" if config.baseline else "supervised" if args.inline else "distributed") + \
        ("-race" if config.racing else "")
    name = Path(source.map).stem if source.map else "builtin"
    out = Path(args.out) if args.out else Path("runs") / f"{name}-{mode}-s{args.seed}"
    writable_dir(out, "--out")
    track = source.load()
    if args.inline:
        with _stop_on_signals() as stop:
            summary = _inline(args, config, track, out, stop)
    else:                                   # it stops its nodes itself on SIGINT / SIGTERM
        summary = _distributed(args, config, source, out)
    if summary.get("interrupted"):
        done = summary.get("steps", 0)
        print(f"viable train: interrupted after {done} steps; what was learned is in {out} "
              f"(run the same command to resume)", file=sys.stderr)
        if args.json:
            emit_json(summary)
        return 130
    if args.json:
        emit_json(summary)
    else:
        print(_result_line(summary, out), file=sys.stdout)
    return 0


@contextlib.contextmanager
def _stop_on_signals():
    """Ctrl-C and SIGTERM end the run at the next step boundary, where it saves what it
    learned (the handlers before are back afterwards)."""
    from shared.zenoh_session import SignalSafeEvent

    stop = SignalSafeEvent()
    before = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def _inline(args, config, track, out, stop) -> dict:
    from learner.inline import resume_point, train_inline

    supervisor = None
    if not config.baseline:
        from vehicle.supervisor import supervisor_for

        _stage("checking the kernel" if args.kernel else "loading the map's kernel (built and cached on first use)")
        supervisor = supervisor_for(track, args.kernel, speed=config.actor.speed, on_stage=_stage, race=config.racing)
        config = config.over_speeds(supervisor.speed_range)
    at = resume_point(out, config)
    if at is not None:
        _stage(f"resuming the run in {out} at step {at} of {config.steps}")
    _stage("starting (a first run compiles the simulator and the supervisor: about 30 s)")
    with Status(f"train {'baseline' if config.baseline else 'supervised'}", total=config.steps) as status, \
            _EvalProgress(config.eval_laps, status, stop) as on_lap:
        def on_step(step, row):
            status.update(step, laps=row["laps"], interventions_20=row["interventions"], crashes_20=row["crashes"],
                          version=row["policy_version"])
        return train_inline(track, config, supervisor, out, on_step, stop=stop, on_lap=on_lap)


class _EvalProgress:
    """The evaluation's laps on stderr: the training's Status closes, one for the laps
    opens.  A stop (Ctrl-C: `stop` set) ends the evaluation, the run already saved."""

    def __init__(self, laps: int, training: Status, stop: threading.Event | None = None):
        self.laps, self.training, self.stop, self.status, self.done = laps, training, stop, None, []

    def __call__(self, lap) -> None:
        if self.stop is not None and self.stop.is_set():
            raise KeyboardInterrupt
        if self.status is None:
            self.training.close()
            self.status = Status("eval", total=self.laps, unit="lap")
        self.done.append(lap.completed)
        self.status.update(len(self.done), completed=sum(self.done))

    def __enter__(self) -> "_EvalProgress":
        return self

    def __exit__(self, *exc) -> None:
        if self.status is not None:
            self.status.close()


def _distributed(args, config, source, out) -> dict:
    from learner.distributed import DistributedConfig, train_distributed

    d = DistributedConfig()
    cfg = DistributedConfig(train=config, track=source, kernel=args.kernel,
                            # racing runs its steps: clean laps come long before fast ones
                            clean_laps=(0 if config.racing else d.clean_laps) if args.clean_laps is None
                            else args.clean_laps,
                            actors=args.actors or d.actors, speedup=args.speedup or d.speedup,
                            record=d.record if args.record is None else args.record,
                            rerun_connect=args.rerun_connect, flow_window=args.flow_window)  # None: sized for the cars
    if (out / "checkpoint.pt").is_file():
        _stage(f"resuming the run in {out}: the learner carries on from its checkpoint, the cars start again")
    cars: dict = {}
    learner: dict = {}
    window: dict = {}
    # a bar, or a line every 10 s in a log
    with Status("train", total=config.steps * cfg.actors) as status, _EvalProgress(config.eval_laps, status) as lap:
        def on_status(who, row):
            if who == "run":
                status.note(row["stage"])
            elif who == "eval":
                lap(row)
            elif who == "learner" and "resumed_from" in row:           # the learner node is up
                if row["resumed_from"]:
                    status.note(f"the learner resumed from {out / row['resumed_from']} (version {row['version']}, "
                                f"{row['stored']} transitions)")
                status.note("the cars are starting (a first run compiles the simulator: about 30 s)")
            else:
                if who == "learner":
                    learner.update(row)
                else:
                    prev = cars.get(who, {"step": 0, "interventions": 0})
                    window[who] = row["interventions"] - prev["interventions"]
                    cars[who] = row
                status.update(sum(c["step"] for c in cars.values()), laps=sum(c["laps"] for c in cars.values()),
                              int_per_20=2 * sum(window.values()), version=learner.get("policy_version", 0),
                              lag=learner.get("lag_p50", 0), updates_s=learner.get("updates_per_s", 0))
        return train_distributed(cfg, out, on_status)


def _stage(text: str) -> None:
    print(f"viable train: {text}", file=sys.stderr, flush=True)


def _result_line(summary: dict, out) -> str:
    s = summary
    if "control_period_ms" in s:
        cp, wl = s["control_period_ms"], s["weight_latency_ms"]
        line = (f"{s['map']}: {s['steps']} steps in {s['wall_s']} s over Zenoh, {s['laps']} laps, "
                f"{s['interventions']} interventions, {s['collisions']} collisions; control period p99 "
                f"{cp['p99']} ms, weights in use p50 {wl['p50']} ms, lag p50 {s['policy_lag']['p50']} -> {out}")
    else:
        line = (f"{s['map']} {s['mode']} seed {s['seed']}: {s['steps']} steps in {s['wall_s']} s, {s['laps']} laps, "
                f"{s['interventions']} interventions, {s['crashes']} crashes, {s['learner_updates']} updates -> {out}")
    e = s.get("eval")
    if e:
        lap = f"mean lap {e['mean_lap_time_s']} s" if e.get("mean_lap_time_s") is not None else "no lap completed"
        line += f"\neval without the supervisor: {e['laps_completed']}/{e['laps']} laps, {lap}"
    return line
