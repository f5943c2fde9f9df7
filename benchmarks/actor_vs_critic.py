"""Does the trained actor do what its own critic says?  One supervisor-free lap, step by step.

    python benchmarks/actor_vs_critic.py --run RUN_DIR --map M.yaml [--steps 3000] [--gap 0.05]

Drives RUN_DIR's exported policy (policy.npz) from the start pose without the supervisor,
for one lap or until it crashes.  At every step it asks the supervisor which steering
angles it would accept (a grid of 81 over the range; nothing is driven) and the run's
critic (checkpoint.pt, the minimum of the twin critics) what each is worth.  Prints one
JSON object: how the lap ended; the steps where the supervisor would have rejected the
policy's action; the steps where the critic's best action beats the policy's by more than
`--gap` ("the actor is wrong by its own critic"); and the last steps before the end, each
with the supervisor's accepted interval, the critic's best action and the policy's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from vehicle.supervisor import supervisor_for
from learner.td3 import load_checkpoint
from shared.policy import NumpyPolicy, load_policy
from shared.track import load_track
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.platform import SimPlatform

GRID = 81


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a training RUN_DIR with policy.npz and checkpoint.pt")
    ap.add_argument("--map", required=True)
    ap.add_argument("--steps", type=int, default=3000, help="at most this many steps")
    ap.add_argument("--gap", type=float, default=0.05)
    ap.add_argument("--last", type=int, default=12, help="steps shown before the end")
    args = ap.parse_args()

    run = Path(args.run)
    track = load_track(args.map)
    supervisor = supervisor_for(track)
    agent = load_checkpoint(run / "checkpoint.pt").agent
    policy = NumpyPolicy(load_policy(run / "policy.npz"))
    scale = agent.config.action_scale
    grid = np.linspace(-scale, scale, GRID)
    platform = SimPlatform(SimCar(track, SimConfig(speed=supervisor.speed)), seed=0)
    supervisor.reset()
    steps, end = [], "steps"
    for step in range(args.steps):
        s = platform.sensors()
        obs = s.observation()
        action = policy.act(obs)
        rejected = supervisor.check(pose=s.pose, speed=s.speed, steering=s.steering, action=action).intervened
        ok = supervisor.accepts(s.pose, s.speed, s.steering, grid)
        x = torch.cat([torch.from_numpy(np.tile(obs, (GRID + 1, 1))),
                       torch.tensor(np.append(grid, action) / scale, dtype=torch.float32)[:, None]], dim=1)
        with torch.no_grad():
            q = agent.critic(x).amin(dim=0)[:, 0].numpy()
        best = int(np.argmax(q[:-1]))
        steps.append({"step": step, "policy": round(action, 3), "rejected": bool(rejected),
                      "accepted": [round(float(grid[ok].min()), 3), round(float(grid[ok].max()), 3)] if ok.any()
                      else None,
                      "critic_best": round(float(grid[best]), 3), "q_best": round(float(q[best]), 3),
                      "q_policy": round(float(q[-1]), 3)})
        platform.drive(action, supervisor.speed)
        info = platform.sensors().info
        if info["collision"] or info["lap_completed"]:
            end = "collision" if info["collision"] else "lap"
            break
    wrong = [r["step"] for r in steps if r["q_best"] - r["q_policy"] > args.gap]
    print(json.dumps({"benchmark": "actor_vs_critic", "run": str(run), "map": track.name, "end": end,
                      "steps": len(steps), "gap": args.gap,
                      "rejected_steps": [r["step"] for r in steps if r["rejected"]],
                      "actor_wrong_steps": wrong, "actor_wrong_fraction": round(len(wrong) / len(steps), 4),
                      "last": steps[-args.last:]}))


if __name__ == "__main__":
    main()
