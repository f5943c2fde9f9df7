"""The one-process training loop: what it writes, that a seed repeats it exactly, and
the two modes' bookkeeping."""

from __future__ import annotations

import csv
import json

import numpy as np

from learner.config import TrainConfig
from learner.inline import train_inline
from learner.td3 import TD3Config, load_checkpoint
from shared.policy import load_policy
from vehicle.actor import ActorConfig
from fakes import LookaheadSupervisor

FAST = TD3Config(learning_starts=100, updates_per_step=1)


def _read_steps(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_supervised_run_writes_the_run_directory_and_repeats_exactly(ring, tmp_path):
    cfg = TrainConfig(steps=300, seed=4, td3=FAST, actor=ActorConfig(random_steps=50))
    a = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "a")
    b = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "b")
    c = train_inline(ring, TrainConfig(steps=300, seed=5, td3=FAST, actor=ActorConfig(random_steps=50)),
                     LookaheadSupervisor(ring), tmp_path / "c")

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
    cfg = TrainConfig.from_recipe("paper", baseline=True, steps=300, seed=0, actor={"random_steps": 300},
                                  td3={"learning_starts": 100, "updates_per_step": 1})
    s = train_inline(ring, cfg, None, tmp_path / "base")
    assert s["mode"] == "baseline" and s["interventions"] == 0
    assert s["crashes"] > 0                       # random steering in a 1.8 m ring hits walls
    steps = _read_steps(tmp_path / "base" / "steps.csv")
    assert sum(r["crashed"] == "1" for r in steps) == s["crashes"]
    crash_rewards = [float(r["reward"]) for r in steps if r["crashed"] == "1"]
    assert all(r == -1.0 for r in crash_rewards)


def _fast_without_progress_labels(steps: int, seed: int = 1) -> TrainConfig:
    """fast, but for the lap-time labels (the stand-in supervisor has no model to value them)."""
    return TrainConfig.from_recipe("fast", steps=steps, seed=seed, actor={"progress_labels": 0.0},
                                   td3={"learning_starts": 100, "hidden": (32, 32)})


def test_the_loop_over_the_wire_format_stores_what_the_inline_loop_stores(ring, tmp_path):
    """The distributed path's experience seam (a step's transitions as one batch, encoded,
    decoded, stored by the learner's Trainer) and the in-process one put the same rows
    into replay, in the same order, bit for bit: so do the runs they drive."""
    from shared.messages import decode_experience, encode_experience

    cfg = _fast_without_progress_labels(200)
    a = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "inline")
    b = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "wire",
                     transport=lambda batch: decode_experience(encode_experience(batch)))
    rows_a = load_checkpoint(tmp_path / "inline" / "checkpoint.pt").replay.state_dict()["rows"]
    rows_b = load_checkpoint(tmp_path / "wire" / "checkpoint.pt").replay.state_dict()["rows"]
    assert len(rows_a) == a["transitions_stored"] > 200 * 16
    assert rows_a.tobytes() == rows_b.tobytes()
    assert a["policy_sha256"] == b["policy_sha256"]


def test_a_stopped_run_saves_what_it_learned_and_resumes_to_the_end(ring, tmp_path):
    import threading

    import pytest

    from shared.errors import InputError

    cfg, stop = _fast_without_progress_labels(200), threading.Event()
    first = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "run",
                         on_step=lambda step, row: stop.set() if step >= 100 else None, stop=stop)
    assert first["interrupted"] and first["steps"] == 100
    assert load_policy(tmp_path / "run").digest() == first["policy_sha256"]
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ck.extra["step"] == 100 and len(ck.replay) == first["transitions_stored"]

    with pytest.raises(InputError, match="other settings.*seed"):      # a resumed run trains as it began
        train_inline(ring, _fast_without_progress_labels(200, seed=2), LookaheadSupervisor(ring), tmp_path / "run")
    second = train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "run")
    assert not second["interrupted"] and second["steps"] == 200 and second["resumed_at_step"] == 100
    assert second["learner_updates"] > first["learner_updates"]
    assert second["transitions_stored"] > first["transitions_stored"]
    steps = _read_steps(tmp_path / "run" / "steps.csv")
    assert [int(r["step"]) for r in steps] == list(range(200)), "each session's steps, once, in order"
    assert second["laps"] >= first["laps"] and second["interventions"] >= first["interventions"]
    with pytest.raises(InputError, match="finished run of 200 steps"):
        train_inline(ring, cfg, LookaheadSupervisor(ring), tmp_path / "run")


def test_a_run_written_before_a_setting_existed_resumes_with_that_setting_at_its_default():
    from learner.config import TrainConfig

    cfg = TrainConfig.from_recipe("fast", steps=10)
    older = cfg.to_dict()
    del older["actor"]["progress_floor_m"], older["td3"]["speeds"]
    assert cfg.same_run(older) == []
    older["actor"]["label_margin"] = 0.5
    assert cfg.same_run(older) == ["actor.label_margin: 0.5, not 0.1"]
