"""Rerun recording of a run: the track, every car's telemetry, the learner's statistics.

Laptop side only (rerun stays off the car).  Callers hand over what they have from any
thread (a deque append, nothing more); a worker thread wakes every `tick_s`, turns what
a car sent in the last `batch_s` into a few column-wise rerun calls, and sends them to
every sink (so the live view lags by up to `batch_s`: fewer, larger chunks keep the
file and the process small).  So
logging costs the training thread little, and a slow or unreachable viewer never stalls
it: the viewer gets its own stream, connected from its own thread, and is given up
(memory freed) if it stays unreachable.

Entities, in map pixels (x right, y down, the occupancy image's own frame: no transform):

    map/occupancy, map/centerline              the track (static)
    map/cars/<car>/pose                        arrow at the car's pose, every step
    map/cars/<car>/scan                        LiDAR hits in the world frame, every `scan_every` steps
    map/cars/<car>/trail                       the last `trail` positions (static: latest only)
    map/history/<car>/path                     where the car drove (segments over time; a racing car's
                                               coloured by its speed, blue 0 to red SPEED_SCALE m/s)
    map/history/<car>/interventions            one point per intervention, where it happened
    map/history/<car>/emergencies              one point per emergency stop
    plots/steering/<car>/{agent,applied}       rad
    plots/{reward_per_20,interventions_per_20}/<car>
    plots/{policy_version,policy_lag,speed}/<car>
    plots/speed/<car>/{agent,applied}          a racing car's speed asked for and commanded (m/s)
    learner/{critic_loss,actor_loss,q,updates_per_s,buffer_size,policy_version}

Timelines: `step` (a car's control step; learner rows at the newest step any car has
reported) and `wall` (Unix time: the actor's clock for car rows, the learner's for
learner rows).  The default blueprint shows the live track, the whole run's paths and
interventions, and the time series, on the `step` timeline.
"""

from __future__ import annotations

import collections
import io
import logging
import math
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

# The recording's file is written without rerun's footer (see `Recorder`); rerun warns
# about that each time one opens.  Said once here, in the docs, instead (only where the
# user has not chosen a log filter; rerun reads it when it loads).
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb
from PIL import Image

from shared.errors import InputError
from shared.messages import Rejections, Telemetry, decode_learner_stats, decode_telemetry
from shared.track import Track

log = logging.getLogger("viable.recorder")

APPLICATION = "viable"
APPLIED_COLOUR = [245, 130, 48]
SPEED_SCALE = 8.0           # m/s at the red end of a racing car's path colour
INTERVENTION_COLOUR = [230, 25, 75]
EMERGENCY_COLOUR = [145, 30, 180]
SCAN_COLOUR = [255, 80, 80]
CAR_COLOURS = [[0, 130, 200], [60, 180, 75], [255, 200, 25], [240, 50, 230],
               [70, 200, 200], [170, 110, 40], [128, 128, 0], [0, 0, 128]]
LEARNER_SERIES = ("critic_loss", "actor_loss", "q", "updates_per_s", "buffer_size", "policy_version")
DEFAULT_PORT = 9876


def speed_colours(speeds: np.ndarray) -> np.ndarray:
    """RGB per speed: blue at 0, through green and yellow, to red at SPEED_SCALE and above."""
    t = np.clip(np.asarray(speeds, np.float64) / SPEED_SCALE, 0.0, 1.0)
    stops = np.array([[49, 54, 149], [69, 180, 100], [250, 210, 40], [215, 48, 39]], np.float64)
    at = t * (len(stops) - 1)
    i = np.minimum(at.astype(int), len(stops) - 2)
    f = (at - i)[:, None]
    return ((1 - f) * stops[i] + f * stops[i + 1]).astype(np.uint8)


@dataclass
class RecorderStats:
    frames: int = 0                 # telemetry records logged
    dropped: int = 0                # items the full hand-over queue pushed out
    missed: int = 0                 # control steps that never arrived (gaps in a car's steps)
    interventions: int = 0          # markers logged
    emergencies: int = 0
    learner_rows: int = 0
    errors: int = 0                 # items that could not be logged (malformed)
    last_error: str = ""
    viewer: str = ""                # "", "connecting", "connected", "unreachable"
    by_car: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


@dataclass
class _Car:
    colour: list
    trail: collections.deque
    last_step: int | None = None
    last_position: np.ndarray | None = None
    block: int | None = None        # the 20-step block being summed
    block_reward: float = 0.0
    block_interventions: int = 0
    index: int = 0                  # order of arrival: car 0 gets the contrasting "applied" colour
    trail_logged: float = 0.0
    trail_dirty: bool = False


class Recorder:
    """Log a run to rerun.  Sinks, any combination: an .rrd file (`rrd_path`), a viewer
    to connect to (`connect_url`, e.g. rerun+http://laptop:9876/proxy), a gRPC server
    that late viewers connect to (`serve`; `self.url` says where)."""

    def __init__(self, track: Track, *, rrd_path: str | None = None, connect_url: str | None = None,
                 serve: bool = False, serve_port: int | None = None, serve_memory: str = "256MiB",
                 recording_id: str | None = None, trail: int = 200, scan_every: int = 2, scan_stride: int = 2,
                 tick_s: float = 0.1, batch_s: float = 1.0, learner_batch_s: float = 5.0,
                 trail_every_s: float = 0.5, queue_size: int = 20_000, viewer_give_up_s: float = 30.0):
        self.track = track
        self.trail, self.scan_every, self.scan_stride = trail, max(1, scan_every), max(1, scan_stride)
        self.tick_s, self.trail_every_s = tick_s, trail_every_s
        self.batch_s, self.learner_batch_s = batch_s, learner_batch_s
        self._held: dict[str, list] = {}            # car (or "" for the learner) -> items not sent yet
        self._held_since: dict[str, float] = {}
        self.stats = RecorderStats()
        self.url: str | None = None
        self.recording_id = recording_id or str(uuid.uuid4())
        self._queue: collections.deque = collections.deque(maxlen=queue_size)
        self._closing = threading.Event()
        self._cars: dict[str, _Car] = {}
        self._newest_step = -1
        self._height = track.free.shape[0]
        self._streams: list[rr.RecordingStream] = []
        self._viewer: _ViewerLink | None = None

        sinks = []
        if rrd_path is not None and not os.path.isdir(os.path.dirname(os.path.abspath(rrd_path))):
            raise InputError(str(rrd_path), "cannot record there: its folder does not exist")
        if rrd_path is not None:
            # No footer: rerun's footer indexes every chunk, and the sink keeps that index in
            # memory until the file closes -- about 0.4 kB per chunk, 45-50 MB per car-hour.
            # Without it the file is read by a scan (`rerun rrd optimize` adds one).
            sinks.append(rr.FileSink(str(rrd_path), write_footer=False))
        if serve:
            port = DEFAULT_PORT if serve_port is None else serve_port
            _check_port_free(port)
            sinks.append(rr.GrpcServerSink(port=port, server_memory_limit=serve_memory))
            self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        if sinks:
            rec = self._new_stream()
            try:
                rec.set_sinks(*sinks, default_blueprint=blueprint())   # all at once: set_sinks replaces
            except RuntimeError as e:       # e.g. the file's folder does not exist
                raise InputError(str(rrd_path) if rrd_path is not None else "--serve",
                                 f"cannot record there: {e}") from None
            self._log_track(rec)
            self._streams.append(rec)
        if connect_url:
            self.stats.viewer = "connecting"
            self._viewer = _ViewerLink(self.stats, self._new_stream, self._log_track, self._error, connect_url,
                                       viewer_give_up_s)
        self._thread = threading.Thread(target=self._run, name="rerun-recorder", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- public
    def log_telemetry(self, t: Telemetry, learner_version: int | None = None) -> None:
        """One control step of one car, as the telemetry message carries it;
        `learner_version` (the learner's newest policy) gives the policy lag."""
        self._put(("car", t, learner_version))

    def log_learner(self, stored: int, stats: dict) -> None:
        """Learner statistics when `stored` transitions are in replay: any of updates,
        critic_loss, actor_loss, q, updates_per_s, buffer_size, policy_version, wall."""
        self._put(("learner", stored, {"wall": time.time(), **stats}))     # a row's own "wall" wins

    def close(self, timeout: float = 5.0) -> None:
        """Log what is queued, then flush and close every sink (bounded by `timeout`;
        a viewer that cannot take the rest in time loses it, the file does not)."""
        self._closing.set()
        self._thread.join(timeout)
        for rec in self._streams:
            try:
                rec.flush(timeout_sec=timeout)
            except Exception as e:          # noqa: BLE001 - a sink failing must not fail the run
                self._error(e)
            rec.disconnect()                # closes the file
        if self._viewer is not None:
            self._viewer.close(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -------------------------------------------------------------- internals
    def _new_stream(self) -> rr.RecordingStream:
        return rr.RecordingStream(APPLICATION, recording_id=self.recording_id)

    def _put(self, item) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.stats.dropped += 1
        self._queue.append(item)

    def _run(self) -> None:
        while True:
            closing = self._closing.wait(self.tick_s)
            self._drain(final=closing)
            if closing:
                return

    def _drain(self, final: bool = False) -> None:
        """Log what has waited long enough: one batch of column-wise calls per car.
        Every call makes one chunk per entity, and each chunk costs about 1 kB in the
        file and in memory whatever its rows, so a car's frames are held for `batch_s`
        (the learner's rows for `learner_batch_s`) and sent together."""
        now = time.monotonic()
        while self._queue:
            kind, a, b = self._queue.popleft()
            key = a.car if kind == "car" else ""
            if key not in self._held:
                self._held[key], self._held_since[key] = [], now
            self._held[key].append((a, b))
        cars: dict[str, list] = {}
        learner: list = []
        for key in list(self._held):
            wait = self.learner_batch_s if key == "" else self.batch_s
            if final or now - self._held_since[key] >= wait:
                items = self._held.pop(key)
                del self._held_since[key]
                if key == "":
                    learner = items
                else:
                    cars[key] = items
        out = _Batch()
        for car, frames in cars.items():
            try:
                self._car_batch(out, car, frames)
            except Exception as e:          # noqa: BLE001 - a malformed frame is counted, never fatal
                self._error(e)
        for car, state in self._cars.items():
            if state.trail_dirty and len(state.trail) > 1 and (final or now - state.trail_logged >= self.trail_every_s):
                out.static(f"map/cars/{car}/trail", rr.LineStrips2D([np.array(state.trail)]))
                state.trail_logged, state.trail_dirty = now, False
        if learner:
            try:
                self._learner_batch(out, learner)
            except Exception as e:          # noqa: BLE001
                self._error(e)
        streams = list(self._streams)
        if self._viewer is not None and self._viewer.stream is not None:
            streams.append(self._viewer.stream)
        for rec in streams:
            try:
                out.send(rec)
            except Exception as e:          # noqa: BLE001 - a failing sink must not stop the others
                self._error(e)

    def _error(self, e: Exception) -> None:
        self.stats.errors += 1
        self.stats.last_error = f"{type(e).__name__}: {e}"

    def pixels(self, x, y) -> np.ndarray:
        """World metres -> map pixels (x right, y down from the top edge of the image)."""
        mx, my = self.track.world_to_map(np.asarray(x, float), np.asarray(y, float))
        return np.stack([np.asarray(mx) / self.track.resolution,
                         self._height - np.asarray(my) / self.track.resolution], axis=-1).astype(np.float32)

    def _log_track(self, rec: rr.RecordingStream) -> None:
        image = np.flipud(np.where(self.track.free, 255, 40).astype(np.uint8))
        png = io.BytesIO()
        Image.fromarray(image).save(png, format="PNG")
        rec.log("map/occupancy", rr.EncodedImage(contents=png.getvalue(), media_type="image/png", draw_order=-10),
                static=True)
        loop = np.vstack([self.track.centerline, self.track.centerline[:1]])
        rec.log("map/centerline", rr.LineStrips2D([self.pixels(loop[:, 0], loop[:, 1])], colors=[[150, 150, 150]],
                                                  radii=0.5, draw_order=-5), static=True)
        for car, state in list(self._cars.items()):
            for path, archetype in self._car_styles(car, state):
                rec.log(path, archetype, static=True)

    def _car_styles(self, car: str, state: _Car):
        """What stays the same for a car's entities (logged once, static)."""
        c = state.colour
        light = [int(v + (255 - v) * 0.5) for v in c]
        yield f"map/cars/{car}/pose", rr.Arrows2D.from_fields(colors=[c], labels=[car], radii=1.5)
        yield f"map/cars/{car}/scan", rr.Points2D.from_fields(colors=[SCAN_COLOUR], radii=0.8)
        yield f"map/cars/{car}/trail", rr.LineStrips2D.from_fields(colors=[c], radii=0.6)
        yield f"map/history/{car}/path", rr.LineStrips2D.from_fields(colors=[light], radii=0.4)
        yield f"map/history/{car}/interventions", rr.Points2D.from_fields(colors=[INTERVENTION_COLOUR], radii=3.0)
        yield f"map/history/{car}/emergencies", rr.Points2D.from_fields(colors=[EMERGENCY_COLOUR], radii=4.0)
        yield f"plots/steering/{car}/agent", rr.SeriesLines(colors=[c], names=[f"{car} agent"])
        yield f"plots/steering/{car}/applied", rr.SeriesLines(colors=[APPLIED_COLOUR if state.index == 0 else light],
                                                               names=[f"{car} applied"])
        yield f"plots/speed/{car}/agent", rr.SeriesLines(colors=[c], names=[f"{car} agent"])
        yield f"plots/speed/{car}/applied", rr.SeriesLines(colors=[APPLIED_COLOUR if state.index == 0 else light],
                                                            names=[f"{car} applied"])
        for series in ("reward_per_20", "interventions_per_20", "policy_version", "policy_lag", "speed"):
            yield f"plots/{series}/{car}", rr.SeriesLines(colors=[c], names=[car])

    def _car(self, car: str) -> _Car:
        state = self._cars.get(car)
        if state is None:
            n = len(self._cars)
            state = _Car(CAR_COLOURS[n % len(CAR_COLOURS)], collections.deque(maxlen=self.trail), index=n)
            self._cars[car] = state
            self.stats.by_car[car] = {"frames": 0, "missed": 0, "interventions": 0}
            styles = list(self._car_styles(car, state))
            for rec in self._streams + ([self._viewer.stream] if self._viewer and self._viewer.stream else []):
                for path, archetype in styles:
                    rec.log(path, archetype, static=True)
        return state

    def _car_batch(self, out: "_Batch", car: str, frames: list) -> None:
        frames = [f for f in frames if self._loggable(f[0])]
        if not frames:
            return
        msgs = [t for t, _ in frames]
        steps = np.array([t.step for t in msgs], dtype=np.int64)
        walls = np.array([t.time for t in msgs], dtype=np.float64)
        pose = np.array([t.pose for t in msgs], dtype=np.float64).reshape(-1, 3)
        state = self._car(car)
        by_car = self.stats.by_car[car]
        for s in steps:                                     # gaps: steps that never arrived
            if state.last_step is not None and s > state.last_step + 1:
                gap = int(s - state.last_step - 1)
                self.stats.missed += gap
                by_car["missed"] += gap
            state.last_step = int(s)
        self._newest_step = max(self._newest_step, int(steps.max()))
        index = lambda rows=slice(None): [rr.TimeColumn("step", sequence=steps[rows]),  # noqa: E731
                                          rr.TimeColumn("wall", timestamp=walls[rows])]

        x, y, yaw = pose[:, 0], pose[:, 1], pose[:, 2]
        p = self.pixels(x, y)
        heading = self.pixels(x + 0.6 * np.cos(yaw), y + 0.6 * np.sin(yaw)) - p
        out.columns(f"map/cars/{car}/pose", index(), rr.Arrows2D.columns(origins=p, vectors=heading))
        state.trail.extend(p)
        state.trail_dirty = True
        segment = p if state.last_position is None else np.vstack([state.last_position[None], p])
        state.last_position = p[-1]
        racing = msgs[-1].speed_agent is not None
        if len(segment) > 1 and racing:             # one piece per step, coloured by its speed
            pieces = [segment[i:i + 2] for i in range(len(segment) - 1)]
            speeds = np.array([t.speed for t in msgs])[-len(pieces):]
            out.columns(f"map/history/{car}/path", index(slice(-1, None)),
                        rr.LineStrips2D.columns(strips=pieces, colors=speed_colours(speeds)).partition([len(pieces)]))
        elif len(segment) > 1:
            out.columns(f"map/history/{car}/path", index(slice(-1, None)),
                        rr.LineStrips2D.columns(strips=[segment]))

        scans = [i for i, t in enumerate(msgs) if t.step % self.scan_every == 0 and len(t.scan)]
        if scans:
            hits = [self.scan_hits(msgs[i]) for i in scans]
            out.columns(f"map/cars/{car}/scan", index(np.array(scans)),
                        rr.Points2D.columns(positions=np.concatenate(hits).reshape(-1, 2))
                        .partition([len(h) for h in hits]))

        for flag, path, counter in (("intervened", "interventions", "interventions"),
                                    ("emergency", "emergencies", "emergencies")):
            rows = np.array([i for i, t in enumerate(msgs) if getattr(t, flag)], dtype=np.int64)
            if len(rows):
                out.columns(f"map/history/{car}/{path}", index(rows), rr.Points2D.columns(positions=p[rows]))
                setattr(self.stats, counter, getattr(self.stats, counter) + len(rows))
                if counter == "interventions":
                    by_car["interventions"] += len(rows)

        agent = np.array([t.steer_agent for t in msgs])
        applied = np.array([t.steer_applied for t in msgs])
        out.columns(f"plots/steering/{car}/agent", index(), rr.Scalars.columns(scalars=agent))
        out.columns(f"plots/steering/{car}/applied", index(), rr.Scalars.columns(scalars=applied))
        out.columns(f"plots/speed/{car}", index(), rr.Scalars.columns(scalars=[t.speed for t in msgs]))
        if racing:
            for which in ("agent", "applied"):
                out.columns(f"plots/speed/{car}/{which}", index(),
                            rr.Scalars.columns(scalars=[getattr(t, f"speed_{which}") or 0.0 for t in msgs]))
        out.columns(f"plots/policy_version/{car}", index(),
                    rr.Scalars.columns(scalars=[float(t.policy_version) for t in msgs]))
        # behind the learner's newest, or 0 when a car runs newer weights than it has reported
        lag = [(i, max(0, v - t.policy_version)) for i, (t, v) in enumerate(frames) if v is not None]
        if lag:
            out.columns(f"plots/policy_lag/{car}", index(np.array([i for i, _ in lag])),
                        rr.Scalars.columns(scalars=[float(v) for _, v in lag]))
        self._blocks(out, car, state, msgs)
        self.stats.frames += len(msgs)
        by_car["frames"] += len(msgs)

    def _loggable(self, t: Telemetry) -> bool:
        """What decode_telemetry guarantees, for frames handed over in-process."""
        try:
            ok = (len(t.pose) == 3 and all(math.isfinite(float(v)) for v in t.pose) and int(t.step) >= 0
                  and math.isfinite(float(t.time)))
        except (TypeError, ValueError) as e:
            self._error(e)
            return False
        if not ok:
            self._error(ValueError(f"{t.car} step {t.step}: pose or time not finite"))
        return ok

    def _blocks(self, out: "_Batch", car: str, state: _Car, msgs: list[Telemetry]) -> None:
        """Reward and interventions summed over blocks of 20 steps (0-19, 20-39, ...),
        logged at a block's last step once the next block starts."""
        ends, walls, rewards, counts = [], [], [], []
        for t in msgs:
            block = t.step // 20
            if state.block is not None and block != state.block:
                ends.append(state.block * 20 + 19)
                walls.append(t.time)
                rewards.append(state.block_reward)
                counts.append(float(state.block_interventions))
                state.block_reward, state.block_interventions = 0.0, 0
            state.block = block
            state.block_reward += t.reward
            state.block_interventions += int(t.intervened)
        if ends:
            index = [rr.TimeColumn("step", sequence=ends), rr.TimeColumn("wall", timestamp=walls)]
            out.columns(f"plots/reward_per_20/{car}", index, rr.Scalars.columns(scalars=rewards))
            out.columns(f"plots/interventions_per_20/{car}", index, rr.Scalars.columns(scalars=counts))

    def scan_hits(self, t: Telemetry) -> np.ndarray:
        r = np.asarray(t.scan, dtype=np.float64)[:: self.scan_stride]
        a = t.scan_angle_min + t.scan_angle_increment * self.scan_stride * np.arange(len(r))
        ok = np.isfinite(r) & (r > 0.0) & (r < 29.9)
        x, y, yaw = t.pose
        return self.pixels(x + r[ok] * np.cos(yaw + a[ok]), y + r[ok] * np.sin(yaw + a[ok])).reshape(-1, 2)

    def _learner_batch(self, out: "_Batch", rows: list) -> None:
        for key in LEARNER_SERIES:
            picked = [(stored, r) for stored, r in rows
                      if r.get(key) is not None and math.isfinite(float(r[key]))]
            if not picked:
                continue
            steps = [self._newest_step if self._newest_step >= 0 else int(stored) for stored, _ in picked]
            index = [rr.TimeColumn("step", sequence=steps),
                     rr.TimeColumn("wall", timestamp=[float(r["wall"]) for _, r in picked])]
            out.columns(f"learner/{key}", index, rr.Scalars.columns(scalars=[float(r[key]) for _, r in picked]))
        self.stats.learner_rows += len(rows)


class FleetSubscription:
    """Feed a Recorder from Zenoh: the cars' telemetry (every car of `fleet`, or the
    `cars` named) and the learner's statistics.  The callbacks only decode and hand
    over; bad messages are counted by reason (`rejected()`).  A car's policy lag is
    taken against the learner's version as of its last report (about once a second)."""

    def __init__(self, session, fleet, recorder: Recorder, cars: list[str] | None = None):
        self.recorder = recorder
        self.learner_version: int | None = None
        self.keys = [fleet.car(car).telemetry for car in cars] if cars else [fleet.all_telemetry]
        self._telemetry, self._stats = Rejections("telemetry"), Rejections("learner_stats")
        self._subs = [session.declare_subscriber(key, self._on_telemetry) for key in self.keys]
        self._subs.append(session.declare_subscriber(fleet.learner_stats, self._on_learner_stats))

    def _on_telemetry(self, sample) -> None:
        t = self._telemetry.decode(decode_telemetry, sample)
        if t is None:
            return
        self.recorder.log_telemetry(t, self.learner_version)

    def _on_learner_stats(self, sample) -> None:
        report = self._stats.decode(decode_learner_stats, sample)
        if report is None:
            return
        self.learner_version = report.policy_version
        self.recorder.log_learner(report.stored, report.row())

    def rejected(self) -> dict[str, int]:
        return {**self._telemetry.as_dict(), **{f"learner_stats {k}": v for k, v in self._stats.as_dict().items()}}

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []


class _Batch:
    """The rerun calls one drain makes, so that every stream gets the same ones."""

    def __init__(self):
        self.calls: list = []

    def columns(self, path: str, index: list, columns) -> None:
        self.calls.append((path, index, columns, None))

    def static(self, path: str, archetype) -> None:
        self.calls.append((path, None, None, archetype))

    def send(self, rec: rr.RecordingStream) -> None:
        for path, index, columns, archetype in self.calls:
            if archetype is not None:
                rec.log(path, archetype, static=True)
            else:
                rec.send_columns(path, indexes=index, columns=columns)


class _ViewerLink:
    """A viewer on another machine, on its own stream: connecting can block for seconds
    and an unreachable viewer makes rerun buffer without bound, so the link connects
    from its own thread, checks it can deliver every few seconds, and is given up (its
    buffer freed) after `give_up_s` of failing."""

    def __init__(self, stats: RecorderStats, new_stream: Callable[[], rr.RecordingStream],
                 log_track: Callable[[rr.RecordingStream], None], on_error: Callable[[Exception], None], url: str,
                 give_up_s: float, probe_s: float = 2.0):
        """The recorder hands over its stats, how it makes a stream and draws the track on
        it, and where errors go."""
        self.stats, self._new_stream, self._log_track, self._on_error = stats, new_stream, log_track, on_error
        self.url, self.give_up_s, self.probe_s = url, give_up_s, probe_s
        self.stream: rr.RecordingStream | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rerun-viewer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        rec = self._new_stream()
        try:
            rec.set_sinks(rr.GrpcSink(self.url), default_blueprint=blueprint())   # may block ~5 s
            self._log_track(rec)
        except Exception as e:              # noqa: BLE001
            self._on_error(e)
            self._give_up(rec, f"cannot stream to {self.url}: {e}")
            return
        self.stream = rec
        self.stats.viewer = "connecting"
        last_ok = time.monotonic()
        while not self._done.wait(self.probe_s):
            try:
                rec.flush(timeout_sec=self.probe_s)
                last_ok = time.monotonic()
                self.stats.viewer = "connected"
            except Exception:               # noqa: BLE001 - not connected (yet)
                if time.monotonic() - last_ok >= self.give_up_s:
                    self._give_up(rec, f"no rerun viewer at {self.url} for {self.give_up_s:.0f} s; stopped "
                                       "streaming to it (the recording's other sinks go on)")
                    return

    def _give_up(self, rec: rr.RecordingStream, why: str) -> None:
        self.stream = None
        self.stats.viewer = "unreachable"
        log.warning(why)
        rec.disconnect()                    # drops what it buffered (may take ~5 s, on this thread)

    def close(self, timeout: float) -> None:
        """Hand the viewer the rest (at most `timeout`); disconnecting from an unreachable
        viewer waits ~5 s inside rerun, so that happens on a daemon thread."""
        self._done.set()
        rec, self.stream = self.stream, None
        if rec is None:
            return
        closer = threading.Thread(target=rec.disconnect, name="rerun-viewer-close", daemon=True)
        closer.start()
        closer.join(timeout)


def _check_port_free(port: int) -> None:
    """rerun only logs a failed listen; say so before, as bad input."""
    with socket.socket() as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError as e:
            raise InputError("--port", f"port {port} is not free ({e.strerror or e})") from None


def blueprint() -> rrb.Blueprint:
    """The default layout: the live track and the whole run's map on the left, time
    series on the right, on the `step` timeline.  Independent of the cars, so a car that
    joins later never resets a layout the user changed."""
    track = ["/map/occupancy", "/map/centerline"]
    whole_run = [rrb.VisibleTimeRange(timeline, start=rrb.TimeRangeBoundary.infinite(),
                                      end=rrb.TimeRangeBoundary.cursor_relative())
                 for timeline in ("step", "wall")]
    live = rrb.Spatial2DView(name="Track (live): cars, scans, trails", origin="/map",
                             contents=track + ["/map/cars/**"])
    history = rrb.Spatial2DView(name="Whole run: paths, interventions (red), emergencies (purple)", origin="/map",
                                contents=track + ["/map/history/**"], time_ranges=whole_run)
    series = lambda name, origin, contents=None: rrb.TimeSeriesView(  # noqa: E731
        name=name, origin=origin, contents=contents or "$origin/**")
    cars = rrb.Vertical(
        series("Steering: agent vs applied (rad)", "/plots/steering"),
        rrb.Tabs(series("Interventions per 20 steps", "/plots/interventions_per_20"),
                 series("Reward per 20 steps", "/plots/reward_per_20"),
                 series("Policy version (cars, learner)", "/plots",
                        ["/plots/policy_version/**", "/learner/policy_version"]),
                 series("Policy lag (versions)", "/plots/policy_lag"),
                 series("Speed (m/s)", "/plots/speed")),
        rrb.Tabs(series("Learner: losses and Q", "/learner",
                        ["/learner/critic_loss", "/learner/actor_loss", "/learner/q"]),
                 series("Learner: updates/s", "/learner/updates_per_s"),
                 series("Learner: replay buffer", "/learner/buffer_size")),
        row_shares=[2, 2, 2])
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(live, history, row_shares=[3, 2]), cars, column_shares=[3, 2]),
        rrb.TimePanel(timeline="step"),
        collapse_panels=False)
