"""Does a racing kernel's promise hold for the continuous car?  Drive the shared vehicle
model under nothing but the kernel's own modes and count the periods where it does not.

    python benchmarks/race_kernel_drive.py [--maps DIR] [--periods N] [--seed S]

Per map and agent, the car starts at the track's start pose at the lowest level and
drives N periods of 0.2 s.  Each period the agent ranks the modes of the car's state
(`random`: in random order; `full-speed`: accelerate, then hold, then brake, steering at
random); the first whose rollout of the model - from the car's real state, with the yaw
rate and slip the last period left, which the kernel's state leaves out - touches no
wall at any physics step (the footprint test the simulator uses) and ends in a kernel
state is driven.  The model is the simulator, so a driven mode never collides; what can
fail is the kernel's promise: a period where the car is in the kernel and *no* mode
passes ("no safe mode": the car then brakes as hard as it can, straight ahead; a
collision can only happen then).  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from kernels import KernelParams, build_kernel, contains
from kernels.params import speed_level_index
from shared.collision import footprint_collides
from shared.jit import jit
from shared.track import load_track
from shared.vehicle_model import INTEGRATORS, SPEED, STEER, X, Y, YAW, rollout, steady_state

MAPS = ("f1_aut", "f1_esp", "f1_gbr", "f1_mco")


@jit
def _clear_and_viable(lut, dist, res, frame, state, steer, command, p, dt, n, integrator):
    """(the rollout touches no wall at any step, its end is a kernel state, the end state)."""
    points = rollout(state, steer, command, p, dt, n, integrator)
    ox, oy, c, s, yaw0, a, b = frame
    for i in range(n):
        dx, dy = points[i, X] - ox, points[i, Y] - oy
        if footprint_collides(dist, res, c * dx + s * dy, -s * dx + c * dy, points[i, YAW] - yaw0, a, b):
            return False, False, points[n - 1]
    end = points[n - 1]
    return True, contains(lut, end[X], end[Y], end[YAW], end[STEER], end[SPEED]), end


def speed_commands(params: KernelParams, p) -> np.ndarray:
    """[level, choice]: the command that takes a straight car from the level to the next one
    down / the same / the next one up at the end of the period (the table's bisection)."""
    levels = params.speed_levels()
    out = np.full((len(levels), 3), np.nan)
    for v in range(len(levels)):
        for d in range(3):
            w = v + d - 1
            if not 0 <= w < len(levels):
                continue
            if w == v:
                out[v, d] = levels[v]
                continue
            lo, hi = (levels[w], levels[w] + 40.0) if w > v else (levels[w] - 40.0, levels[w])
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                end = rollout(steady_state(0, 0, 0, levels[v], 0.0, p), 0.0, mid, p, 0.01, 20, 0)[-1, SPEED]
                lo, hi = (mid, hi) if end < levels[w] else (lo, mid)
            out[v, d] = 0.5 * (lo + hi)
    return out


def drive(kernel, track, agent: str, periods: int, rng: np.random.Generator) -> dict:
    params, vehicle = kernel.params, kernel.vehicle
    p = vehicle.array()
    levels, angles = params.speed_levels(), params.mode_angles()
    commands = speed_commands(params, p)
    ox, oy, yaw0 = track.origin
    frame = (ox, oy, math.cos(yaw0), math.sin(yaw0), yaw0, vehicle.length / 2, vehicle.width / 2)
    dist, res, n, integrator = track.distance, track.resolution, params.physics_steps, INTEGRATORS[params.integrator]
    x, y, yaw = track.start_pose()
    car = steady_state(x, y, yaw, levels[0], 0.0, p)
    counts = {"periods": periods, "no_safe_mode": 0, "outside_kernel": 0, "collisions": 0}
    speeds = np.zeros(len(levels), dtype=np.int64)
    M = params.modes
    for _ in range(periods):
        v = speed_level_index(car[SPEED], levels)
        inside = contains(kernel.lut, car[X], car[Y], car[YAW], car[STEER], car[SPEED])
        if not inside:
            counts["outside_kernel"] += 1
        order = rng.permutation(3 * M)
        if agent == "full-speed":
            order = order[np.argsort(-(order // M), kind="stable")]          # up, then hold, then down
        chosen = None
        for m in order:
            d, u = divmod(int(m), M)
            if v < 0 or not np.isfinite(commands[v, d]) or abs(angles[u] - car[STEER]) > vehicle.sv_max * params.period:
                continue
            clear, viable, end = _clear_and_viable(kernel.lut, dist, res, frame, car, angles[u], commands[v, d], p,
                                                   params.physics_dt, n, integrator)
            if clear and viable:
                chosen = end
                break
        if chosen is None:
            if inside:
                counts["no_safe_mode"] += 1
            clear, _, chosen = _clear_and_viable(kernel.lut, dist, res, frame, car, 0.0, -10.0, p, params.physics_dt,
                                                 n, integrator)
            if not clear:
                counts["collisions"] += 1
                x, y, yaw = track.start_pose()                        # put back at the start
                chosen = steady_state(x, y, yaw, levels[0], 0.0, p)
        car = chosen.copy()
        level = speed_level_index(car[SPEED], levels)
        speeds[max(level, 0)] += 1
    counts["share_at_level"] = {f"{levels[i]:g}": round(float(speeds[i] / periods), 4) for i in range(len(levels))}
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(Path(__file__).resolve().parents[2] / "shared" / "maps"))
    ap.add_argument("--periods", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speeds", default=None, help="speed levels, comma separated (default: the racing levels)")
    ap.add_argument("--only", default=None, help="one map")
    args = ap.parse_args()
    load_before = os.getloadavg()
    start = time.time()
    results = {}
    params = KernelParams.race() if args.speeds is None else KernelParams.race(
        speeds=tuple(float(v) for v in args.speeds.split(",")))
    for name in MAPS if args.only is None else (args.only,):
        path = Path(args.maps) / name / f"{name}.yaml"
        if not path.is_file():
            continue
        track = load_track(path)
        kernel = build_kernel(track, params)
        results[name] = {agent: drive(kernel, track, agent, args.periods, np.random.default_rng(args.seed))
                         for agent in ("random", "full-speed")}
    print(json.dumps({"benchmark": "race_kernel_drive", "params": params.to_dict(),
                      "periods": args.periods, "seed": args.seed, "wall_s": round(time.time() - start, 1),
                      "load_average": {"before": [round(v, 2) for v in load_before],
                                       "after": [round(v, 2) for v in os.getloadavg()]},
                      "maps": results}))


if __name__ == "__main__":
    main()
