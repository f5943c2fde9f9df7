"""Stable-Baselines3's TD3, at its defaults, under `SupervisedEnv`, beside our own TD3 with
the `fast` recipe, trained the same number of steps on the same map.

    python benchmarks/sb3_side_by_side.py [--map M.yaml] [--seeds 0,1,2] [--steps 3000,10000]
                                          [--laps 20] [--jobs 1] [--out runs/sb3]

Both train under the map's default kernel with the supervised reward (0 a step, -1 and
the end of the episode for an action the supervisor replaces; the car drives on).  SB3
sees that only through the Gymnasium contract (`viable/F1TenthSupervised-v0`); ours is
`viable train --sim --inline`'s loop.  Each method trains once per seed for the largest
step count, keeping the policy at every other count (SB3: the model; ours: the averaged
actor, what `fast` deploys), and each policy then drives `--laps` laps **without** the
supervisor, as reproduce.py evaluates.  Crashes while training are counted from the
simulator's collision flag.  Prints one JSON object: per method and step count the
success rate (mean and worst seed), the mean lap time, and the training's crashes and
interventions, with pure pursuit's lap time for scale.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

MAPS_DIR = Path(__file__).resolve().parents[2] / "shared" / "maps"
METHODS = ("sb3-td3", "fast")


def run_sb3(map_file: str, seed: int, steps: tuple[int, ...], laps: int, out: str) -> dict:
    """SB3's TD3 with every default, under the registered supervised env."""
    import gymnasium
    import torch
    from stable_baselines3 import TD3
    from stable_baselines3.common.callbacks import BaseCallback

    import viable  # noqa: F401  (registers the envs)
    from learner.evaluate import evaluate

    torch.set_num_threads(1)
    env = gymnasium.make("viable/F1TenthSupervised-v0", map=map_file)
    track = env.unwrapped.track
    folder = Path(out) / f"{track.name}-sb3-td3-s{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    marks: dict[int, dict] = {}

    class Snapshots(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps in steps:
                self.model.save(folder / f"step_{self.num_timesteps}")
                marks[self.num_timesteps] = {"crashes": env.get_wrapper_attr("collisions"),
                                             "interventions": env.get_wrapper_attr("interventions"),
                                             "wall_s": round(time.perf_counter() - t0, 1)}
            return True

    t0 = time.perf_counter()
    model = TD3("MlpPolicy", env, seed=seed, verbose=0)
    model.learn(total_timesteps=max(steps), callback=Snapshots())
    record = {"method": "sb3-td3", "seed": seed, "evals": {}}
    for n in steps:
        policy = TD3.load(folder / f"step_{n}", device="cpu")

        def drive(sensors, policy=policy):
            return float(policy.predict(sensors.observation(), deterministic=True)[0][0])

        ev = evaluate(track, drive, laps=laps, seed=seed).summary
        record["evals"][str(n)] = {**_lap_summary(ev), **marks[n]}
    return record


def run_fast(map_file: str, seed: int, steps: tuple[int, ...], laps: int, out: str) -> dict:
    """Our TD3 with the fast recipe, as `viable train --sim --inline` runs it."""
    import torch

    from learner.config import TrainConfig
    from learner.evaluate import evaluate, policy_driver
    from learner.inline import train_inline
    from shared.policy import NumpyPolicy, load_policy
    from shared.track import load_track
    from vehicle.supervisor import supervisor_for

    torch.set_num_threads(1)
    track = load_track(map_file)
    folder = Path(out) / f"{track.name}-fast-s{seed}"
    every = min(steps)
    config = TrainConfig.from_recipe("fast", steps=max(steps), seed=seed, snapshot_every=every)
    marks: dict[int, dict] = {}
    t0 = time.perf_counter()
    crashes = interventions = 0

    def on_step(n: int, row: dict) -> None:
        nonlocal crashes, interventions
        crashes, interventions = crashes + row["crashes"], interventions + row["interventions"]
        if n in steps:
            marks[n] = {"crashes": crashes, "interventions": interventions,
                        "wall_s": round(time.perf_counter() - t0, 1)}

    if folder.exists():                       # a new run each time (train_inline would resume it)
        import shutil
        shutil.rmtree(folder)
    train_inline(track, config, supervisor_for(track), folder, on_step=on_step)
    record = {"method": "fast", "seed": seed, "evals": {}}
    for n in steps:
        path = folder / "policy.npz" if n == max(steps) else folder / "policies" / f"step_{n:06d}.npz"
        ev = evaluate(track, policy_driver(NumpyPolicy(load_policy(path))), laps=laps, seed=seed).summary
        record["evals"][str(n)] = {**_lap_summary(ev), **marks[n]}
    return record


def _lap_summary(ev: dict) -> dict:
    return {k: ev[k] for k in ("laps_completed", "laps", "success_rate", "mean_lap_time_s", "collisions")}


def table(records: list[dict], steps: tuple[int, ...], pure_pursuit_lap: float) -> dict:
    """method -> steps -> success (mean, worst seed), mean lap time, crashes and interventions (sum over seeds)."""
    out = {}
    for method in METHODS:
        rows = [r for r in records if r["method"] == method]
        if not rows:
            continue
        out[method] = {}
        for n in steps:
            evs = [r["evals"][str(n)] for r in rows]
            times = [e["mean_lap_time_s"] for e in evs if e["mean_lap_time_s"] is not None]
            out[method][str(n)] = {
                "success_rate_mean": round(statistics.mean(e["success_rate"] for e in evs), 3),
                "success_rate_worst": round(min(e["success_rate"] for e in evs), 3),
                "mean_lap_time_s": round(statistics.mean(times), 2) if times else None,
                "lap_time_vs_pure_pursuit": round(statistics.mean(times) / pure_pursuit_lap, 4) if times else None,
                "crashes_while_training": sum(e["crashes"] for e in evs),
                "interventions_while_training": sum(e["interventions"] for e in evs),
                "seeds": len(evs),
            }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default=str(MAPS_DIR / "f1_aut" / "f1_aut.yaml"))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", default="3000,10000", help="comma-separated step counts to evaluate at")
    ap.add_argument("--laps", type=int, default=20)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (one core each)")
    ap.add_argument("--out", default="runs/sb3")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    steps = tuple(sorted(int(s) for s in args.steps.split(",")))
    methods = args.methods.split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad or not Path(args.map).is_file():
        raise SystemExit(f"sb3_side_by_side: error: {'--methods ' + str(bad) if bad else args.map + ': no such map'}")

    from kernels.cache import kernel_for
    from learner.evaluate import evaluate, pure_pursuit_driver
    from shared.track import load_track

    track = load_track(args.map)
    kernel_for(track)                                    # built (or found) once, before the workers
    pp = evaluate(track, pure_pursuit_driver(track), laps=1, seed=0).summary["mean_lap_time_s"]
    start = time.perf_counter()
    runners = {"sb3-td3": run_sb3, "fast": run_fast}
    jobs = [(runners[m], args.map, s, steps, args.laps, args.out) for m in methods for s in seeds]
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        records = list(pool.map(_call, jobs))
    print(json.dumps({
        "benchmark": "sb3_side_by_side",
        "python": platform.python_version(), "machine": platform.machine(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "map": track.name, "seeds": seeds, "steps": list(steps), "laps": args.laps,
        "pure_pursuit_lap_s": pp,
        "table": table(records, steps, pp),
        "runs": records,
        "wall_s": round(time.perf_counter() - start, 1),
    }))


def _call(job):
    fn, *rest = job
    return fn(*rest)


if __name__ == "__main__":
    main()
