"""The rerun recording, read back with rerun's own reader."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("rerun")

from rerun.chunk import RrdReader  # noqa: E402

from learner.recorder import Recorder  # noqa: E402
from shared.builtin_track import builtin_track  # noqa: E402


def _frame(step: int, intervened: bool, emergency: bool = False) -> dict:
    return dict(step=step, pose=(0.2 * step, 0.1, 0.0), speed=2.0, agent_steering=0.3,
                applied_steering=-0.1 if intervened else 0.3, intervened=intervened, emergency=emergency,
                reward=-1.0 if intervened else 0.0, policy_version=step // 10, policy_lag=1,
                ranges=np.full(1080, 4.0, np.float32), angle_min=-2.35, angle_increment=4.7 / 1079)


def _rows(path) -> tuple[dict, dict]:
    rows, timelines = {}, {}
    for chunk in RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return rows, timelines


def test_recording_has_the_track_cars_plots_and_one_marker_per_intervention(tmp_path):
    path = tmp_path / "recording.rrd"
    rng = np.random.default_rng(0)
    interventions = {"car0": 0, "car1": 0}
    with Recorder(builtin_track(), rrd_path=path) as rec:
        for step in range(60):
            for car in interventions:
                hit = bool(rng.random() < 0.2)
                interventions[car] += hit
                rec.log_telemetry(car, _frame(step, hit, emergency=(car == "car1" and step == 7)))
            rec.log_learner(step * 2, {"updates": step * 4, "critic_loss": 0.1, "actor_loss": -0.2,
                                       "q": -0.3, "updates_per_s": 1000.0, "buffer_size": step * 2})
    rows, timelines = _rows(path)
    for entity in ("/map/occupancy", "/map/centerline"):
        assert rows[entity] == 1
    for car, count in interventions.items():
        assert rows[f"/map/cars/{car}/pose"] == 60
        assert rows.get(f"/map/cars/{car}/interventions", 0) == count
        assert rows[f"/plots/{car}/steering/agent"] >= 60
        assert rows[f"/plots/{car}/reward_per_20"] == 3
        assert {"step", "wall"} <= timelines[f"/map/cars/{car}/pose"]
        assert f"/map/cars/{car}/scan" in rows and f"/plots/{car}/policy_lag" in rows
    assert rows["/map/cars/car1/emergencies"] == 1 and "/map/cars/car0/emergencies" not in rows
    for key in ("critic_loss", "actor_loss", "q", "updates_per_s", "buffer_size"):
        assert rows[f"/learner/{key}"] == 60
    assert {"step", "updates", "wall"} <= timelines["/learner/q"]


def test_unreachable_viewer_does_not_stall_the_caller(tmp_path):
    rec = Recorder(builtin_track(), rrd_path=tmp_path / "r.rrd", connect_url="rerun+http://127.0.0.1:9/proxy")
    try:
        start = time.perf_counter()
        for step in range(200):
            rec.log_telemetry("car0", _frame(step, step % 7 == 0))
        assert time.perf_counter() - start < 0.5
    finally:
        rec.close(timeout=1.0)
    rows, _ = _rows(tmp_path / "r.rrd")
    assert rows["/map/cars/car0/pose"] == 200


def test_a_malformed_frame_is_counted_not_fatal(tmp_path):
    with Recorder(builtin_track(), rrd_path=tmp_path / "r.rrd") as rec:
        rec.log_telemetry("car0", {"step": 1})          # no pose
        rec.log_telemetry("car0", _frame(2, False))
    assert rec.stats.errors == 1 and rec.stats.frames == 1
