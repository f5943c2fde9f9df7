"""The paper's claim, measured: under the supervisor, agents meant to break it never crash.

    python benchmarks/supervisor_safety.py [--maps DIR] [--steps N] [--ablation-steps M] [--workers W]

For the built-in track and f1_aut, f1_esp, f1_gbr, f1_mco, the `random` and `bang-bang`
agents drive N steps (default 100,000) under the supervisor with the default kernel, on

- the nominal car (the model the kernel was built with): no collision and no emergency
  are allowed;
- a faulty car: pose noise sigma = 0.02 m and tyre friction 10 % below the model's: no
  collision is allowed (emergencies, when the noisy pose lands outside the kernel, are
  counted).

With --ablation-steps M > 0 the same agents also drive M steps on the nominal car with
one fix taken away at a time, to show what each one stops:

- `paper`: the paper's kernel (`KernelParams.paper()`: the steering takes a mode's angle
  at once, 0.1 s transitions);
- `steering-0.1s`: steering in the state, but 0.1 s transitions (heading bins round a
  full-lock turn up);
- `one-check`: the default kernel, but the supervisor checks only the state after 0.1 s.

Prints one JSON object; runs are spread over W processes.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import time
from pathlib import Path

MAPS = ("builtin", "f1_aut", "f1_esp", "f1_gbr", "f1_mco")
CONDITIONS = {"nominal": {}, "faulty": {"pose_noise": 0.02, "friction_scale": 0.9}}
# variant: (kernel parameters, supervisor config), as keyword arguments
VARIANTS = {"default": ({}, {}), "paper": ("paper", {}), "steering-0.1s": ({"period": 0.1, "checks": 2}, {}),
            "one-check": ({}, {"second_check": False})}


def _track(maps_dir: str, name: str):
    from shared.builtin_track import builtin_track
    from shared.track import load_track

    return builtin_track() if name == "builtin" else load_track(Path(maps_dir) / name / f"{name}.yaml")


def run_one(job: dict) -> dict:
    from kernels import KernelParams, build_kernel
    from vehicle.drivers import make_driver
    from vehicle.sim import SimCar, SimConfig
    from vehicle.sim.drive import drive
    from vehicle.supervisor import Supervisor, SupervisorConfig

    track = _track(job["maps"], job["map"])
    kernel_kw, supervisor_kw = VARIANTS[job["variant"]]
    params = KernelParams.paper() if kernel_kw == "paper" else KernelParams(**kernel_kw)
    start = time.perf_counter()
    kernel = build_kernel(track, params)
    build_s = time.perf_counter() - start
    car = SimCar(track, SimConfig(**CONDITIONS[job["condition"]]))
    result = drive(car, make_driver(job["agent"], track, seed=job["seed"]), job["steps"], seed=job["seed"],
                   supervisor=Supervisor(kernel, track, config=SupervisorConfig(**supervisor_kw)))
    keep = ("steps", "collisions", "laps", "interventions", "interventions_per_lap", "emergencies",
            "agent_action_fraction", "reasons", "wall_s")
    return {"map": job["map"], "agent": job["agent"], "condition": job["condition"], "variant": job["variant"],
            "kernel_build_s": round(build_s, 2), "safe_fraction": round(kernel.safe_states / kernel.n_states, 4),
            **{k: result[k] for k in keep}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(Path(__file__).resolve().parents[2] / "shared" / "maps"))
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--ablation-steps", type=int, default=20_000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    maps = [m for m in MAPS if m == "builtin" or (Path(args.maps) / m / f"{m}.yaml").is_file()]
    agents = ("random", "bang-bang")
    jobs = [{"maps": args.maps, "map": m, "agent": a, "condition": c, "variant": "default", "steps": args.steps,
             "seed": 1 + i} for i, (m, a, c) in enumerate((m, a, c) for m in maps for a in agents for c in CONDITIONS)]
    if args.ablation_steps > 0:
        jobs += [{"maps": args.maps, "map": m, "agent": a, "condition": "nominal", "variant": v,
                  "steps": args.ablation_steps, "seed": 1} for v in VARIANTS if v != "default"
                 for m in maps for a in agents]
    jobs.sort(key=lambda j: -j["steps"])                 # long runs first: the pool finishes together
    start = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        runs = pool.map(run_one, jobs, chunksize=1)
    ours = [r for r in runs if r["variant"] == "default"]
    print(json.dumps({
        "benchmark": "supervisor_safety", "python": platform.python_version(), "machine": platform.machine(),
        "steps_per_run": args.steps, "conditions": CONDITIONS,
        "claim": {"collisions": 0, "emergencies_on_the_nominal_car": 0},
        "collisions": sum(r["collisions"] for r in ours),
        "emergencies_nominal": sum(r["emergencies"] for r in ours if r["condition"] == "nominal"),
        "emergencies_faulty": sum(r["emergencies"] for r in ours if r["condition"] == "faulty"),
        "steps": sum(r["steps"] for r in ours),
        "ablations": {v: {k: sum(r[k] for r in runs if r["variant"] == v) for k in ("steps", "collisions", "emergencies")}
                      for v in VARIANTS if v != "default"},
        "wall_s": round(time.perf_counter() - start, 1),
        "runs": runs,
    }))


if __name__ == "__main__":
    main()
