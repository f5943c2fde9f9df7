"""The distributed actor-learner over Zenoh: processes spawned on this machine, faults
injected into the learner, and the evidence that nothing is lost or stored twice."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import realtime_bars, realtime_bars_long
from learner.distributed import DistributedConfig, LocalRun
from tests.fault_scenarios import spool_left
from tests.processes import terminate

ROOT = Path(__file__).resolve().parents[1]


def _drive_until(run: LocalRun, car: str, step: int, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for who, row in run.poll(0.1):
            if who == car and row["step"] >= step:
                return
        assert run.process(car).is_alive(), f"{car} exited early"
    raise AssertionError(f"{car} did not reach step {step}")


def _start_learner(run: LocalRun, timeout: float = 300.0) -> None:
    """Start the learner and wait until it reports: on a busy machine its start-up (at
    nice 10) can take longer than a car's whole run, so the cars start after it."""
    run.start_learner()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(who == "learner" for who, _ in run.poll(0.1)):
            return
        assert run.process("learner").is_alive(), "the learner exited early"
    raise AssertionError(f"the learner did not start in {timeout} s")


def _drive_until_the_learner_is_back(run: LocalRun, car: str, steps: int, timeout: float = 300.0) -> None:
    """The car drives `steps`, and on until the restarted learner reports; then it is
    stopped (SIGTERM: it drains, serving what the learner lacks from its spool, and writes
    its figures).  On a quiet machine that is at `steps`; on a busy one the restarted
    learner (nice 10) can take longer to come back than those steps last."""
    deadline = time.monotonic() + timeout
    back, step = False, 0
    while time.monotonic() < deadline and not (back and step >= steps):
        for who, row in run.poll(0.1):
            back = back or who == "learner"
            step = row["step"] if who == car else step
        assert run.process(car).is_alive(), f"{car} exited early"
    run.stop(car)


def _finish(run: LocalRun) -> tuple[dict, dict]:
    """Wait for the cars, stop the learner; the cars' and the learner's figures."""
    deadline = time.monotonic() + 180
    while run.cars_running() and time.monotonic() < deadline:
        run.poll(0.2)
    assert run.stop("learner") == 0
    actors = {c: json.loads((run.run_dir / "actors" / f"{c}.json").read_text()) for c in run.cars}
    return actors, json.loads((run.run_dir / "learner.json").read_text())


def _assert_exactly_once(actors: dict, learner: dict) -> None:
    for car, a in actors.items():
        produced = a["transitions_produced"]
        assert produced > 0
        assert learner["by_car"][car] == produced, "every transition stored, none twice"
        seqs = learner["receiver"]["cars"][car]
        assert seqs["skipped"] == 0 and seqs["next"] == produced and not seqs["above"]
        assert a["experience"]["spool_lost_transitions"] == 0 and a["experience"]["dropped_queue_full"] == 0
    assert learner["transitions_stored"] == sum(a["transitions_produced"] for a in actors.values())


def _config(**changes) -> DistributedConfig:
    base = dict(steps=300, clean_laps=0, eval_laps=0, record=False, checkpoint_every_s=1.0)
    return DistributedConfig.from_recipe(**{**base, **changes})


@realtime_bars
def test_learner_killed_and_restarted_loses_and_repeats_nothing(tmp_path, bars):
    run = LocalRun(_config(steps=400 + 40 * 300, speedup=4.0), tmp_path)     # 400, and on: see below
    try:
        _start_learner(run)
        run.start_actor(0)
        _drive_until(run, "car0", 150)
        os.kill(run.process("learner").pid, signal.SIGKILL)
        run.process("learner").join(10)
        _drive_until(run, "car0", 200)             # driving on with no learner
        run.start_learner()                        # resumes from its last checkpoint
        _drive_until_the_learner_is_back(run, "car0", 400)
        actors, learner = _finish(run)
    finally:
        run.close()
    _assert_exactly_once(actors, learner)
    period = actors["car0"]["control_period_ms"]
    assert actors["car0"]["steps"] >= 400
    assert actors["car0"]["crashes"] == 0 and period["max"] < 1000.0, "a loop that waited on the learner stalls"
    if bars:
        assert period["p99"] <= 25.0 + 5.0, period
    assert learner["receiver"]["cars"]["car0"]["pulls"] >= 1, "the lost batches came from the car's spool"


@realtime_bars_long
def test_learner_paused_for_15_s_loses_nothing_and_the_control_loop_does_not_notice(tmp_path, bars):
    run = LocalRun(_config(steps=260), tmp_path)            # real time: 10 Hz
    try:
        _start_learner(run)
        run.start_actor(0)
        _drive_until(run, "car0", 40)
        learner = run.process("learner").pid
        os.kill(learner, signal.SIGSTOP)
        time.sleep(15.0)
        os.kill(learner, signal.SIGCONT)
        actors, learner = _finish(run)
    finally:
        run.close()
    _assert_exactly_once(actors, learner)
    period = actors["car0"]["control_period_ms"]
    assert period["p50"] <= 105.0 and period["max"] < 1000.0, "a loop that waited on the 15 s pause stalls"
    if bars:
        assert period["p99"] <= 105.0 and period["max"] <= 120.0 and period["overruns"] == 0, period


def test_four_cars_feed_one_learner_without_loss(tmp_path):
    run = LocalRun(_config(steps=150, actors=4, speedup=5.0), tmp_path)
    try:
        _start_learner(run)
        for i in range(4):
            run.start_actor(i)
        actors, learner = _finish(run)
    finally:
        run.close()
    assert set(actors) == {"car0", "car1", "car2", "car3"}
    _assert_exactly_once(actors, learner)


def _spooled(spool: Path) -> int:
    """How many transitions the car has handed its spool (0 before it has one)."""
    try:
        return spool_left(spool)["spooled"]
    except (OSError, ValueError, KeyError):
        return 0


def test_viable_train_sim_writes_the_run_and_sigterm_leaves_no_process(tmp_path):
    """SIGTERM mid-run: exit 130, no orphan, a summary saying so; the same command again
    resumes the run, finishes it, and writes the whole run directory."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "viable", "train", "--sim", "--steps", "1000", "--speedup", "10",
           "--clean-laps", "0", "--eval-laps", "2", "--json", "--out", str(out)]
    psutil = pytest.importorskip("psutil")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        children = []
        while time.monotonic() < deadline and len(children) < 2:
            children = [c for c in psutil.Process(proc.pid).children(recursive=True)
                        if "spawn_main" in " ".join(c.cmdline())]
            time.sleep(0.5)
        assert len(children) >= 2, "the learner and the car should be running"
        while time.monotonic() < deadline + 60 and _spooled(out / "spool" / "car0") < 50:
            time.sleep(0.5)                         # the car drives, and the recorder has something to keep
        time.sleep(1.0)
    finally:
        _, err = terminate(proc, timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, f"orphans: {alive}"
    stopped = json.loads((out / "summary.json").read_text())
    assert stopped["interrupted"] is True and 0 < stopped["steps"] < 1000

    # the same command again resumes the run, says so, and keeps the first session's recording
    first_recording = (out / "recording.rrd").read_bytes()
    again = subprocess.run([*cmd[:6], "40", *cmd[7:]], capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "resum" in again.stderr
    summary = json.loads(again.stdout)
    for key in ("steps", "wall_s", "laps", "interventions", "control_period_ms", "weight_latency_ms", "policy_lag",
                "transitions_produced", "transitions_stored", "learner_updates", "eval"):
        assert key in summary, key
    assert summary["steps"] == 40 and summary["collisions"] == 0
    assert summary["transitions_stored"] >= summary["transitions_produced"] > 0
    assert summary["eval"]["laps"] == 2
    for name in ("policy.npz", "checkpoint.pt", "recording.rrd", "summary.json"):
        assert (out / name).is_file(), name
    assert summary["resumed"] and summary["learner_resumed_from"] == "checkpoint.pt"
    assert len(summary["previous_sessions"]) == 1 and summary["previous_sessions"][0]["interrupted"]
    assert summary["recording"].endswith("recording-2.rrd")
    assert (out / "recording.rrd").read_bytes() == first_recording
    assert (out / "recording-2.rrd").stat().st_size > 0
