"""The rerun recording, read back with rerun's own reader."""

from __future__ import annotations

import signal
import time
import warnings

import numpy as np
import pytest

pytest.importorskip("rerun")

from rerun.chunk import RrdReader  # noqa: E402

from learner.recorder import Recorder, RecorderStats  # noqa: E402
from learner.recorder_process import RecorderProcess  # noqa: E402
from shared.errors import InputError  # noqa: E402
from shared.builtin_track import builtin_track  # noqa: E402
from shared.messages import Telemetry  # noqa: E402


def telemetry(car: str, step: int, intervened: bool = False, emergency: str = "") -> Telemetry:
    return Telemetry(car, step, 1_700_000_000.0 + 0.1 * step, (0.2 * step, 0.1, 0.0), 2.0, 0.3,
                     -0.1 if intervened else 0.3, intervened, step // 10, reward=-1.0 if intervened else 0.1,
                     emergency=emergency, scan=np.full(1080, 4.0, np.float32), scan_angle_min=-2.35,
                     scan_angle_increment=4.7 / 1079)


def read(path) -> tuple[dict, dict]:
    """Rows per entity and the timelines each entity's temporal rows carry."""
    rows, timelines = {}, {}
    for chunk in RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return rows, timelines


def temporal_rows(path, entity: str) -> int:
    return sum(c.num_rows for c in RrdReader(str(path)).stream() if c.entity_path == entity and not c.is_static)


@pytest.mark.parametrize("recorder", [Recorder, RecorderProcess], ids=["in-process", "own-process"])
def test_recording_has_the_track_cars_plots_and_one_marker_per_intervention(tmp_path, recorder):
    path = tmp_path / "recording.rrd"
    rng = np.random.default_rng(0)
    interventions = {"car0": 0, "car1": 0}
    with recorder(builtin_track(), rrd_path=path, tick_s=0.02) as rec:
        for step in range(60):
            for car in interventions:
                hit = bool(rng.random() < 0.2)
                interventions[car] += hit
                rec.log_telemetry(telemetry(car, step, hit, "stale policy" if car == "car1" and step == 7 else ""),
                                  learner_version=step // 10 + 1)
            rec.log_learner(step * 2, {"updates": step * 4, "critic_loss": 0.1, "actor_loss": -0.2,
                                       "q": -0.3, "updates_per_s": 1000.0, "buffer_size": step * 2,
                                       "policy_version": step // 10 + 1})
            if step % 20 == 0:
                time.sleep(0.05)             # several drains, as in a live run
    rows, timelines = read(path)
    for entity in ("/map/occupancy", "/map/centerline"):
        assert rows[entity] == 1
    counts = rec.stats.as_dict()
    assert counts["interventions"] == sum(interventions.values()) and counts["errors"] == 0
    assert counts["frames"] == 120 and counts["dropped"] == 0
    for car, count in interventions.items():
        assert temporal_rows(path, f"/map/cars/{car}/pose") == 60
        assert temporal_rows(path, f"/map/history/{car}/interventions") == count
        assert temporal_rows(path, f"/plots/steering/{car}/agent") == 60
        assert temporal_rows(path, f"/plots/steering/{car}/applied") == 60
        assert temporal_rows(path, f"/plots/reward_per_20/{car}") == 2      # blocks 0-19, 20-39 are complete
        assert temporal_rows(path, f"/plots/policy_lag/{car}") == 60
        assert temporal_rows(path, f"/map/cars/{car}/scan") == 30          # every second step
        assert {"step", "wall"} <= timelines[f"/map/cars/{car}/pose"]
        assert f"/map/cars/{car}/trail" in rows and f"/map/history/{car}/path" in rows
    assert temporal_rows(path, "/map/history/car1/emergencies") == 1
    assert temporal_rows(path, "/map/history/car0/emergencies") == 0
    for key in ("critic_loss", "actor_loss", "q", "updates_per_s", "buffer_size", "policy_version"):
        assert temporal_rows(path, f"/learner/{key}") == 60
    assert {"step", "wall"} <= timelines["/learner/q"]


def test_the_scan_is_in_the_world_frame(tmp_path):
    """A beam straight ahead of a car at (x, y) facing +x hits at (x + r, y)."""
    track = builtin_track()
    rec = Recorder(track, tick_s=0.02)
    try:
        t = Telemetry("car0", 0, 0.0, (1.0, 0.5, 0.0), 1.0, 0.0, 0.0, False, 0, scan=np.array([3.0], np.float32),
                      scan_angle_min=0.0, scan_angle_increment=0.1)
        hits = rec.scan_hits(t)
        assert np.allclose(hits, rec.pixels(4.0, 0.5)[None], atol=1e-4)
    finally:
        rec.close()


def test_unreachable_viewer_does_not_stall_the_caller(tmp_path):
    rec = Recorder(builtin_track(), rrd_path=tmp_path / "r.rrd", connect_url="rerun+http://127.0.0.1:9/proxy",
                   tick_s=0.02)
    try:
        start = time.perf_counter()
        for step in range(200):
            rec.log_telemetry(telemetry("car0", step, step % 7 == 0))
        assert time.perf_counter() - start < 0.5
    finally:
        start = time.perf_counter()
        rec.close(timeout=1.0)
        assert time.perf_counter() - start < 3.0
    assert temporal_rows(tmp_path / "r.rrd", "/map/cars/car0/pose") == 200


def test_a_racing_run_draws_the_kernel_speed_envelope_on_the_centerline(tmp_path):
    track = builtin_track()
    envelope = np.linspace(0.0, 8.0, len(track.centerline))
    with Recorder(track, rrd_path=tmp_path / "r.rrd", envelope=envelope) as rec:
        rec.log_telemetry(telemetry("car0", 1))
    chunks = [c for c in RrdReader(str(tmp_path / "r.rrd")).stream() if c.entity_path == "/map/speed_envelope"]
    assert len(chunks) == 1 and chunks[0].is_static
    batch = chunks[0].to_record_batch()
    strips, colours = (batch.column(f"LineStrips2D:{c}")[0].as_py() for c in ("strips", "colors"))
    assert len(strips) == len(colours) == len(track.centerline), "a segment per centerline point"
    rgb = [(c >> 24, (c >> 16) & 255, (c >> 8) & 255) for c in (colours[0], colours[-1])]
    assert rgb == [(49, 54, 149), (215, 48, 39)], "0 m/s blue, 8 m/s red: the cars' path colours"
    with Recorder(track, rrd_path=tmp_path / "plain.rrd") as rec:       # a steering run: no envelope
        rec.log_telemetry(telemetry("car0", 1))
    assert "/map/speed_envelope" not in read(tmp_path / "plain.rrd")[0]


def test_a_malformed_frame_is_counted_not_fatal(tmp_path):
    with Recorder(builtin_track(), rrd_path=tmp_path / "r.rrd") as rec:
        rec.log_telemetry(Telemetry("car0", 1, 0.0, (float("nan"),), 1.0, 0.0, 0.0, False, 0))   # no pose
        time.sleep(0.3)
        rec.log_telemetry(telemetry("car0", 2))
    assert rec.stats.errors == 1 and rec.stats.frames == 1
    assert isinstance(rec.stats, RecorderStats)


def wait_for_rows(path, entity: str, n: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")       # no footer yet: the file is still being written
                if temporal_rows(path, entity) >= n:
                    return
        except Exception:  # noqa: BLE001 - a half-written chunk
            pass
        time.sleep(0.2)


def test_a_viewer_that_connects_late_to_the_server_gets_the_whole_run(tmp_path):
    import shutil
    import socket
    import subprocess

    cli = shutil.which("rerun")
    if cli is None:
        pytest.skip("the rerun command is not installed")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec = Recorder(builtin_track(), serve=True, serve_port=port, tick_s=0.02)
    viewer = None
    try:
        for step in range(30):
            rec.log_telemetry(telemetry("car0", step, step % 3 == 0))
        time.sleep(0.3)                                   # logged before any viewer exists
        viewer = subprocess.Popen([cli, rec.url, "--save", str(tmp_path / "late.rrd")],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_for_rows(tmp_path / "late.rrd", "/map/cars/car0/pose", 30, timeout=60.0)   # ~1 s; a cold start is slower
        wait_for_rows(tmp_path / "late.rrd", "/map/history/car0/interventions", 10, timeout=10.0)
    finally:
        if viewer is not None:
            # The receiver has written what it got (read above); SIGINT asks it to finish the
            # file and exit.  It sometimes does not exit: then it is killed, and the file still
            # holds every chunk it wrote (read below without its footer).
            viewer.send_signal(signal.SIGINT)
            try:
                viewer.wait(timeout=10)
            except subprocess.TimeoutExpired:
                viewer.kill()
                viewer.wait()
        rec.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")               # a killed receiver wrote no footer
        assert temporal_rows(tmp_path / "late.rrd", "/map/history/car0/interventions") == 10
        assert temporal_rows(tmp_path / "late.rrd", "/map/cars/car0/pose") == 30


def test_the_recorder_process_refuses_a_bad_sink_as_the_recorder_does(tmp_path):
    with pytest.raises(InputError, match="folder does not exist"):
        RecorderProcess(builtin_track(), rrd_path=tmp_path / "missing" / "recording.rrd")


def _make_recorder_and_die(path: str, conn) -> None:
    import os

    rec = RecorderProcess(builtin_track(), rrd_path=path)
    conn.send(rec.pid)
    conn.close()
    os._exit(1)                         # as a kill -9 would: nothing closes the recorder


def test_the_recorder_process_exits_when_its_parent_is_killed(tmp_path):
    import multiprocessing as mp

    from tests.processes import still_running

    ctx = mp.get_context("spawn")
    parent_end, child_end = ctx.Pipe()
    p = ctx.Process(target=_make_recorder_and_die, args=(str(tmp_path / "r.rrd"), child_end))
    p.start()
    try:
        pid = parent_end.recv()
        p.join(30)
        assert not still_running([pid], within=10.0), "the orphaned recorder process is still running"
    finally:
        if p.is_alive():
            p.kill()


def test_closing_a_stuck_recorder_process_takes_its_timeout_not_more(tmp_path):
    """A child that takes nothing more (stopped here) is killed once `timeout` is spent in all."""
    import os
    import signal

    rec = RecorderProcess(builtin_track(), rrd_path=tmp_path / "r.rrd")
    os.kill(rec.pid, signal.SIGSTOP)
    start = time.perf_counter()
    rec.close(timeout=2.0)
    took = time.perf_counter() - start
    assert not rec.alive
    assert took < 4.0, f"close took {took:.1f} s"


def test_a_racing_car_gets_its_speeds_plotted_and_its_path_coloured_by_speed(tmp_path):
    from dataclasses import replace

    from learner.recorder import SPEED_SCALE, speed_colours

    path = tmp_path / "race.rrd"
    with Recorder(builtin_track(), rrd_path=path, tick_s=0.02) as rec:
        for step in range(30):
            t = replace(telemetry("car0", step), speed=2.0 + 0.2 * step, speed_agent=3.0 + 0.2 * step,
                        speed_applied=2.5 + 0.2 * step)
            rec.log_telemetry(t, learner_version=1)
    assert rec.stats.as_dict()["errors"] == 0
    assert temporal_rows(path, "/plots/speed/car0/agent") == 30
    assert temporal_rows(path, "/plots/speed/car0/applied") == 30
    assert temporal_rows(path, "/map/history/car0/path") >= 1
    slow, fast = speed_colours(np.array([0.0, SPEED_SCALE]))
    assert slow[2] > slow[0] and fast[0] > fast[2], "blue when slow, red at speed"
