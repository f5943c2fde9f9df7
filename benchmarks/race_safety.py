"""The racing supervisor, judged: agents meant to break it drive the car up to 8 m/s under
the default racing kernel, and the raceline agent races under it.

    python benchmarks/race_safety.py [--maps DIR] [--tracks NAME ...] [--steps N] [--workers W]
                                     [--race-grip F]

For the built-in track and every track of `--tracks` found in DIR (the paper maps and
BrandsHatch by default; any track of the f1tenth_racetracks layout, `<T>/<T>_map.yaml`, runs
the same way), the kernel is `KernelParams.race()` built for the track, and:

- `random` (uniform steering and speed every step), `bang-bang` (full lock at top speed,
  switching sides at random) and `full-speed` (top speed, random steering) drive N steps
  (default 100,000) under the supervisor, on the nominal car (no collision, no emergency
  allowed) and on a faulty one (pose noise 0.02 m, tyre friction -10 %, the pose 25 ms
  old - rounded to the simulator's 0.01 s steps: 0.03 s -, a steering delay of 2 physics
  steps, and a gyro's yaw rate, as old as the pose, with 0.05 rad/s noise: no collision
  allowed);
- `raceline` (pure pursuit on the raceline at its speed profile) drives `--race-steps`
  steps without the supervisor and again under it, on the nominal car: the share of its own
  lap speed it keeps, and the interventions per lap (bars: >= 98 %, <= 1).

A car the supervisor has braked to a stop for 5 s is put back at the start and counted as
a stall (vehicle/sim/drive.py).  `--race-grip` sets the share of the friction every check is
also made on (`SupervisorConfig.race_grip`), to measure what another margin buys and costs.
Prints one JSON object; one process per track and car.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import time
from pathlib import Path

from tracks import track_yaml
from vehicle.supervisor import SupervisorConfig

TRACKS = ("f1_aut", "f1_esp", "f1_gbr", "f1_mco", "BrandsHatch")
AGENTS = ("random", "bang-bang", "full-speed")
CONDITIONS = {"nominal": {}, "faulty": {"pose_noise": 0.02, "friction_scale": 0.9, "pose_latency": 0.025,
                                        "steer_delay": 2, "yaw_rate_noise": 0.05}}
# the faulty car's faults one at a time (--conditions), to see which one costs what
ONE_FAULT = {"pose-noise": {"pose_noise": 0.02}, "friction": {"friction_scale": 0.9},
             "pose-latency": {"pose_latency": 0.025}, "steer-delay": {"steer_delay": 2},
             "yaw-rate-noise": {"yaw_rate_noise": 0.05}}


def run_track(job: dict) -> dict:
    from kernels import KernelParams, build_kernel
    from shared.builtin_track import builtin_track
    from shared.track import load_track
    from vehicle.drivers import make_driver
    from vehicle.sim import SimCar, SimConfig
    from vehicle.sim.drive import drive
    from vehicle.supervisor import Supervisor

    track = builtin_track() if job["path"] is None else load_track(job["path"])
    start = time.perf_counter()
    kernel = build_kernel(track, KernelParams.race())
    build_s = time.perf_counter() - start
    supervisor = Supervisor(kernel, track, config=SupervisorConfig(race_grip=job["race_grip"]))
    lo, hi = supervisor.speed_range
    config = SimConfig(speed=lo, **{**CONDITIONS, **ONE_FAULT}[job["condition"]])
    keep = ("steps", "collisions", "emergencies", "stalls", "laps", "interventions_per_lap", "mean_speed_mps",
            "agent_action_fraction", "reasons", "wall_s")
    out = {"track": job["track"], "condition": job["condition"], "kernel_build_s": round(build_s, 2), "runs": {}}
    for i, agent in enumerate(AGENTS):
        result = drive(SimCar(track, config), make_driver(agent, track, seed=job["seed"] + i, speeds=(lo, hi)),
                       job["steps"], seed=job["seed"] + i, supervisor=supervisor)
        out["runs"][agent] = {k: result[k] for k in keep}
    if job["condition"] == "nominal" and track.raceline_path is not None and job["race_steps"] > 0:
        laps = {}
        for name, sup in (("alone", None), ("supervised", supervisor)):
            result = drive(SimCar(track, config), make_driver("raceline", track), job["race_steps"], seed=0,
                           supervisor=sup)
            timed = result["lap_times_s"][1:]           # the first lap starts from the centerline
            laps[name] = {"collisions": result["collisions"], "laps": len(timed),
                          "mean_lap_s": round(sum(timed) / len(timed), 3) if timed else None,
                          "mean_speed_mps": result["mean_speed_mps"]}
            if sup is not None:
                laps[name].update({k: result[k] for k in ("interventions_per_lap", "emergencies", "reasons")})
        a, s = laps["alone"]["mean_lap_s"], laps["supervised"]["mean_lap_s"]
        laps["lap_speed_kept"] = round(a / s, 4) if a and s else None
        out["raceline"] = laps
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(Path(__file__).resolve().parents[2] / "shared" / "maps"))
    ap.add_argument("--tracks", nargs="*", default=list(TRACKS), metavar="NAME")
    ap.add_argument("--no-builtin", action="store_true")
    ap.add_argument("--steps", type=int, default=100_000, help="steps per track, agent and car (default 100,000)")
    ap.add_argument("--race-steps", type=int, default=2000, help="raceline agent steps, each way (default 2000)")
    ap.add_argument("--conditions", nargs="*", default=list(CONDITIONS), choices=list(CONDITIONS) + list(ONE_FAULT))
    ap.add_argument("--race-grip", type=float, default=SupervisorConfig.race_grip,
                    help="the share of the friction every check is also safe on (default %(default)s)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    tracks = ([] if args.no_builtin else [("builtin", None)]) + \
        [(n, str(p)) for n in args.tracks if (p := track_yaml(args.maps, n)) is not None]
    jobs = [{"track": n, "path": p, "condition": c, "steps": args.steps, "race_steps": args.race_steps,
             "seed": 10 * i, "race_grip": args.race_grip} for i, (n, p) in enumerate(tracks) for c in args.conditions]
    load_before = os.getloadavg()
    start = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(run_track, jobs, chunksize=1)
    runs = [r for res in results for r in res["runs"].values()]
    nominal = [r for res in results if res["condition"] == "nominal" for r in res["runs"].values()]
    race = {res["track"]: res["raceline"] for res in results if "raceline" in res}
    print(json.dumps({
        "benchmark": "race_safety", "python": platform.python_version(), "machine": platform.machine(),
        "cpus": os.cpu_count(), "load_before": [round(v, 2) for v in load_before],
        "load_after": [round(v, 2) for v in os.getloadavg()],
        "steps_per_run": args.steps, "race_grip": args.race_grip,
        "conditions": {c: {**CONDITIONS, **ONE_FAULT}[c] for c in args.conditions},
        "agents": AGENTS,
        "bars": {"collisions": 0, "emergencies_nominal": 0, "raceline_lap_speed_kept_min": 0.98,
                 "raceline_interventions_per_lap_max": 1},
        "collisions": {c: sum(r["collisions"] for res in results if res["condition"] == c for r in res["runs"].values())
                       for c in args.conditions},
        "emergencies_nominal": sum(r["emergencies"] for r in nominal),
        "emergencies_faulty": sum(r["emergencies"] for res in results if res["condition"] == "faulty"
                                  for r in res["runs"].values()),
        "stalls": sum(r["stalls"] for r in runs),
        "steps": sum(r["steps"] for r in runs),
        "raceline": {t: {"lap_speed_kept": v["lap_speed_kept"],
                         "interventions_per_lap": v["supervised"]["interventions_per_lap"]} for t, v in race.items()},
        "wall_s": round(time.perf_counter() - start, 1),
        "tracks": results,
    }))


if __name__ == "__main__":
    main()
