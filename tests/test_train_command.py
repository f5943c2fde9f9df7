"""`viable train`: every flag lands in the run's settings (summary.json shows them) or is
refused in one line, exit 2; never ignored."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from viable.commands.train import build_parser, train_config

ROOT = Path(__file__).resolve().parents[1]


def _config(*flags: str):
    return train_config(build_parser().parse_args(["--sim", *flags]))


def test_each_training_flag_lands_in_the_config():
    c = _config("--steps", "77", "--seed", "5", "--speed", "1.5", "--counterfactuals", "4", "--random-steps", "9",
                "--n-step", "3", "--updates-per-step", "1.5", "--critics", "3", "--eval-laps", "0")
    assert (c.steps, c.seed, c.eval_laps, c.recipe) == (77, 5, 0, "fast")
    assert (c.actor.speed, c.actor.counterfactuals, c.actor.random_steps) == (1.5, 4, 9)
    assert (c.td3.n_step, c.td3.updates_per_step, c.td3.n_critics, c.td3.seed) == (3, 1.5, 3, 5)
    assert c.actor.label_margin == 0.1, "the rest is the recipe's"


def test_the_defaults_say_what_each_mode_runs():
    distributed, inline, baseline = _config(), _config("--inline"), _config("--inline", "--baseline")
    assert (distributed.steps, distributed.eval_laps, distributed.recipe) == (6000, 20, "fast")
    assert (inline.steps, inline.eval_laps) == (3000, 0)
    assert (baseline.steps, baseline.recipe, baseline.actor.counterfactuals) == (40000, "paper", 0)
    assert baseline.actor.progress_reward and baseline.actor.lap_reward == 1.0


def _train(*flags: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viable", "train", "--sim", *flags], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("flags, named", [
    (["--inline", "--actors", "2"], "--actors"),
    (["--inline", "--speedup", "3"], "--speedup"),
    (["--inline", "--no-recording"], "--no-recording"),
    (["--inline", "--clean-laps", "1"], "--clean-laps"),
    (["--baseline"], "--baseline"),
    (["--inline", "--baseline", "--kernel", "k.kernel"], "--kernel"),
    (["--inline", "--baseline", "--counterfactuals", "8"], "--counterfactuals"),
    (["--speed", "100"], "--speed"),
    (["--critics", "1"], "--critics"),
    (["--centerline", "c.csv"], "--centerline"),
])
def test_a_flag_the_mode_cannot_honour_is_refused(flags, named, tmp_path):
    done = _train(*flags, "--out", str(tmp_path / "run"), timeout=60)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], done.stderr
    assert not (tmp_path / "run" / "summary.json").exists()


def test_an_unwritable_out_is_refused_before_work(tmp_path):
    (tmp_path / "file").write_text("x")
    done = _train("--inline", "--out", str(tmp_path / "file" / "run"), timeout=60)
    assert done.returncode == 2 and "--out" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_the_distributed_run_honours_its_flags_and_eval_laps_0_skips(tmp_path):
    done = _train("--steps", "40", "--speedup", "10", "--clean-laps", "0", "--eval-laps", "0", "--speed", "1.8",
                  "--counterfactuals", "4", "--random-steps", "10", "--no-recording", "--json",
                  "--out", str(tmp_path / "run"))
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads(done.stdout)
    assert "eval" not in s and s["recording"] is None and not (tmp_path / "run" / "recording.rrd").exists()
    train = s["config"]["train"]
    assert (train["actor"]["speed"], train["actor"]["counterfactuals"], train["actor"]["random_steps"]) == (1.8, 4, 10)
    assert s["steps"] == 40 and s["transitions_produced"] == s["transitions_stored"]
    assert s["transitions_produced"] > 40 * 4, "4 supervisor labels a step beside the driven transition"


def test_ctrl_c_saves_an_inline_run_and_the_same_command_resumes_it(tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "viable", "train", "--sim", "--inline", "--steps", "400", "--json", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            steps = out / "steps.csv"
            if steps.is_file() and steps.stat().st_size > 3000:         # some tens of steps in
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and str(out) in err and "resume" in err
    stopped = json.loads((out / "summary.json").read_text())
    assert stopped["interrupted"] and 0 < stopped["steps"] < 400
    assert (out / "policy.npz").is_file() and (out / "checkpoint.pt").is_file()

    again = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"at step {stopped['steps']}" in again.stderr
    s = json.loads(again.stdout)
    assert s["steps"] == 400 and s["resumed_at_step"] == stopped["steps"] and not s["interrupted"]


def test_race_trains_the_race_recipe_and_its_baseline_races_too():
    race, baseline = _config("--inline", "--race"), _config("--inline", "--race", "--baseline")
    assert (race.recipe, race.steps, race.racing, race.td3.speeds) == ("race", 10000, True, (2.0, 8.0))
    assert race.actor.predicted_labels and race.actor.progress_per_m > 0
    assert (baseline.recipe, baseline.baseline, baseline.racing, baseline.actor.counterfactuals) == \
        ("race", True, True, 0)
    assert _config("--inline", "--recipe", "race").racing, "the race recipe alone races too"
