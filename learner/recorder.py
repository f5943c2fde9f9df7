"""Rerun recording of a run: the track, every car's telemetry, the learner's statistics.

Laptop side only (rerun stays off the car).  Callers hand over what they have from any
thread (a deque append, nothing more); a worker thread turns it into a few column-wise
rerun calls for every sink, so logging costs the training thread little, and a slow or
unreachable viewer (on a stream and a thread of its own) never stalls it.  The
entities, timelines and default layout are described in docs/recording.md.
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

# rerun warns of the file's missing footer (see `Recorder`) each time one opens: said once in
# the docs instead.  Set before rerun loads, which reads it then; a filter the user set wins.
os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb
from PIL import Image

from shared.errors import InputError
from shared.messages import Rejections, Telemetry, decode_learner_stats, decode_telemetry
from shared.presence import announce
from shared.track import Track

log = logging.getLogger("viable.recorder")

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
    trail: collections.deque
    last_step: int | None = None
    last_position: np.ndarray | None = None
    block: int | None = None        # the 20-step block being summed
    block_reward: float = 0.0
    block_interventions: int = 0
    index: int = 0                  # order of arrival: its colour; car 0 gets the contrasting "applied" one
    trail_logged: float = 0.0
    trail_dirty: bool = False


class Recorder:
    """Log a run to rerun.  Sinks, any combination: an .rrd file (`rrd_path`), a viewer
    to connect to (`connect_url`, e.g. rerun+http://laptop:9876/proxy), a gRPC server
    that late viewers connect to (`serve`; `self.url` says where).  `envelope`: a racing
    kernel's speed envelope (m/s per centerline point, `kernels.envelope.speed_envelope`),
    drawn on the centerline in the speed colours of the cars' paths."""

    trail, scan_every, scan_stride = 200, 2, 2      # positions kept; a scan every 2nd step, every 2nd beam sent

    def __init__(self, track: Track, *, rrd_path: str | None = None, connect_url: str | None = None,
                 serve: bool = False, serve_port: int | None = None, tick_s: float = 0.1, batch_s: float = 1.0,
                 learner_batch_s: float = 5.0, trail_every_s: float = 0.5, envelope: np.ndarray | None = None):
        self.track, self.envelope = track, envelope
        self.tick_s, self.trail_every_s = tick_s, trail_every_s
        self.batch_s, self.learner_batch_s = batch_s, learner_batch_s
        self._held: dict[str, tuple[float, list]] = {}      # car (or "" for the learner) -> (since, items not sent)
        self.stats = RecorderStats()
        self.url: str | None = None
        self.recording_id = str(uuid.uuid4())
        self._queue: collections.deque = collections.deque(maxlen=20_000)     # full: the oldest go (stats.dropped)
        self._closing = threading.Event()
        self._cars: dict[str, _Car] = {}
        self._newest_step = -1
        self._streams: list[rr.RecordingStream] = []
        self._viewer: _ViewerLink | None = None

        sinks = []
        if rrd_path is not None and not os.path.isdir(os.path.dirname(os.path.abspath(rrd_path))):
            raise InputError(str(rrd_path), "cannot record there: its folder does not exist")
        if rrd_path is not None:
            # No footer: the sink keeps the footer's index of every chunk in memory until the file
            # closes (45-50 MB per car-hour).  Without it the file is read by a scan.
            sinks.append(rr.FileSink(str(rrd_path), write_footer=False))
        if serve:
            port = DEFAULT_PORT if serve_port is None else serve_port
            with socket.socket() as s:      # rerun only logs a failed listen: say so before, as bad input
                try:
                    s.bind(("0.0.0.0", port))
                except OSError as e:
                    raise InputError("--port", f"port {port} is not free ({e.strerror or e})") from None
            server = getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink     # (its name before 0.47)
            sinks.append(server(port=port, server_memory_limit="256MiB"))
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
                                       give_up_s=30.0)
        self._thread = threading.Thread(target=self._run, name="rerun-recorder", daemon=True)
        self._thread.start()

    def log_telemetry(self, t: Telemetry, learner_version: int | None = None) -> None:
        """One control step of one car; `learner_version` (the learner's newest policy) gives the policy lag."""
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
            self._counted(rec.flush, timeout_sec=timeout)
            rec.disconnect()                # closes the file
        if self._viewer is not None:
            self._viewer.close(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _new_stream(self) -> rr.RecordingStream:
        return rr.RecordingStream("viable", recording_id=self.recording_id)

    def _put(self, item) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.stats.dropped += 1
        self._queue.append(item)

    def _run(self) -> None:
        while not self._closing.wait(self.tick_s):
            self._drain()
        self._drain(final=True)

    def _drain(self, final: bool = False) -> None:
        """Log what has waited long enough: a car's frames after `batch_s`, the learner's rows after
        `learner_batch_s`, in one column-wise call per entity.  Each call makes a chunk, and a chunk
        costs about 1 kB in the file and in memory whatever its rows: fewer, larger ones keep both small."""
        now = time.monotonic()
        while self._queue:
            kind, a, b = self._queue.popleft()
            key = a.car if kind == "car" else ""
            self._held.setdefault(key, (now, []))[1].append((a, b))
        ready = {}
        for key, (since, _) in list(self._held.items()):
            if final or now - since >= (self.learner_batch_s if key == "" else self.batch_s):
                ready[key] = self._held.pop(key)[1]
        learner = ready.pop("", [])
        out: list = []                      # (path, index, columns), or (path, None, archetype) for a static
        for car, frames in ready.items():
            self._counted(self._car_batch, out, car, frames)
        for car, state in self._cars.items():
            if state.trail_dirty and len(state.trail) > 1 and (final or now - state.trail_logged >= self.trail_every_s):
                out.append((f"map/cars/{car}/trail", None, rr.LineStrips2D([np.array(state.trail)])))
                state.trail_logged, state.trail_dirty = now, False
        self._counted(self._learner_batch, out, learner)
        viewer = self._viewer.stream if self._viewer is not None else None
        for rec in self._streams + ([viewer] if viewer is not None else []):   # every stream gets the same calls
            self._counted(_send, rec, out)

    def _counted(self, fn: Callable, *args, **kwargs) -> None:
        """Call `fn`; a malformed frame or a failing sink is counted, never fatal (nor stops the others)."""
        try:
            fn(*args, **kwargs)
        except Exception as e:              # noqa: BLE001
            self._error(e)

    def _error(self, e: Exception) -> None:
        self.stats.errors += 1
        self.stats.last_error = f"{type(e).__name__}: {e}"

    def pixels(self, x, y) -> np.ndarray:
        """World metres -> map pixels (x right, y down from the top edge of the image)."""
        mx, my = self.track.world_to_map(np.asarray(x, float), np.asarray(y, float))
        return np.stack([np.asarray(mx) / self.track.resolution,
                         self.track.free.shape[0] - np.asarray(my) / self.track.resolution], axis=-1).astype(np.float32)

    def _log_track(self, rec: rr.RecordingStream) -> None:
        png = io.BytesIO()
        Image.fromarray(np.flipud(np.where(self.track.free, 255, 40).astype(np.uint8))).save(png, format="PNG")
        rec.log("map/occupancy", rr.EncodedImage(contents=png.getvalue(), media_type="image/png", draw_order=-10),
                static=True)
        loop = np.vstack([self.track.centerline, self.track.centerline[:1]])
        at = self.pixels(loop[:, 0], loop[:, 1])
        rec.log("map/centerline", rr.LineStrips2D([at], colors=[[150, 150, 150]], radii=0.5, draw_order=-5),
                static=True)
        if self.envelope is not None:       # each centerline segment in the colour of the speed held safe there
            rec.log("map/speed_envelope", rr.LineStrips2D(np.stack([at[:-1], at[1:]], axis=1), radii=1.2,
                                                          colors=speed_colours(self.envelope), draw_order=-4),
                    static=True)
        for car, state in list(self._cars.items()):
            for path, archetype in self._car_styles(car, state):
                rec.log(path, archetype, static=True)

    def _car_styles(self, car: str, state: _Car):
        """What stays the same for a car's entities (logged once, static)."""
        c = CAR_COLOURS[state.index % len(CAR_COLOURS)]
        light = [int(v + (255 - v) * 0.5) for v in c]
        yield f"map/cars/{car}/pose", rr.Arrows2D.from_fields(colors=[c], labels=[car], radii=1.5)
        yield f"map/cars/{car}/scan", rr.Points2D.from_fields(colors=[SCAN_COLOUR], radii=0.8)
        yield f"map/cars/{car}/trail", rr.LineStrips2D.from_fields(colors=[c], radii=0.6)
        yield f"map/history/{car}/path", rr.LineStrips2D.from_fields(colors=[light], radii=0.4)
        yield f"map/history/{car}/interventions", rr.Points2D.from_fields(colors=[INTERVENTION_COLOUR], radii=3.0)
        yield f"map/history/{car}/emergencies", rr.Points2D.from_fields(colors=[EMERGENCY_COLOUR], radii=4.0)
        for plot in ("steering", "speed"):
            yield f"plots/{plot}/{car}/agent", rr.SeriesLines(colors=[c], names=[f"{car} agent"])
            yield f"plots/{plot}/{car}/applied", rr.SeriesLines(
                colors=[APPLIED_COLOUR if state.index == 0 else light], names=[f"{car} applied"])
        for series in ("reward_per_20", "interventions_per_20", "policy_version", "policy_lag", "speed"):
            yield f"plots/{series}/{car}", rr.SeriesLines(colors=[c], names=[car])

    def _car(self, out: list, car: str) -> _Car:
        """A car's state; a new car's styles go out with its first batch."""
        state = self._cars.get(car)
        if state is None:
            state = self._cars[car] = _Car(collections.deque(maxlen=self.trail), index=len(self._cars))
            self.stats.by_car[car] = {"frames": 0, "missed": 0, "interventions": 0}
            out.extend((path, None, style) for path, style in self._car_styles(car, state))
        return state

    def _car_batch(self, out: list, car: str, frames: list) -> None:
        frames = [f for f in frames if self._loggable(f[0])]
        if not frames:
            return
        msgs = [t for t, _ in frames]
        steps = np.array([t.step for t in msgs], dtype=np.int64)
        walls = np.array([t.time for t in msgs], dtype=np.float64)
        pose = np.array([t.pose for t in msgs], dtype=np.float64).reshape(-1, 3)
        state = self._car(out, car)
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
        out.append((f"map/cars/{car}/pose", index(), rr.Arrows2D.columns(origins=p, vectors=heading)))
        state.trail.extend(p)
        state.trail_dirty = True
        segment = p if state.last_position is None else np.vstack([state.last_position[None], p])
        state.last_position = p[-1]
        racing = msgs[-1].speed_agent is not None
        if len(segment) > 1 and racing:             # one piece per step, coloured by its speed
            pieces = [segment[i:i + 2] for i in range(len(segment) - 1)]
            speeds = np.array([t.speed for t in msgs])[-len(pieces):]
            out.append((f"map/history/{car}/path", index(slice(-1, None)),
                        rr.LineStrips2D.columns(strips=pieces, colors=speed_colours(speeds)).partition([len(pieces)])))
        elif len(segment) > 1:
            out.append((f"map/history/{car}/path", index(slice(-1, None)), rr.LineStrips2D.columns(strips=[segment])))

        scans = [i for i, t in enumerate(msgs) if t.step % self.scan_every == 0 and len(t.scan)]
        if scans:
            hits = [self.scan_hits(msgs[i]) for i in scans]
            out.append((f"map/cars/{car}/scan", index(np.array(scans)),
                        rr.Points2D.columns(positions=np.concatenate(hits).reshape(-1, 2))
                        .partition([len(h) for h in hits])))

        for flag, name in (("intervened", "interventions"), ("emergency", "emergencies")):
            rows = np.array([i for i, t in enumerate(msgs) if getattr(t, flag)], dtype=np.int64)
            if len(rows):
                out.append((f"map/history/{car}/{name}", index(rows), rr.Points2D.columns(positions=p[rows])))
                setattr(self.stats, name, getattr(self.stats, name) + len(rows))
                if name == "interventions":
                    by_car[name] += len(rows)

        series = {f"steering/{car}/agent": [t.steer_agent for t in msgs],
                  f"steering/{car}/applied": [t.steer_applied for t in msgs],
                  f"speed/{car}": [t.speed for t in msgs]}
        if racing:
            for which in ("agent", "applied"):
                series[f"speed/{car}/{which}"] = [getattr(t, f"speed_{which}") or 0.0 for t in msgs]
        series[f"policy_version/{car}"] = [float(t.policy_version) for t in msgs]
        for name, values in series.items():
            out.append((f"plots/{name}", index(), rr.Scalars.columns(scalars=values)))
        # behind the learner's newest, or 0 when a car runs newer weights than it has reported
        lag = [(i, max(0, v - t.policy_version)) for i, (t, v) in enumerate(frames) if v is not None]
        if lag:
            out.append((f"plots/policy_lag/{car}", index(np.array([i for i, _ in lag])),
                        rr.Scalars.columns(scalars=[float(v) for _, v in lag])))
        self._blocks(out, car, state, msgs)
        self.stats.frames += len(msgs)
        by_car["frames"] += len(msgs)

    def _loggable(self, t: Telemetry) -> bool:
        """What decode_telemetry guarantees, for frames handed over in-process."""
        try:
            if (len(t.pose) == 3 and all(math.isfinite(float(v)) for v in t.pose) and int(t.step) >= 0
                    and math.isfinite(float(t.time))):
                return True
            raise ValueError(f"{t.car} step {t.step}: pose or time not finite")
        except (TypeError, ValueError) as e:
            self._error(e)
            return False

    def _blocks(self, out: list, car: str, state: _Car, msgs: list[Telemetry]) -> None:
        """Reward and interventions summed over blocks of 20 steps (0-19, 20-39, ...),
        logged at a block's last step once the next block starts."""
        done = []                           # (last step, wall, reward, interventions) per block
        for t in msgs:
            block = t.step // 20
            if state.block is not None and block != state.block:
                done.append((state.block * 20 + 19, t.time, state.block_reward, float(state.block_interventions)))
                state.block_reward, state.block_interventions = 0.0, 0
            state.block = block
            state.block_reward += t.reward
            state.block_interventions += int(t.intervened)
        if done:
            ends, walls, rewards, counts = zip(*done)
            index = [rr.TimeColumn("step", sequence=ends), rr.TimeColumn("wall", timestamp=walls)]
            out.append((f"plots/reward_per_20/{car}", index, rr.Scalars.columns(scalars=rewards)))
            out.append((f"plots/interventions_per_20/{car}", index, rr.Scalars.columns(scalars=counts)))

    def scan_hits(self, t: Telemetry) -> np.ndarray:
        r = np.asarray(t.scan, dtype=np.float64)[:: self.scan_stride]
        a = t.scan_angle_min + t.scan_angle_increment * self.scan_stride * np.arange(len(r))
        ok = np.isfinite(r) & (r > 0.0) & (r < 29.9)
        x, y, yaw = t.pose
        return self.pixels(x + r[ok] * np.cos(yaw + a[ok]), y + r[ok] * np.sin(yaw + a[ok])).reshape(-1, 2)

    def _learner_batch(self, out: list, rows: list) -> None:
        for key in LEARNER_SERIES:
            picked = [(stored, r) for stored, r in rows if r.get(key) is not None and math.isfinite(float(r[key]))]
            if picked:
                steps = [self._newest_step if self._newest_step >= 0 else int(stored) for stored, _ in picked]
                index = [rr.TimeColumn("step", sequence=steps),
                         rr.TimeColumn("wall", timestamp=[float(r["wall"]) for _, r in picked])]
                out.append((f"learner/{key}", index, rr.Scalars.columns(scalars=[float(r[key]) for _, r in picked])))
        self.stats.learner_rows += len(rows)


class FleetSubscription:
    """Feed a Recorder from Zenoh: the cars' telemetry (every car of `fleet`, or the
    `cars` named) and the learner's statistics.  The callbacks only decode and hand
    over; bad messages are counted by reason (`rejected()`).  A car's policy lag is
    taken against the learner's version as of its last report (about once a second).
    Once subscribed it declares a recorder's liveliness token for the cars it records, so
    that a car can wait for it before driving (`vehicle/actor_node.py`)."""

    def __init__(self, session, fleet, recorder: Recorder, cars: list[str] | None = None):
        self.recorder = recorder
        self.learner_version: int | None = None
        self.keys = [fleet.car(car).telemetry for car in cars] if cars else [fleet.all_telemetry]
        self._telemetry, self._stats = Rejections("telemetry"), Rejections("learner_stats")
        self._subs = [session.declare_subscriber(key, self._on_telemetry) for key in self.keys]
        self._subs.append(session.declare_subscriber(fleet.learner_stats, self._on_learner_stats))
        # declared after the subscribers, so a car that sees the token has their declarations too
        self._tokens = [announce(session, fleet.car(car).alive_recorder) for car in cars] if cars \
            else [announce(session, fleet.all_alive_recorder)]

    def _on_telemetry(self, sample) -> None:
        t = self._telemetry.decode(decode_telemetry, sample)
        if t is not None:
            self.recorder.log_telemetry(t, self.learner_version)

    def _on_learner_stats(self, sample) -> None:
        report = self._stats.decode(decode_learner_stats, sample)
        if report is not None:
            self.learner_version = report.policy_version
            self.recorder.log_learner(report.stored, report.row())

    def rejected(self) -> dict[str, int]:
        return {**self._telemetry.as_dict(), **{f"learner_stats {k}": v for k, v in self._stats.as_dict().items()}}

    def close(self) -> None:
        for entity in (*self._tokens, *self._subs):
            entity.undeclare()
        self._subs, self._tokens = [], []


def _send(rec: rr.RecordingStream, calls: list) -> None:
    """The rerun calls one drain makes (see `Recorder._drain`), to one stream."""
    for path, index, data in calls:
        if index is None:
            rec.log(path, data, static=True)
        else:
            rec.send_columns(path, indexes=index, columns=data)


class _ViewerLink:
    """A viewer on another machine, on its own stream: connecting can block for seconds
    and an unreachable viewer makes rerun buffer without bound, so the link connects
    from its own thread, checks it can deliver every few seconds, and is given up (its
    buffer freed) after `give_up_s` of failing."""

    def __init__(self, stats: RecorderStats, new_stream: Callable[[], rr.RecordingStream],
                 log_track: Callable[[rr.RecordingStream], None], on_error: Callable[[Exception], None], url: str,
                 give_up_s: float, probe_s: float = 2.0):
        """The recorder's stats, how it makes a stream and draws the track on one, and where errors go."""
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
        self.stream = rec                   # stats.viewer stays "connecting" until a flush gets through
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
        if rec is not None:
            closer = threading.Thread(target=rec.disconnect, name="rerun-viewer-close", daemon=True)
            closer.start()
            closer.join(timeout)


def blueprint() -> rrb.Blueprint:
    """The default layout (docs/recording.md).  Independent of the cars, so a car that
    joins later never resets a layout the user changed."""
    track = ["/map/occupancy", "/map/centerline"]
    whole_run = [rrb.VisibleTimeRange(timeline, start=rrb.TimeRangeBoundary.infinite(),
                                      end=rrb.TimeRangeBoundary.cursor_relative())
                 for timeline in ("step", "wall")]
    live = rrb.Spatial2DView(name="Track (live): cars, scans, trails", origin="/map", contents=track + ["/map/cars/**"])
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
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(live, history, row_shares=[3, 2]), cars, column_shares=[3, 2]),
                         rrb.TimePanel(timeline="step"), collapse_panels=False)
