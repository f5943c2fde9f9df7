"""Rerun recording of a run: the track, every car's telemetry, the learner's statistics.

Laptop side only (rerun stays off the car).  Callers hand over plain values from any
thread; a worker thread owns the rerun stream, so a slow or unreachable viewer never
stalls training: the hand-over queue is bounded and drops (and counts) the oldest.

Entities (the map view is in map pixels, x right and y up, so no transform is needed):

    map/occupancy                     the occupancy grid (static)
    map/centerline                    the reference path (static)
    map/cars/<car>/pose               position and heading, every step
    map/cars/<car>/trail              the last `trail` positions (static: latest only)
    map/cars/<car>/scan               the LiDAR hits in the world frame (static: latest only)
    map/cars/<car>/interventions      one marker per intervention, where it happened
    map/cars/<car>/emergencies        one marker per emergency
    plots/<car>/steering/{agent,applied}   rad
    plots/<car>/reward_per_20, interventions_per_20
    plots/<car>/policy_version, policy_lag
    learner/{critic_loss, actor_loss, q, updates_per_s, buffer_size, policy_version}

Timelines: `step` (each car's control step; for learner/* the transitions stored),
`updates` (learner/* only) and `wall` (Unix time).  Only what changes slowly is
temporal; the trail and scan are static, so a long run's recording grows by a few
kB/s per car.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from shared.track import Track

AGENT_COLOUR = [66, 135, 245]
APPLIED_COLOUR = [245, 130, 48]
INTERVENTION_COLOUR = [230, 25, 75]
EMERGENCY_COLOUR = [145, 30, 180]
CAR_COLOURS = [[0, 130, 200], [60, 180, 75], [255, 225, 25], [240, 50, 230],
               [70, 240, 240], [170, 110, 40], [128, 128, 0], [0, 0, 128]]


@dataclass
class _CarState:
    colour: list
    trail: collections.deque
    window_reward: float = 0.0
    window_interventions: int = 0
    window_steps: int = 0


@dataclass
class RecorderStats:
    frames: int = 0
    dropped: int = 0
    interventions: int = 0
    emergencies: int = 0
    errors: int = 0
    last_error: str = ""
    by_car: dict = field(default_factory=dict)


class Recorder:
    """Log a run to rerun.  Sinks: an .rrd file, a viewer to connect to, a server for
    late viewers — any combination."""

    def __init__(self, track: Track, *, rrd_path: str | None = None, connect_url: str | None = None,
                 serve: bool = False, serve_port: int | None = None, recording_id: str | None = None,
                 trail: int = 200, trail_every: int = 5, scan_every: int = 2, scan_stride: int = 4,
                 queue_size: int = 10_000):
        self.track = track
        self.trail, self.trail_every = trail, max(1, trail_every)
        self.scan_every, self.scan_stride = max(1, scan_every), max(1, scan_stride)
        self.stats = RecorderStats()
        self.url: str | None = None
        self._queue: collections.deque = collections.deque(maxlen=queue_size)
        self._wake = threading.Event()
        self._closing = False
        self._cars: dict[str, _CarState] = {}
        self._height = track.free.shape[0]

        self.rec = rr.RecordingStream("viable", recording_id=recording_id)
        sinks = []
        if rrd_path is not None:
            sinks.append(rr.FileSink(str(rrd_path)))
        if connect_url:
            sinks.append(rr.GrpcSink(connect_url))          # connects in the background
        if serve:
            port = 9876 if serve_port is None else serve_port
            sinks.append(rr.GrpcServerSink(port=port, server_memory_limit="256MiB"))
            self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        # every sink at once: set_sinks replaces, so a later call would drop the file
        self.rec.set_sinks(*sinks, default_blueprint=self._blueprint([]))
        self._log_track()
        self._thread = threading.Thread(target=self._run, name="rerun-recorder", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- public
    def log_telemetry(self, car: str, frame: dict) -> None:
        """One control step of one car.  Keys: step, pose (x, y, yaw), speed,
        agent_steering, applied_steering, intervened, emergency, reward, policy_version,
        and optionally policy_lag, ranges + angle_min + angle_increment, wall (Unix s)."""
        self._put(("car", car, frame))

    def log_learner(self, stored: int, stats: dict) -> None:
        """Learner statistics when `stored` transitions have been stored: any of updates,
        critic_loss, actor_loss, q, updates_per_s, buffer_size, policy_version."""
        self._put(("learner", stored, stats))

    def close(self, timeout: float = 5.0) -> None:
        """Drain the queue, flush and close the sinks (bounded by `timeout`)."""
        self._closing = True
        self._wake.set()
        self._thread.join(timeout)
        try:
            self.rec.flush(timeout_sec=timeout)
        except Exception as e:       # an unreachable viewer must not fail the run
            self._error(e)
        self.rec.disconnect()      # closes the file (writes its footer)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -------------------------------------------------------------- internals
    def _put(self, item) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.stats.dropped += 1
        self._queue.append(item)
        self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait(0.2)
            self._wake.clear()
            while self._queue:
                kind, key, payload = self._queue.popleft()
                try:
                    if kind == "car":
                        self._log_car(key, payload)
                    else:
                        self._log_learner(key, payload)
                except Exception as e:    # a malformed frame is counted, never fatal
                    self._error(e)
            if self._closing:
                return

    def _error(self, e: Exception) -> None:
        self.stats.errors += 1
        self.stats.last_error = f"{type(e).__name__}: {e}"

    def _px(self, x, y) -> np.ndarray:
        """World metres -> map pixels (x right, y up from the bottom edge of the image)."""
        mx, my = self.track.world_to_map(np.asarray(x, float), np.asarray(y, float))
        return np.stack([np.asarray(mx) / self.track.resolution,
                         self._height - np.asarray(my) / self.track.resolution], axis=-1)

    def _log_track(self) -> None:
        image = np.flipud(np.where(self.track.free, 255, 40).astype(np.uint8))
        self.rec.log("map/occupancy", rr.Image(image, draw_order=-10), static=True)
        loop = np.vstack([self.track.centerline, self.track.centerline[:1]])
        self.rec.log("map/centerline", rr.LineStrips2D([self._px(loop[:, 0], loop[:, 1])],
                                                       colors=[[120, 120, 120]], radii=0.5), static=True)

    def _car(self, car: str) -> _CarState:
        state = self._cars.get(car)
        if state is None:
            state = _CarState(CAR_COLOURS[len(self._cars) % len(CAR_COLOURS)], collections.deque(maxlen=self.trail))
            self._cars[car] = state
            self.stats.by_car[car] = 0
            base = f"plots/{car}/steering"
            self.rec.log(f"{base}/agent", rr.SeriesLines(colors=[AGENT_COLOUR], names="agent"), static=True)
            self.rec.log(f"{base}/applied", rr.SeriesLines(colors=[APPLIED_COLOUR], names="applied"), static=True)
            self.rec.send_blueprint(self._blueprint(list(self._cars)), make_active=True, make_default=True)
        return state

    def _log_car(self, car: str, f: dict) -> None:
        state = self._car(car)
        step = int(f["step"])
        self.rec.set_time("step", sequence=step)      # thread-local: set in this thread
        self.rec.set_time("wall", timestamp=float(f.get("wall", time.time())))
        x, y, yaw = (float(v) for v in f["pose"])
        p = self._px(x, y)
        base = f"map/cars/{car}"
        heading = self._px(x + 0.6 * math.cos(yaw), y + 0.6 * math.sin(yaw)) - p
        self.rec.log(f"{base}/pose", rr.Arrows2D(origins=[p], vectors=[heading], colors=[state.colour],
                                                 labels=[car], radii=1.0))
        state.trail.append(p)
        if len(state.trail) > 1 and step % self.trail_every == 0:
            self.rec.log(f"{base}/trail", rr.LineStrips2D([np.array(state.trail)], colors=[state.colour], radii=0.4),
                         static=True)
        ranges = f.get("ranges")
        if ranges is not None and len(ranges) and step % self.scan_every == 0:
            r = np.asarray(ranges, dtype=np.float64)[:: self.scan_stride]
            a = f["angle_min"] + f["angle_increment"] * self.scan_stride * np.arange(len(r))
            ok = np.isfinite(r) & (r > 0) & (r < 29.9)
            hits = self._px(x + r[ok] * np.cos(yaw + a[ok]), y + r[ok] * np.sin(yaw + a[ok]))
            self.rec.log(f"{base}/scan", rr.Points2D(hits, colors=[[255, 80, 80]], radii=0.6), static=True)
        if f.get("intervened"):
            self.stats.interventions += 1
            self.rec.log(f"{base}/interventions", rr.Points2D([p], colors=[INTERVENTION_COLOUR], radii=2.0))
        if f.get("emergency"):
            self.stats.emergencies += 1
            self.rec.log(f"{base}/emergencies", rr.Points2D([p], colors=[EMERGENCY_COLOUR], radii=3.0))

        plots = f"plots/{car}"
        self.rec.log(f"{plots}/steering/agent", rr.Scalars(float(f["agent_steering"])))
        self.rec.log(f"{plots}/steering/applied", rr.Scalars(float(f["applied_steering"])))
        if "policy_version" in f:
            self.rec.log(f"{plots}/policy_version", rr.Scalars(float(f["policy_version"])))
        if "policy_lag" in f:
            self.rec.log(f"{plots}/policy_lag", rr.Scalars(float(f["policy_lag"])))
        state.window_reward += float(f.get("reward", 0.0))
        state.window_interventions += int(bool(f.get("intervened")))
        state.window_steps += 1
        if state.window_steps == 20:
            self.rec.log(f"{plots}/reward_per_20", rr.Scalars(state.window_reward))
            self.rec.log(f"{plots}/interventions_per_20", rr.Scalars(float(state.window_interventions)))
            state.window_reward, state.window_interventions, state.window_steps = 0.0, 0, 0
        self.stats.frames += 1
        self.stats.by_car[car] += 1

    def _log_learner(self, stored: int, stats: dict) -> None:
        self.rec.set_time("step", sequence=int(stored))
        if stats.get("updates") is not None:
            self.rec.set_time("updates", sequence=int(stats["updates"]))
        self.rec.set_time("wall", timestamp=float(stats.get("wall", time.time())))
        for key in ("critic_loss", "actor_loss", "q", "updates_per_s", "buffer_size", "policy_version"):
            if key in stats and stats[key] is not None:
                self.rec.log(f"learner/{key}", rr.Scalars(float(stats[key])))

    def _blueprint(self, cars: list[str]) -> rrb.Blueprint:
        """Live map | all interventions ever | per-car and learner plots."""
        live = rrb.Spatial2DView(origin="/map", name="Track (live)")
        history = rrb.Spatial2DView(
            origin="/map", name="Interventions (whole run)",
            contents=["/map/occupancy", "/map/centerline"]
            + [f"/map/cars/{c}/{kind}" for c in cars for kind in ("interventions", "emergencies")],
            time_ranges=[rrb.VisibleTimeRange("step", start=rrb.TimeRangeBoundary.infinite(),
                                              end=rrb.TimeRangeBoundary.infinite())])
        car_plots = [rrb.TimeSeriesView(origin=f"/plots/{c}", name=f"{c}: steering, reward, policy")
                     for c in cars] or [rrb.TimeSeriesView(origin="/plots", name="Cars")]
        return rrb.Blueprint(
            rrb.Horizontal(rrb.Vertical(live, history, row_shares=[2, 1]),
                           rrb.Vertical(*car_plots, rrb.TimeSeriesView(origin="/learner", name="Learner")),
                           column_shares=[3, 2]),
            collapse_panels=False)
