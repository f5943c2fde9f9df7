"""Evaluation: the metrics mean what they say, on tracks whose answers are known."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from learner.evaluate import evaluate, path_curvature, plot_paths, pure_pursuit_driver
from learner.td3 import TD3
from shared.policy import save_policy
from fakes import LookaheadSupervisor


def test_curvature_of_a_circle_is_one_over_the_radius():
    a = np.linspace(0, 2 * np.pi, 400)
    circle = 3.0 * np.column_stack([np.cos(a), np.sin(a)])
    k = path_curvature(circle)
    assert k == pytest.approx(np.full(len(k), 1 / 3.0), rel=1e-3)
    assert path_curvature(np.column_stack([np.arange(10.0), np.zeros(10)])).sum() == 0.0


def test_pure_pursuit_laps_the_ring_at_the_nominal_time(ring):
    ev = evaluate(ring, pure_pursuit_driver(ring), laps=2)
    s = ev.summary
    assert s["laps"] == 2 and s["success_rate"] == 1.0 and s["collisions"] == 0
    assert s["normalised_lap_time"] == pytest.approx(1.0, abs=0.05)
    assert s["distance_m"] == pytest.approx(2 * ring.length, rel=0.05)
    # pure pursuit on a circle of radius 5.1 m: curvature ~ 1/5.1 at every 10 Hz point
    points = ring.length / (2.0 * 0.1)
    assert s["total_curvature"] == pytest.approx(points / 5.1, rel=0.15)
    wheelbase = 0.33
    assert s["mean_abs_steering_rad"] == pytest.approx(math.atan(wheelbase / 5.1), rel=0.2)
    assert "interventions_per_lap" not in s


def test_a_crashing_driver_fails_every_lap_and_restarts(ring):
    ev = evaluate(ring, lambda sensors: 0.0, laps=3)
    s = ev.summary
    assert s["success_rate"] == 0.0 and s["collisions"] == 3 and s["mean_lap_time_s"] is None
    assert all(rec.end == "collision" for rec in ev.laps)
    starts = [rec.path[0] for rec in ev.laps]
    np.testing.assert_allclose(starts, [starts[0]] * 3)            # each failed lap restarts at the start


def test_with_a_supervisor_the_straight_driver_laps_and_interventions_are_counted(ring):
    ev = evaluate(ring, lambda sensors: 0.0, laps=1, supervisor=LookaheadSupervisor(ring))
    s = ev.summary
    assert s["success_rate"] == 1.0 and s["interventions_per_lap"] > 5


def test_plot_writes_a_png(ring, tmp_path):
    ev = evaluate(ring, pure_pursuit_driver(ring), laps=1)
    plot_paths(ring, ev, str(tmp_path / "paths.png"))
    assert (tmp_path / "paths.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _viable(*args):
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True)


def test_viable_eval_json_and_plot(tmp_path):
    save_policy(tmp_path / "policy.npz", TD3().policy_weights(0))
    r = _viable("eval", "--policy", str(tmp_path), "--laps", "2", "--json", "--plot", str(tmp_path / "p.png"))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("laps", "success_rate", "mean_lap_time_s", "normalised_lap_time", "mean_abs_steering_rad",
                "total_curvature", "distance_m"):
        assert key in out
    assert out["laps"] == 2 and 0.0 <= out["success_rate"] <= 1.0 and (tmp_path / "p.png").is_file()
    pp = json.loads(_viable("eval", "--policy", "pure-pursuit", "--laps", "1", "--json").stdout)
    assert pp["success_rate"] == 1.0 and "interventions_per_lap" not in pp


def test_viable_eval_supervisor_without_a_kernel_uses_the_maps_default_one():
    r = _viable("eval", "--policy", "pure-pursuit", "--laps", "1", "--supervisor", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["success_rate"] == 1.0 and out["interventions_per_lap"] >= 0


@pytest.mark.parametrize("args,where", [
    (("eval", "--policy", "nowhere"), "nowhere"),
    (("eval", "--policy", "pure-pursuit", "--laps", "0"), "--laps"),
    (("eval", "--policy", "pure-pursuit", "--map", "missing.yaml"), "missing.yaml"),
    (("train", "--sim", "--speedup", "0", "--steps", "5"), "--speedup"),
    (("train", "--inline", "--steps", "5"), "--sim"),
    (("train", "--sim", "--inline", "--steps", "-3"), "--steps"),
])
def test_bad_input_is_one_line_and_exit_2(args, where):
    r = _viable(*args)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and where in lines[0], r.stderr


def test_viable_train_inline_baseline_writes_a_run_and_json(tmp_path):
    out = tmp_path / "run"
    r = _viable("train", "--sim", "--inline", "--baseline", "--steps", "120", "--seed", "3", "--out", str(out),
                "--json", "--eval-laps", "1")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["mode"] == "baseline" and s["steps"] == 120 and s["recipe"] == "paper"
    assert s["eval"]["laps"] == 1 and "success_rate" in s["eval"]
    for name in ("policy.npz", "checkpoint.pt", "steps.csv", "log.csv", "summary.json"):
        assert (out / name).is_file()
    assert json.loads((out / "summary.json").read_text())["eval"] == s["eval"]
