"""Distributed training's figures: timing on the car, learning, and a fleet.

    python benchmarks/distributed.py [--parts realtime,learning,fleet] [--seeds 0,1]
                                     [--learning-steps 3000] [--out runs/bench-distributed]

- `realtime`: one simulated car in real time (10 Hz), the learner training flat out,
  800 steps: the control period (p50/p99/max), how long after its publication a policy
  is in use on the car (p50/p99), the policy lag (learner version minus the version that
  chose each stored action, p50/max) and the wall time with its breakdown (start-up until
  the first step, driving, shutdown).
- `learning`: the same number of real-time steps distributed (`viable train --sim`) and
  in one process (`--inline`), same recipe and seed, each policy evaluated for 20 laps
  without the supervisor, on the built-in track, per seed.
- `fleet`: four cars on one learner, in real time and in burst mode (`--speedup 10`):
  transitions stored per second, transitions lost (produced - stored), updates/s.
Every process runs on this machine and talks over loopback TCP, as a car and a laptop
would over WiFi.  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def realtime(out: Path, steps: int = 800) -> dict:
    from learner.distributed import DistributedConfig, train_distributed

    s = train_distributed(DistributedConfig.from_recipe(steps=steps, clean_laps=0, flat_out=True, eval_laps=0),
                          out / "realtime")
    t = s["timeline_s"]
    return {"steps": s["steps"], "collisions": s["collisions"], "control_period_ms": s["control_period_ms"],
            "weight_latency_ms": s["weight_latency_ms"], "policy_lag": s["policy_lag"],
            "policy_version": s["policy_version"], "learner_updates": s["learner_updates"],
            "transitions_lost": s["transitions_produced"] - s["transitions_stored"],
            "wall_s": s["wall_s"],
            "breakdown_s": {"startup": t["drive"], "driving": round(t["cars_done"] - t["drive"], 2),
                            "shutdown": round(t["done"] - t["cars_done"], 2)}}


def learning(out: Path, seeds: list[int], steps: int, laps: int = 20) -> dict:
    from learner.distributed import DistributedConfig, train_distributed
    from learner.evaluate import evaluate, policy_driver
    from learner.config import TrainConfig
    from learner.inline import train_inline
    from vehicle.supervisor import supervisor_for
    from shared.builtin_track import builtin_track
    from shared.policy import NumpyPolicy, load_policy

    track = builtin_track()
    rows = []
    for seed in seeds:
        t0 = time.monotonic()
        cfg = DistributedConfig.from_recipe(steps=steps, clean_laps=0, seed=seed, eval_laps=laps, record=False)
        d = train_distributed(cfg, out / f"distributed-{seed}")
        d_wall = time.monotonic() - t0
        run_dir = out / f"inline-{seed}"
        t0 = time.monotonic()
        i = train_inline(track, TrainConfig.from_recipe("fast", steps=steps, seed=seed), supervisor_for(track),
                         run_dir)
        i_wall = time.monotonic() - t0
        ev = evaluate(track, policy_driver(NumpyPolicy(load_policy(run_dir))), laps=laps, seed=seed).summary
        rows.append({"seed": seed,
                     "distributed": {"success_rate": d["eval"]["success_rate"],
                                     "mean_lap_time_s": d["eval"]["mean_lap_time_s"],
                                     "interventions": d["interventions"], "collisions": d["collisions"],
                                     "updates": d["learner_updates"], "wall_s": round(d_wall, 1)},
                     "inline": {"success_rate": ev["success_rate"], "mean_lap_time_s": ev["mean_lap_time_s"],
                                "interventions": i["interventions"], "collisions": i["crashes"],
                                "updates": i["learner_updates"], "wall_s": round(i_wall, 1)}})
    return {"map": "builtin", "steps": steps, "laps": laps, "recipe": "fast", "runs": rows}


def fleet(out: Path, steps: int = 600) -> dict:
    from learner.distributed import DistributedConfig, train_distributed

    result = {}
    for speedup in (1.0, 10.0):
        name = f"x{speedup:g}"
        cfg = DistributedConfig.from_recipe(steps=steps, clean_laps=0, actors=4, speedup=speedup, eval_laps=0,
                                            record=False)
        s = train_distributed(cfg, out / f"fleet-{name}")
        learner = json.loads((out / f"fleet-{name}" / "learner.json").read_text())
        t = s["timeline_s"]
        driving = t["cars_done"] - t["drive"]
        result[name] = {"cars": 4, "steps_per_car": steps, "speedup": speedup,
                        "transitions_produced": s["transitions_produced"],
                        "transitions_stored": s["transitions_stored"],
                        "transitions_lost": s["transitions_produced"] - s["transitions_stored"],
                        "ingest_per_s": round(s["transitions_stored"] / driving, 1),
                        "updates_per_s": round(s["learner_updates"] / driving, 1),
                        "updates_per_car_step": round(s["learner_updates"] / s["steps"], 2),
                        "control_period_ms": s["control_period_ms"], "collisions": s["collisions"],
                        "policy_lag": s["policy_lag"], "learner_by_car": learner.get("by_car")}
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", default="realtime,learning,fleet")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--learning-steps", type=int, default=3000)
    p.add_argument("--out", default="runs/bench-distributed")
    args = p.parse_args()
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    parts = args.parts.split(",")
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "python": platform.python_version()}
    for part in parts:
        t0 = time.monotonic()
        if part == "realtime":
            result["realtime"] = realtime(out)
        elif part == "learning":
            result["learning"] = learning(out, [int(s) for s in args.seeds.split(",")], args.learning_steps)
        elif part == "fleet":
            result["fleet"] = fleet(out)
        else:
            p.error(f"unknown part {part!r}")
        print(f"{part}: {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
