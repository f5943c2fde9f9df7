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
from learner.td3 import TD3, TD3Config

CONFIGS = {
    "td3 (paper), 1 thread": TD3Config(threads=1),
    "td3 (paper), 2 threads": TD3Config(threads=2),
    "5 critics (REDQ-style), 1 thread": TD3Config(threads=1, n_critics=5),
    "10 critics (REDQ-style), 1 thread": TD3Config(threads=1, n_critics=10),
}


def filled_replay(n: int = 20_000, seed: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    rb = ReplayBuffer(100_000, 20)
    terminal = rng.random(n) < 0.02
    rb.add_batch(rng.random((n, 20)), rng.uniform(-1, 1, (n, 1)), -terminal.astype(np.float32),
                 rng.random((n, 20)), terminal)
    return rb


def bench(config: TD3Config, replay: ReplayBuffer, updates: int, repeats: int) -> dict:
    agent = TD3(config)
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
