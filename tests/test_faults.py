"""Faults injected into a running actor-learner pair (spawned processes over Zenoh):
the link cut and restored, the actor killed and restarted, the spool filled past its
bound, the learner's latest checkpoint damaged.  For each: the car drives on safely at
its control period, training resumes, and every transition is stored exactly once, or
its loss is counted at the car and, as the same number, at the learner.

(Killing the learner and pausing it for 15 s: tests/test_distributed.py.)"""

from __future__ import annotations

import pytest

from conftest import realtime_bars_long
from tests.fault_scenarios import FaultPlan, loss_counted, lossless, run_fault


def _assert_drove_safely(f: dict, bars: bool = False) -> None:
    assert f["collisions"] == 0
    period = f["control_period_ms"]
    # the fault never reaches the control loop: a loop that waited on the fault would
    # stall for seconds; with `bars` (a quiet machine) the period holds, median and tail
    assert period["max"] < 1000.0, period
    if bars:
        assert period["p50"] <= f["period_ms"] * 1.05, period
        assert period["p99"] <= f["period_ms"] * 2.0, period
    assert f["learner_exit_code"] == 0


def _assert_training_resumed(f: dict) -> None:
    assert f["learner_updates"]["final"] > f["learner_updates"]["at_fault"]
    assert f["resume_s"] is not None, "the car took newer weights after the fault ended"


@realtime_bars_long
def test_link_cut_and_restored_loses_nothing(tmp_path, bars):
    f = run_fault(FaultPlan("link_cut", down_s=4.0), tmp_path)
    _assert_drove_safely(f, bars)
    _assert_training_resumed(f)
    assert f["relay_connections"] >= 2, "the car reconnected through the restored link"
    assert f["learner_stored_during_fault"] == 0, "the link really was cut"
    assert lossless(f), f


@realtime_bars_long
def test_actor_killed_and_restarted_continues_its_stream_and_loses_nothing_uncounted(tmp_path, bars):
    f = run_fault(FaultPlan("actor_killed", steps=200, down_s=2.0), tmp_path)
    _assert_drove_safely(f, bars)
    _assert_training_resumed(f)
    assert f["streams"] == 1, "the restarted actor continued the spool's stream"
    assert f["transitions_assigned"] >= 80 + 200, "seqs continued after the restart"
    # a kill -9 can catch transitions in the sender's queue, not yet spooled: the
    # produced counter (memory-mapped) lets the restarted spool count them, exactly.  How
    # many depends on how far the sender thread was behind: the last steps on a quiet machine
    left = f["spool_left_by_kill"]
    assert left["produced"] is not None, "the killed actor left its produced counter"
    caught = left["produced"] - left["spooled"]          # handed over, not yet spooled when it was killed
    assert f["lost_at_car"]["queue_full"] == 0
    assert f["lost_at_car"]["unspooled"] == left["unspooled"] + caught, ("the kill's loss is what had not "
                                                                        "reached the spool, counted", left, f)
    per_step = f["transitions_produced_by_last_actor"] / f["steps"]     # driven + counterfactual
    # the sender keeps the spool current: however busy the machine, a kill loses at most
    # the last second's steps (a sender that fell further behind, or spooled only now and
    # then, would lose most of the 80+ steps before the kill)
    assert caught <= 1000.0 / f["period_ms"] * per_step, ("a kill loses at most the last steps", left, per_step)
    assert loss_counted(f), f
    if bars:
        assert f["lost_at_car"]["unspooled"] <= 3 * per_step, "a kill loses at most the last steps, counted"


def test_spool_filled_past_its_bound_counts_the_loss_at_both_ends(tmp_path):
    f = run_fault(FaultPlan("spool_full", steps=300, spool_batches=20, down_s=3.0), tmp_path)
    _assert_drove_safely(f)
    _assert_training_resumed(f)
    assert f["lost_at_car"]["spool_full"] > 0, "the spool's bound forced a drop"
    assert f["skipped_at_learner"] > 0, "the learner saw the gap and counted it"
    assert loss_counted(f), f


def test_corrupt_latest_checkpoint_falls_back_to_the_previous_one_and_the_spool(tmp_path):
    f = run_fault(FaultPlan("checkpoint_corrupt", steps=300, down_s=1.0), tmp_path)
    _assert_drove_safely(f)
    _assert_training_resumed(f)
    assert f["learner_resumed_from"] == "checkpoint.prev.pt"
    assert len(f["checkpoint_problems"]) == 1 and "sha256" in f["checkpoint_problems"][0]
    assert (tmp_path / "checkpoint.pt.corrupt").is_file(), "the damaged file is kept aside"
    assert f["pulls"] >= 1, "what the fallback lacked came from the car's spool"
    assert lossless(f), f


@pytest.mark.parametrize("fault", ["learner_killed", "learner_paused"])
@pytest.mark.slow
def test_learner_faults_through_the_scenarios(tmp_path, fault):
    """The two learner faults of tests/test_distributed.py, run the benchmark's way."""
    f = run_fault(FaultPlan(fault, steps=600, down_s=15.0 if fault == "learner_paused" else 4.0), tmp_path)
    _assert_drove_safely(f)
    _assert_training_resumed(f)
    assert lossless(f), f
