"""The one-process training loop: what it writes, that a seed repeats it exactly, and
the two modes' bookkeeping."""

from __future__ import annotations

import csv
import json

import numpy as np

from learner.inline import TrainConfig, train_inline
from learner.td3 import TD3Config, load_checkpoint
from shared.policy import load_policy
from fakes import LookaheadSupervisor

FAST = TD3Config(learning_starts=100, updates_per_step=1)


def _read_steps(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_supervised_run_writes_the_run_directory_and_repeats_exactly(ring, tmp_path):
    cfg = TrainConfig(steps=300, seed=4, td3=FAST, random_steps=50)
    a = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "a")
    b = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "b")
    c = train_inline(ring, TrainConfig(steps=300, seed=5, td3=FAST, random_steps=50), LookaheadSupervisor(ring))

    for name in ("policy.npz", "checkpoint.pt", "steps.csv", "log.csv", "summary.json"):
        assert (tmp_path / "a" / name).is_file(), name
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["mode"] == "supervised" and summary["steps"] == 300 and summary["crashes"] == 0
    assert summary["learner_updates"] >= 195        # one per step once 100 transitions are stored
    assert load_policy(tmp_path / "a").digest() == a["policy_sha256"]

    assert a["policy_sha256"] == b["policy_sha256"] and a["interventions"] == b["interventions"]
    assert (tmp_path / "a" / "steps.csv").read_text() == (tmp_path / "b" / "steps.csv").read_text()
    assert c["policy_sha256"] != a["policy_sha256"]

    steps = _read_steps(tmp_path / "a" / "steps.csv")
    assert len(steps) == 300
    interventions = [r for r in steps if r["intervened"] == "1"]
    assert len(interventions) == a["interventions"] > 0         # random warm-up gets stopped
    # the step after an intervention closes it: reward -1, terminal
    for r in interventions:
        nxt = steps[int(r["step"]) + 1] if int(r["step"]) + 1 < len(steps) else None
        if nxt is not None:
            assert float(nxt["reward"]) == -1.0 and nxt["terminal"] == "1"
    log = _read_steps(tmp_path / "a" / "log.csv")
    assert len(log) == 300 // 20 and sum(int(r["interventions"]) for r in log) == a["interventions"]

    ck = load_checkpoint(tmp_path / "a" / "checkpoint.pt")
    assert len(ck.replay) == a["transitions_stored"] and ck.agent.updates == a["learner_updates"]
    assert np.isclose(ck.replay.column("reward").sum(), -a["interventions"], atol=1)


def test_baseline_run_crashes_and_resets_without_a_supervisor(ring, tmp_path):
    s = train_inline(ring, TrainConfig(steps=300, seed=0, baseline=True, td3=FAST, random_steps=300), None,
                     tmp_path / "base")
    assert s["mode"] == "baseline" and s["interventions"] == 0
    assert s["crashes"] > 0                       # random steering in a 1.8 m ring hits walls
    steps = _read_steps(tmp_path / "base" / "steps.csv")
    assert sum(r["crashed"] == "1" for r in steps) == s["crashes"]
    crash_rewards = [float(r["reward"]) for r in steps if r["crashed"] == "1"]
    assert all(r == -1.0 for r in crash_rewards)
