"""Learner speed: TD3 updates per second at batch 100 (the paper's networks), on the CPU.

    python benchmarks/learner_speed.py [--updates N] [--repeats R]

Each configuration runs R timed blocks of N updates from a replay buffer of 20,000
random transitions, after a warm-up block; the best block counts (other work on the
machine only slows a block down) and the median is reported beside it.  Prints one
JSON object.  Bar: >= 1,000 updates/s with the paper's TD3 on a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np
import torch

from learner.replay import ReplayBuffer
from learner.td3 import TD3, TD3Config, flush_denormals

CONFIGS = {
    "td3 (paper), 1 thread": TD3Config(threads=1),
    "td3 (paper), 2 threads": TD3Config(threads=2),
    "5 critics (REDQ-style), 1 thread": TD3Config(threads=1, n_critics=5),
    "10 critics (REDQ-style), 1 thread": TD3Config(threads=1, n_critics=10),
}


class AutogradTD3:
    """The textbook update for comparison: nn.Linear networks, two separate critics,
    autograd and torch.optim.Adam (CleanRL's TD3), same sizes and hyperparameters, and
    denormals flushed as in ours."""

    def __init__(self, cfg: TD3Config):
        from torch import nn

        torch.manual_seed(cfg.seed)
        torch.set_num_threads(cfg.threads)

        def mlp(n_in, out):
            return nn.Sequential(nn.Linear(n_in, 100), nn.ReLU(), nn.Linear(100, 100), nn.ReLU(), nn.Linear(100, 1), *out)

        self.cfg = cfg
        self.actor, self.q1, self.q2 = mlp(20, [nn.Tanh()]), mlp(21, []), mlp(21, [])
        self.actor_t, self.q1_t, self.q2_t = (mlp(20, [nn.Tanh()]), mlp(21, []), mlp(21, []))
        for t, o in ((self.actor_t, self.actor), (self.q1_t, self.q1), (self.q2_t, self.q2)):
            t.load_state_dict(o.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.learning_rate)
        self.q_opt = torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()), lr=cfg.learning_rate)
        self.rng, self.updates = np.random.default_rng(0), 0

    def update_from(self, replay: ReplayBuffer, n: int) -> None:
        with flush_denormals():
            self._updates(replay, n)

    def _updates(self, replay: ReplayBuffer, n: int) -> None:
        c, cfg = replay.cols, self.cfg
        for _ in range(n):
            rows = torch.from_numpy(replay.sample_rows(cfg.batch_size, self.rng))
            obs, act, rew = rows[:, c["obs"]], rows[:, c["action"]], rows[:, c["reward"]]
            nxt, term = rows[:, c["next_obs"]], rows[:, c["terminal"]]
            with torch.no_grad():
                noise = (torch.randn_like(act) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
                na = (self.actor_t(nxt) + noise).clamp(-1, 1)
                x = torch.cat([nxt, na], 1)
                y = rew + cfg.gamma * (1 - term) * torch.min(self.q1_t(x), self.q2_t(x))
            x = torch.cat([obs, act], 1)
            loss = torch.nn.functional.mse_loss(self.q1(x), y) + torch.nn.functional.mse_loss(self.q2(x), y)
            self.q_opt.zero_grad()
            loss.backward()
            self.q_opt.step()
            self.updates += 1
            if self.updates % cfg.policy_delay == 0:
                actor_loss = -self.q1(torch.cat([obs, self.actor(obs)], 1)).mean()
                self.actor_opt.zero_grad()
                actor_loss.backward()
                self.actor_opt.step()
                with torch.no_grad():
                    for t, o in ((self.actor_t, self.actor), (self.q1_t, self.q1), (self.q2_t, self.q2)):
                        for pt, po in zip(t.parameters(), o.parameters()):
                            pt.lerp_(po, cfg.tau)


def filled_replay(n: int = 20_000, seed: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    rb = ReplayBuffer(100_000, 20)
    terminal = rng.random(n) < 0.02
    rb.add_batch(rng.random((n, 20)), rng.uniform(-1, 1, (n, 1)), -terminal.astype(np.float32),
                 rng.random((n, 20)), terminal)
    return rb


def bench(config: TD3Config, replay: ReplayBuffer, updates: int, repeats: int, autograd: bool = False) -> dict:
    agent = AutogradTD3(config) if autograd else TD3(config)
    agent.update_from(replay, updates)                        # warm-up
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        agent.update_from(replay, updates)
        rates.append(updates / (time.perf_counter() - start))
    return {"updates_per_s_best": round(max(rates)), "updates_per_s_median": round(statistics.median(rates)),
            "us_per_update_best": round(1e6 / max(rates), 1), "n_critics": config.n_critics,
            "threads": config.threads, "batch": config.batch_size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    replay = filled_replay()
    results = {name: bench(cfg, replay, args.updates, args.repeats) for name, cfg in CONFIGS.items()}
    results["autograd + torch.optim (reference), 1 thread"] = bench(TD3Config(threads=1), replay, args.updates // 2,
                                                                    args.repeats, autograd=True)
    paper = results["td3 (paper), 1 thread"]["updates_per_s_best"]
    print(json.dumps({
        "benchmark": "learner_speed",
        "machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version(),
        "torch": torch.__version__,
        "updates_per_block": args.updates, "blocks": args.repeats,
        "bar": {"updates_per_s_min": 1000},
        "configs": results,
        "td3_updates_per_s": paper,
        "meets_bar": paper >= 1000,
    }))


if __name__ == "__main__":
    main()
