"""`viable train --sim`: a learner process and simulated-car actor processes over Zenoh.

The processes are spawned (never forked: a forked Zenoh is unsafe) and talk over Zenoh
on this machine exactly as a car and a laptop would over WiFi: the learner listens on
a loopback TCP port, each actor connects.  Each car runs the one actor loop in real
time (10 Hz, or `speedup` times faster) until it has driven `clean_laps` laps in a row
without an intervention, the last of them on one set of weights (vehicle/actor_loop.py),
or `train.steps` steps; those weights are exported and evaluated without the supervisor.  RUN_DIR gets the policy, the checkpoint, the recording, each node's
figures and summary.json.  A RUN_DIR that holds a checkpoint is resumed: the learner
carries on from it, the cars start again from the start line, and this session records
to a file of its own.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import queue
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from shared.atomic import write_json
from shared.flow import default_flow_window
from shared.track import TrackSource

if TYPE_CHECKING:                       # the cars' processes import this module: no torch there
    from learner.config import TrainConfig

SUMMARY = "summary.json"
CHECKPOINT = "checkpoint.pt"
FLEET = "sim"


@dataclass(frozen=True)
class DistributedConfig:
    train: TrainConfig = field(default_factory=lambda: _train_config(steps=6000, eval_laps=20))
    track: TrackSource = field(default_factory=TrackSource)
    kernel: str | None = None           # kernel file (None: built for the map, cached)
    clean_laps: int = 2                 # stop a car after this many intervention-free laps in a row, the last on
                                        # one set of weights, and export those (the average would lean on the first)
    actors: int = 1
    speedup: float = 1.0                # 1: real time, 10 Hz
    record: bool = True                 # RUN_DIR/recording.rrd (then recording-2.rrd, ... for resumed sessions)
    rerun_connect: str | None = None
    checkpoint_every_s: float = 30.0
    spool_batches: int = 10_000         # each car's spool bound (batches)
    flat_out: bool = False              # the learner trains continuously (load test), not at the recipe's ratio
    flow_window: int | None = 0         # > 0: each car pauses while more transitions than this are not yet
                                        # stored at the learner (LoopConfig.flow_window); 0: never; None: sized
                                        # for these cars and recipe when speedup > 1, else 0 (default_flow_window)

    @classmethod
    def from_recipe(cls, recipe: str = "fast", *, steps: int = 6000, seed: int = 0, eval_laps: int = 20,
                    actor: dict | None = None, td3: dict | None = None, **run) -> "DistributedConfig":
        """A run of `recipe` (TrainConfig.from_recipe; `steps` per car) and these fields."""
        return cls(train=_train_config(recipe, steps=steps, seed=seed, eval_laps=eval_laps, actor=actor, td3=td3),
                   **run)


def _train_config(*args, **kwargs) -> TrainConfig:
    from learner.config import TrainConfig

    return TrainConfig.from_recipe(*args, **kwargs)


def recording_path(run_dir: str | Path) -> Path:
    """Where this session records: recording.rrd, or for a resumed run the first of
    recording-2.rrd, recording-3.rrd, ... not yet there (an earlier session's is kept)."""
    run_dir = Path(run_dir)
    path, n = run_dir / "recording.rrd", 1
    while path.exists():
        n += 1
        path = run_dir / f"recording-{n}.rrd"
    return path


def _stop_on_signals() -> threading.Event:
    """This node's stop, set by SIGTERM (how the parent stops a node) or SIGINT (Ctrl-C
    reaches the whole process group, so a node may get both: the second is ignored).  No
    multiprocessing primitive is shared: one held by a node that dies (or is killed, as
    the fault tests do) would hang the others."""
    from shared.zenoh_session import shutdown_on_signals

    return shutdown_on_signals(exit_on_second=False)


# A car of a recorded run drives once it sees the recorder's liveliness token
# (vehicle/actor_node.py), waiting at most this long (s): a peer learns of the recorder's
# subscription only once gossip has linked the two, a few tenths of a second after it
# connects, and would lose its first steps.
RECORDER_WAIT_S = 30.0


def learner_process(cfg: DistributedConfig, run_dir: str, endpoint: str, status) -> None:
    """The learner node (a spawned process).  On a shared machine it yields the CPU to
    the cars (nice 10), and it hands the GIL over often so its network threads are not
    held up behind training."""
    stop = _stop_on_signals()
    os.nice(10)
    sys.setswitchinterval(0.0005)
    from learner.learner_node import LearnerNode, LearnerNodeConfig
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config, session

    with session(make_config("peer", listen=[endpoint])) as s:
        with LearnerNode(s, FleetKeys(FLEET), run_dir,
                         LearnerNodeConfig(td3=cfg.train.td3, checkpoint_every_s=cfg.checkpoint_every_s,
                                           flat_out=cfg.flat_out, export_average=cfg.clean_laps == 0),
                         on_stats=lambda row: status.put(("learner", row))) as node:
            status.put(("learner", {"resumed_from": node.resumed_from, "version": node.version,
                                    "stored": node.trainer.stats.stored}))
            # written before the node and the session close: a close that hangs (and is
            # killed) loses no figure
            write_json(Path(run_dir) / "learner.json", node.run(stop))


def zenoh_recorder_process(track: TrackSource, rrd_path: str | None, connect_url: str | None, run_dir: str,
                           endpoint: str, envelope, status) -> None:
    """The rerun recorder (a spawned process, as `viable view` is: it takes no GIL from
    training): the cars' telemetry and the learner's statistics to `rrd_path` and/or a
    viewer; a racing run's kernel speed envelope (`envelope`, or None) on the track."""
    stop = _stop_on_signals()
    from learner.recorder import FleetSubscription, Recorder
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config, session

    recorder = Recorder(track.load(), rrd_path=rrd_path, connect_url=connect_url, envelope=envelope)
    try:
        with session(make_config("peer", connect=[endpoint])) as s:
            feed = FleetSubscription(s, FleetKeys(FLEET), recorder)
            status.put(("recorder", {"ready": True}))
            stop.wait()
            feed.close()
            rejected = feed.rejected()
    finally:
        recorder.close()
    stats = Path(rrd_path).with_suffix(".json") if rrd_path else Path(run_dir) / "recording.json"
    write_json(stats, {**recorder.stats.as_dict(), "rejected": rejected})


def actor_process(track: TrackSource, kernel: str | None, actor_cfg, speeds, node_cfg, sim_seed: int, run_dir: str,
                  endpoint: str, car: str, only_endpoint: bool, status) -> None:
    """One simulated car's actor node (a spawned process; it imports no torch); `speeds`
    (low, high): a racing car, under the map's racing kernel."""
    stop = _stop_on_signals()
    from shared.keys import CarKeys
    from shared.zenoh_session import make_config, session
    from vehicle.actor import Actor
    from vehicle.actor_node import experience_sender, run_node, untrained_policy
    from vehicle.sim import SimCar, SimConfig
    from vehicle.sim.platform import SimPlatform
    from vehicle.supervisor import supervisor_for

    t = track.load()
    supervisor = supervisor_for(t, kernel, speed=actor_cfg.speed, race=speeds is not None)
    platform = SimPlatform(SimCar(t, SimConfig(speed=actor_cfg.speed)), seed=sim_seed)
    actor = Actor(untrained_policy(speeds), supervisor, None, actor_cfg)

    config = make_config("peer", connect=[endpoint], gossip=not only_endpoint)
    if only_endpoint:
        # `endpoint` (e.g. a relay a test can cut) is the car's one path: no listener (a
        # peer opens one on a random port by default) and no gossip (which would dial the
        # learner's own address too).  The recorder then sees no telemetry.
        config.insert_json5("listen/endpoints", "[]")
    with session(config) as s:
        keys = CarKeys(FLEET, car)
        sender = experience_sender(s, keys, node_cfg)      # kept here: its queues go into the status rows

        def on_step(step, _s, _sensors):
            if step % 10 == 0 or step == 1:
                status.put((car, {"step": step, "laps": actor.stats.laps, "interventions": actor.stats.interventions,
                                  "version": actor.policy_version, "queued": sender.queued,
                                  "in_flight": sender.in_flight, "spool_batches": len(sender.spool.batches)}))

        result = run_node(platform, actor, s, keys, node_cfg, stop, on_step=on_step, reset=platform.reset,
                          sender=sender)
        (Path(run_dir) / "actors").mkdir(exist_ok=True)
        write_json(Path(run_dir) / "actors" / f"{car}.json", result)     # (before the session closes)


class LocalRun:
    """The learner and the simulated cars as spawned processes on this machine, each
    with its own status queue; a node is stopped with SIGTERM."""

    def __init__(self, cfg: DistributedConfig, run_dir: str | Path, on_stage: Callable[[str], None] | None = None):
        from kernels.cache import kernel_for
        from kernels.envelope import speed_envelope
        from vehicle.actor_node import ActorNodeConfig
        from vehicle.actor_loop import LoopConfig

        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.track = cfg.track.load()
        # the kernel, built once and cached before the cars start; a racing one's range is the policy's
        # speed range, and its speed envelope goes into the recording
        self.envelope = None
        if cfg.kernel is None or cfg.train.racing:
            kernel = kernel_for(self.track, cfg.kernel, speed=cfg.train.actor.speed, on_stage=on_stage,
                                race=cfg.train.racing)
            cfg = replace(cfg, train=cfg.train.over_speeds(kernel.params.speed_range))
            if cfg.train.racing and (cfg.record or cfg.rerun_connect):
                self.envelope = speed_envelope(kernel, self.track)
        self.resuming = (self.run_dir / CHECKPOINT).is_file()
        self.previous_sessions = _earlier_sessions(self.run_dir, cfg.train) if self.resuming else []
        if cfg.flow_window is None:
            cfg = replace(cfg, flow_window=default_flow_window("sim", cfg.speedup, cfg.actors,
                                                               1 + cfg.train.actor.counterfactuals))
        self.cfg = cfg
        self.recording = recording_path(self.run_dir) if cfg.record else None
        with socket.socket() as sock:               # a free loopback port for the learner to listen on
            sock.bind(("127.0.0.1", 0))
            self.endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
        self.ctx = mp.get_context("spawn")
        self.cars = [f"car{i}" for i in range(cfg.actors)]
        loop = LoopConfig(period_s=0.1 / cfg.speedup, steps=cfg.train.steps, stop_after_clean_laps=cfg.clean_laps,
                          flow_window=cfg.flow_window)
        self._node = ActorNodeConfig(loop=loop, spool_batches=cfg.spool_batches)
        self.procs: dict[str, tuple] = {}             # name -> (process, status queue)

    def start_learner(self):
        return self._start("learner", learner_process, (self.cfg, str(self.run_dir), self.endpoint))

    def start_recorder(self):
        rrd = str(self.recording) if self.recording is not None else None
        return self._start("recorder", zenoh_recorder_process, (self.cfg.track, rrd, self.cfg.rerun_connect,
                                                                str(self.run_dir), self.endpoint, self.envelope))

    def start_actor(self, i: int, endpoint: str | None = None):
        """Start car i (again, after it was stopped or killed: its spool is still there),
        connecting to the learner's endpoint, or only to `endpoint` (e.g. a relay between).
        Once a recorder has been started, the car waits for it to hear it."""
        car = self.cars[i]
        recorded = endpoint is None and "recorder" in self.procs
        node = replace(self._node, spool_dir=str(self.run_dir / "spool" / car),
                       listener_wait_s=RECORDER_WAIT_S if recorded else 0.0)
        cfg = self.cfg
        return self._start(car, actor_process, (cfg.track, cfg.kernel, cfg.train.actor_for(self.track, i),
                                                cfg.train.td3.action_range.speeds, node,
                                                cfg.train.seed + 1000 * i, str(self.run_dir), endpoint or self.endpoint,
                                                car, endpoint is not None))

    def _start(self, name: str, target, args):
        status = self.ctx.Queue()
        proc = self.ctx.Process(target=target, args=(*args, status), name=f"viable-{name}")
        proc.start()
        self.procs[name] = (proc, status)
        return proc

    def process(self, name: str):
        return self.procs[name][0]

    def poll(self, timeout: float = 0.2) -> list[tuple[str, dict]]:
        """Status rows that arrived (waits up to `timeout` when none did)."""
        deadline = time.monotonic() + timeout
        rows = []
        while True:
            for proc, q in self.procs.values():
                if proc.exitcode is not None and proc.exitcode < 0:
                    continue            # killed: its queue may end in half a message
                with contextlib.suppress(queue.Empty, OSError, ValueError):
                    while True:
                        rows.append(q.get_nowait())
            if rows or time.monotonic() >= deadline:
                return rows
            time.sleep(0.02)

    def cars_running(self) -> bool:
        return any(self.procs[c][0].is_alive() for c in self.cars if c in self.procs)

    def stop(self, name: str, timeout: float = 60.0) -> int | None:
        """Ask a node to finish (SIGTERM: it saves what it has) and wait.  One that hangs
        prints where each of its threads is (`STACKS_SIGNAL`) and is killed (exit code -9)."""
        from shared.zenoh_session import STACKS_SIGNAL, STACKS_WAIT_S

        proc, _ = self.procs[name]
        if proc.is_alive():
            proc.terminate()
        proc.join(timeout)
        if proc.is_alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, STACKS_SIGNAL)
            proc.join(STACKS_WAIT_S)
        if proc.is_alive():
            proc.kill()
            proc.join(5)
        return proc.exitcode

    def close(self) -> None:
        """Stop every node: the cars first, then the learner (so it stores their last
        batches), then the recorder (so it logs the last of both)."""
        for name in [*self.cars, "learner", "recorder"]:
            if name in self.procs:
                self.stop(name, timeout=30)
        for _, q in self.procs.values():
            q.close()


def train_distributed(cfg: DistributedConfig, run_dir: str | Path,
                      on_status: Callable[[str, dict], None] | None = None) -> dict:
    """Run the learner and `cfg.actors` cars until the cars are done (or SIGINT/SIGTERM);
    returns summary.json's object (`interrupted` when stopped early).  `on_status(who,
    row)` hears the nodes' status rows, ("run", {"stage": ...}) while it builds the
    kernel and starts them, and ("eval", LapRecord) for each lap of the evaluation."""
    on_status = on_status or (lambda who, row: None)

    def stage(what: str) -> None:
        on_status("run", {"stage": what})

    run = LocalRun(cfg, run_dir, on_stage=stage)
    start = time.monotonic()
    timeline: dict = {}
    interrupted = False
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)   # SIGTERM unwinds like Ctrl-C
    def forward(rows) -> None:
        for who, row in rows:
            if who in run.cars:
                timeline.setdefault("drive", time.monotonic() - start)
            if who != "recorder":
                on_status(who, row)
        if not run.process("learner").is_alive():
            raise RuntimeError(f"the learner exited early (code {run.process('learner').exitcode})")

    try:
        stage("starting the learner")
        run.start_learner()
        if cfg.record or cfg.rerun_connect:
            run.start_recorder()
        # the cars start once the learner is up (it reports first): on a busy machine its
        # start-up can outlast a short run, whose experience would then wait in the spools
        rows: list = []
        while not any(who == "learner" for who, _ in rows):
            rows = run.poll()
            forward(rows)
        timeline["learner_up"] = time.monotonic() - start
        for i in range(cfg.actors):
            run.start_actor(i)
        while run.cars_running():
            forward(run.poll())
        timeline["cars_done"] = time.monotonic() - start
    except KeyboardInterrupt:
        interrupted = True
    finally:
        run.close()
        signal.signal(signal.SIGTERM, previous)
    timeline["done"] = time.monotonic() - start
    failed = [p.name for p, _ in run.procs.values() if p.exitcode not in (0, None)]
    if failed and not interrupted:
        raise RuntimeError(f"{', '.join(failed)} failed; see the log above")
    summary = _summarise(run, {k: round(v, 2) for k, v in timeline.items()}, interrupted)
    summary["previous_sessions"] = run.previous_sessions
    write_json(run.run_dir / SUMMARY, summary)
    if cfg.train.eval_laps and not interrupted and "learner_updates" in summary:
        from learner.evaluate import evaluate_run

        summary["eval"] = evaluate_run(run.track, run.run_dir, cfg.train, on_lap=lambda rec: on_status("eval", rec))
        write_json(run.run_dir / SUMMARY, summary)
    return summary


def _earlier_sessions(run_dir: Path, train: TrainConfig) -> list[dict]:
    """The sessions before this one (summary.json's, kept in the next), and clear the last
    one's per-node files so this session's figures are its own.  A resumed run trains as
    it began: an InputError names what differs from the last session's settings."""
    try:
        last = json.loads((run_dir / SUMMARY).read_text())
    except (OSError, ValueError):
        last = None
    last = last if isinstance(last, dict) else None
    config = (last or {}).get("config")
    if isinstance(config, dict) and isinstance(config.get("train"), dict):   # (not in a summary before sessions)
        train.resumes(config["train"], run_dir)
    for stale in [run_dir / "learner.json", *(run_dir / "actors").glob("*.json")]:
        stale.unlink(missing_ok=True)
    return [*last.pop("previous_sessions", []), last] if last is not None else []


def _summarise(run: LocalRun, timeline: dict, interrupted: bool = False) -> dict:
    from vehicle.actor_loop import percentiles

    cfg, run_dir, cars = run.cfg, run.run_dir, run.cars
    actors = {car: json.loads((run_dir / "actors" / f"{car}.json").read_text()) for car in cars
              if (run_dir / "actors" / f"{car}.json").is_file()}
    learner_file = run_dir / "learner.json"
    head = {"map": str(cfg.track), "run_dir": str(run_dir), "resumed": run.resuming,
            "recording": str(run.recording) if run.recording is not None else None}
    if not actors or not learner_file.is_file():
        return {**head, "wall_s": timeline["done"], "timeline_s": timeline, "interrupted": interrupted,
                "cars_reported": sorted(actors), "learner_reported": learner_file.is_file()}
    learner = json.loads(learner_file.read_text())
    periods = [a["control_period_ms"] for a in actors.values()]
    latency = np.concatenate([a["weight_latency_ms_all"] for a in actors.values()] or [np.zeros(0)])

    def total(key: str) -> int:
        return sum(a[key] for a in actors.values())

    return {
        **head, "actors": len(cars), "speedup": cfg.speedup, "steps": total("steps"), "wall_s": timeline["done"],
        "timeline_s": timeline,     # since the processes were started: first step, cars done, all done
        "laps": total("laps"), "interventions": total("interventions"), "emergencies": total("emergencies"),
        "collisions": total("crashes"),
        "control_period_ms": {"p50": float(np.median([p["p50"] for p in periods])),
                              "p99": max(p["p99"] for p in periods), "max": max(p["max"] for p in periods),
                              "overruns": sum(p["overruns"] for p in periods)},
        "weight_latency_ms": percentiles(latency),
        "policy_lag": learner["policy_lag"], "transitions_produced": total("transitions_produced"),
        "transitions_stored": learner["transitions_stored"],
        # what never reached the learner, counted at the cars (their spools' bound, their
        # full queues) and, as the gaps it could not fill, at the learner
        "transitions_lost": {"spool_full": sum(a["experience"]["spool_lost_transitions"] for a in actors.values()),
                             "unspooled": sum(a["experience"]["spool_unspooled"] for a in actors.values()),
                             "learner_skipped": learner.get("transitions_skipped", 0)},
        "learner_updates": learner["learner_updates"], "policy_version": learner["policy_version"],
        "learner_resumed_from": learner.get("resumed_from"),
        "cars": {car: {k: a[k] for k in ("steps", "laps", "clean_laps", "interventions", "control_period_ms")}
                 for car, a in actors.items()},
        "config": asdict(cfg), "interrupted": interrupted,
    }

