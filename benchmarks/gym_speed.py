"""Gymnasium env speed: agent steps per second of the bare `SimCar`, the `F1TenthEnv`
and the `SupervisedEnv` (both as `gymnasium.make` builds them), side by side, on one core.

    python benchmarks/gym_speed.py [--map M.yaml] [--steps N] [--rounds R] [--block B]

Prints one JSON object.  Each drives the same steering sequence, recorded once from pure
pursuit under the supervisor: no driver's cost is timed, the bare car does not crash,
and the supervised env drives the same path (each recorded action is one the supervisor
lets through from that state).  They take turns block by block, `rounds` times over;
each reports its best (the sum over blocks of each block's best round: the least
disturbed by other work on a shared machine) and its median round.

`wrapper_cost` is the supervised env's time per step over the bare env's, less 1.  It is
split in two: `plumbing_cost`, the same wrapper around a supervisor that lets every
action through at no cost (what the wrapper itself adds), and the rest, the supervisor's
own check.  `supervisor_check_us` times the check alone on the same states, where it
runs warmer in the cache than between two scans.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402

import viable  # noqa: E402,F401  (registers the envs)
from shared.track import TrackSource  # noqa: E402
from vehicle.pure_pursuit import PurePursuit  # noqa: E402
from vehicle.sim import SimCar  # noqa: E402
from tracks import MAPS_DIR  # noqa: E402
from vehicle.sim.supervised_env import SupervisedEnv  # noqa: E402
from vehicle.supervisor import Decision  # noqa: E402

BAR_STEPS_PER_S, BAR_WRAPPER_COST = 5000, 0.10


def record_actions(env, track, steps: int) -> np.ndarray:
    """The steering the supervised `env` applied over `steps` steps of pure pursuit."""
    pp = PurePursuit(track)
    _, info = env.reset(seed=0)
    out = np.empty(steps)
    for i in range(steps):
        _, _, terminated, _, info = env.step(np.array([pp.steer(*info["pose"])]))
        out[i] = info["applied_action"]
        if info["collision"]:
            raise RuntimeError(f"pure pursuit crashed on {track.name} at step {i}")
    return out


class Driven:
    """One of the things timed: reset to the start, then drive blocks of steering."""

    def __init__(self, reset, step):
        self.reset, self.step = reset, step

    def block(self, actions) -> float:
        step = self.step
        start = time.perf_counter()
        for a in actions:
            step(a)
        return time.perf_counter() - start


def simcar(track) -> Driven:
    car = SimCar(track)
    return Driven(lambda: car.reset(seed=0), car.step)


def env_driven(env) -> Driven:
    return Driven(lambda: env.reset(seed=0), env.step)


class PassThrough:
    """A supervisor that accepts every action and costs nothing: the wrapper's own cost."""

    racing = False

    def reset(self) -> None:
        pass

    def check(self, pose, speed, steering, action, yaw_rate=None) -> Decision:
        return Decision(action, False, False, "safe")


def time_checks(track, env, actions) -> float:
    """Seconds for the supervisor's checks alone, on the states the supervised env visits."""
    sup = env.get_wrapper_attr("supervisor")
    _, info = env.reset(seed=0)
    states = []
    for a in actions:
        states.append((info["pose"], info["speed"], info["steering"], float(a)))
        _, _, _, _, info = env.step(np.array([a], dtype=np.float32))
    sup.reset()
    start = time.perf_counter()
    for pose, speed, steering, a in states:
        sup.check(pose=pose, speed=speed, steering=steering, action=a)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default=str(MAPS_DIR / "f1_aut" / "f1_aut.yaml"),
                    help="map_server YAML (default: f1_aut from the shared maps; 'builtin' for the built-in track)")
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--block", type=int, default=500, help="steps each takes in its turn")
    args = ap.parse_args()
    track = TrackSource(None if args.map == "builtin" else args.map).load()
    bare = gymnasium.make("viable/F1Tenth-v0", map=track)
    supervised = gymnasium.make("viable/F1TenthSupervised-v0", map=track)
    plumbing = gymnasium.make("viable/F1Tenth-v0", map=track)
    plumbing = SupervisedEnv(plumbing, PassThrough())
    actions = record_actions(supervised, track, args.steps)
    recorded = supervised.get_wrapper_attr("interventions")
    timed = {"simcar": simcar(track), "env": env_driven(bare), "wrapper_alone": env_driven(plumbing),
             "supervised_env": env_driven(supervised)}
    floats = [float(a) for a in actions]
    arrays = [np.array([a], dtype=np.float32) for a in actions]
    blocks = list(range(0, len(actions), args.block))
    for name, d in timed.items():                  # compile and warm up
        d.reset()
        d.block((floats if name == "simcar" else arrays)[:200])
    # walls[name][round][block]: each round drives the whole sequence, the four taking
    # turns block by block (in a rotating order), so a burst of other work hits them alike
    walls = {name: np.zeros((args.rounds, len(blocks))) for name in timed}
    checks = []
    names = list(timed)
    for r in range(args.rounds):
        for d in timed.values():
            d.reset()
        for k, i in enumerate(blocks):
            for j in range(len(names)):
                name = names[(j + k + r) % len(names)]
                acts = floats if name == "simcar" else arrays
                walls[name][r, k] = timed[name].block(acts[i:i + args.block])
        checks.append(time_checks(track, supervised, actions))
    n = len(actions)
    best = {name: float(w.min(axis=0).sum()) for name, w in walls.items()}     # each block's best round
    best["supervisor_check"] = min(checks)
    rate = {name: {"best": round(n / best[name]), "median": round(n / float(np.median(w.sum(axis=1))))}
            for name, w in walls.items()}
    interventions = (supervised.get_wrapper_attr("interventions") - recorded) // (args.rounds * 2)
    print(json.dumps({
        "benchmark": "gym_speed",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "map": track.name,
        "steps": n, "rounds": args.rounds,
        "bar": {"agent_steps_per_s_min": BAR_STEPS_PER_S, "wrapper_cost_max": BAR_WRAPPER_COST},
        "agent_steps_per_s": rate,
        "us_per_step_best": {k: round(1e6 * v / n, 2) for k, v in best.items()},
        "gym_layers_cost": round(best["env"] / best["simcar"] - 1, 4),
        "wrapper_cost": round(best["supervised_env"] / best["env"] - 1, 4),
        "supervisor_check_us": round(1e6 * best["supervisor_check"] / n, 2),
        "plumbing_cost": round(best["wrapper_alone"] / best["env"] - 1, 4),
        "interventions_while_recording": recorded,
        "interventions_per_round": interventions,
    }))


if __name__ == "__main__":
    main()
