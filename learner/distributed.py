"""`viable train --sim`: a learner process and simulated-car actor processes over Zenoh.

The processes are spawned (never forked: a forked Zenoh is unsafe) and talk over Zenoh
on this machine exactly as a car and a laptop would over WiFi: the learner listens on
a loopback TCP port, each actor connects.  Each car drives in real time (10 Hz, or
`speedup` times faster) until it has driven `clean_laps` laps in a row without an
intervention, or `steps` steps; then the learner writes its final checkpoint and
policy, and the policy is evaluated without the supervisor.  Cars faster than real time
may be flow-controlled (`flow_window`): each then runs only as fast as the learner
stores its experience.  RUN_DIR gets the policy,
the checkpoint, the recording, each node's figures and summary.json.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
import signal
import socket
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from shared.atomic import write_json
from shared.flow import default_flow_window

SUMMARY = "summary.json"
RECORDING = "recording.rrd"
FLEET = "sim"


@dataclass(frozen=True)
class DistributedConfig:
    map: str | None = None              # map_server YAML (None: the built-in track)
    kernel: str | None = None           # kernel file (None: built for the map, cached)
    steps: int = 6000                   # per car
    clean_laps: int = 2                 # stop a car after this many intervention-free laps in a row
    actors: int = 1
    speedup: float = 1.0                # 1: real time, 10 Hz
    seed: int = 0
    recipe: str = "fast"
    eval_laps: int = 20
    record: bool = True                 # RUN_DIR/recording.rrd
    rerun_connect: str | None = None
    checkpoint_every_s: float = 30.0
    spool_batches: int = 10_000         # each car's spool bound (batches)
    flat_out: bool = False              # the learner trains continuously (load test), not at the recipe's ratio
    flow_window: int | None = 0         # > 0: each car pauses while more transitions than this are not yet
                                        # stored at the learner (ActorNodeConfig.flow_window); 0: never;
                                        # None: shared.flow.default_flow_window (sized for these cars
                                        # and this recipe when speedup > 1, else 0)
    td3: dict = field(default_factory=dict)     # TD3Config changes over the recipe


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop_on_signals() -> threading.Event:
    """This node's stop, set by SIGTERM (how the parent stops a node) or SIGINT (Ctrl-C
    reaches the whole process group).  No multiprocessing primitive is shared: one held
    by a node that dies (or is killed, as the fault tests do) would hang the others."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _train_config(cfg: DistributedConfig):
    from learner.inline import recipe_config

    return recipe_config(cfg.recipe, steps=cfg.steps, seed=cfg.seed, td3=dict(cfg.td3))


# ---------------------------------------------------------------------- processes
def learner_process(cfg: DistributedConfig, run_dir: str, endpoint: str, status) -> None:
    """The learner node (a spawned process).  On a shared machine it yields the CPU to
    the cars (nice 10), and it hands the GIL over often so its network threads are not
    held up behind training."""
    stop = _stop_on_signals()
    import os
    import sys

    os.nice(10)
    sys.setswitchinterval(0.0005)
    from learner.learner_node import LearnerNode, LearnerNodeConfig
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config, session
    from viable.commands.common import load_map

    train = _train_config(cfg)
    with session(make_config("peer", listen=[endpoint])) as s:
        node = LearnerNode(s, FleetKeys(FLEET), run_dir,
                           LearnerNodeConfig(td3=train.td3.replace(seed=cfg.seed),
                                             checkpoint_every_s=cfg.checkpoint_every_s, flat_out=cfg.flat_out),
                           on_stats=lambda row: status.put(("learner", row)))
        summary = node.run(stop)
    write_json(Path(run_dir) / "learner.json", summary)


def zenoh_recorder_process(cfg: DistributedConfig, run_dir: str, endpoint: str, status) -> None:
    """The rerun recorder (a spawned process, as `viable view` is): the cars' telemetry
    and the learner's statistics from Zenoh to RUN_DIR/recording.rrd and/or a viewer.
    In its own process it takes no GIL from the training thread."""
    stop = _stop_on_signals()
    from learner.recorder import FleetSubscription, Recorder
    from shared.keys import FleetKeys
    from shared.zenoh_session import make_config, session
    from viable.commands.common import load_map

    recorder = Recorder(load_map(cfg.map), rrd_path=str(Path(run_dir) / RECORDING) if cfg.record else None,
                        connect_url=cfg.rerun_connect)
    try:
        with session(make_config("peer", connect=[endpoint])) as s:
            feed = FleetSubscription(s, FleetKeys(FLEET), recorder)
            status.put(("recorder", {"ready": True}))
            stop.wait()
            feed.close()
            rejected = feed.rejected()
    finally:
        recorder.close()
    write_json(Path(run_dir) / "recording.json", {**recorder.stats.as_dict(), "rejected": rejected})


def actor_process(cfg: DistributedConfig, actor_cfg, run_dir: str, endpoint: str, car: str, index: int,
                  only_endpoint: bool, status) -> None:
    """One simulated car's actor node (a spawned process; it imports no torch)."""
    stop = _stop_on_signals()
    from learner.supervision import load_supervisor
    from shared.keys import CarKeys
    from shared.zenoh_session import make_config, session
    from vehicle.actor import Actor
    from vehicle.actor_node import ActorNodeConfig, experience_sender, run_actor, untrained_policy
    from vehicle.sim import SimCar, SimConfig
    from vehicle.sim.platform import SimPlatform
    from viable.commands.common import load_map

    track = load_map(cfg.map)
    supervisor = load_supervisor(track, cfg.kernel, speed=actor_cfg.speed)
    platform = SimPlatform(SimCar(track, SimConfig(speed=actor_cfg.speed)), seed=cfg.seed + 1000 * index)
    actor = Actor(untrained_policy(), supervisor, None, actor_cfg)
    node = ActorNodeConfig(period_s=0.1 / cfg.speedup, steps=cfg.steps, stop_after_clean_laps=cfg.clean_laps,
                           spool_dir=str(Path(run_dir) / "spool" / car), spool_batches=cfg.spool_batches,
                           flow_window=cfg.flow_window)

    config = make_config("peer", connect=[endpoint], gossip=not only_endpoint)
    if only_endpoint:
        # `endpoint` (e.g. a relay a test can cut) is the car's one path: no listener (a
        # peer opens one on a random port by default) and no gossip (which would dial the
        # learner's own address too).  The recorder then sees no telemetry.
        config.insert_json5("listen/endpoints", "[]")
    with session(config) as s:
        keys = CarKeys(FLEET, car)
        sender = experience_sender(s, keys, node)      # kept here: its queues go into the status rows

        def on_step(step, _s, _info):
            if step % 10 == 0 or step == 1:
                status.put((car, {"step": step, "laps": actor.stats.laps, "interventions": actor.stats.interventions,
                                  "version": actor.policy_version, "queued": sender.queued,
                                  "in_flight": sender.in_flight, "spool_batches": len(sender.spool.batches)}))

        result = run_actor(platform, actor, s, keys, node, stop, on_step=on_step, reset=platform.reset,
                           sender=sender)
    (Path(run_dir) / "actors").mkdir(exist_ok=True)
    write_json(Path(run_dir) / "actors" / f"{car}.json", result)


# ------------------------------------------------------------------------ parent
class LocalRun:
    """The learner and the simulated cars as spawned processes on this machine, each
    with its own status queue; a node is stopped with SIGTERM."""

    def __init__(self, cfg: DistributedConfig, run_dir: str | Path):
        from learner.inline import actor_config
        from learner.supervision import kernel_for
        from viable.commands.common import load_map

        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.track = load_map(cfg.map)
        train = _train_config(cfg)
        if cfg.kernel is None:
            kernel_for(self.track, speed=train.speed)      # build once, cached, before the cars start
        self._actor_config = actor_config(train, self.track)
        if cfg.flow_window is None:
            cfg = replace(cfg, flow_window=default_flow_window("sim", cfg.speedup, cfg.actors,
                                                               1 + self._actor_config.counterfactuals))
        self.cfg = cfg
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.ctx = mp.get_context("spawn")
        self.cars = [f"car{i}" for i in range(cfg.actors)]
        self.procs: dict[str, tuple] = {}             # name -> (process, status queue)

    def start_learner(self):
        return self._start("learner", learner_process, (self.cfg, str(self.run_dir), self.endpoint))

    def start_recorder(self):
        return self._start("recorder", zenoh_recorder_process, (self.cfg, str(self.run_dir), self.endpoint))

    def start_actor(self, i: int, endpoint: str | None = None):
        """Start car i (again, after it was stopped or killed: its spool is still there),
        connecting to the learner's endpoint, or only to `endpoint` (e.g. a relay between)."""
        car = self.cars[i]
        cfg = replace(self._actor_config, seed=self._actor_config.seed + 1000 * i)
        return self._start(car, actor_process, (self.cfg, cfg, str(self.run_dir), endpoint or self.endpoint, car, i,
                                               endpoint is not None))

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
                try:
                    while True:
                        rows.append(q.get_nowait())
                except (queue.Empty, OSError, ValueError):
                    pass
            if rows or time.monotonic() >= deadline:
                return rows
            time.sleep(0.02)

    def cars_running(self) -> bool:
        return any(self.procs[c][0].is_alive() for c in self.cars if c in self.procs)

    def stop(self, name: str, timeout: float = 60.0) -> int | None:
        """Ask a node to finish (SIGTERM: it saves what it has) and wait; kill it if it hangs."""
        proc, _ = self.procs[name]
        if proc.is_alive():
            proc.terminate()
        proc.join(timeout)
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
    returns summary.json's object (`interrupted` when stopped early)."""
    run = LocalRun(cfg, run_dir)
    start = time.monotonic()
    timeline: dict = {}
    interrupted = False
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)   # SIGTERM unwinds like Ctrl-C
    try:
        run.start_learner()
        if cfg.record or cfg.rerun_connect:
            run.start_recorder()
        for i in range(cfg.actors):
            run.start_actor(i)
        while run.cars_running():
            for who, row in run.poll():
                if who in run.cars:
                    timeline.setdefault("drive", time.monotonic() - start)
                if on_status is not None and who != "recorder":
                    on_status(who, row)
            if not run.process("learner").is_alive():
                raise RuntimeError(f"the learner exited early (code {run.process('learner').exitcode})")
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
    return _summarise(run.cfg, run.run_dir, run.track, run.cars, {k: round(v, 2) for k, v in timeline.items()},
                      interrupted)


def _summarise(cfg: DistributedConfig, run_dir: Path, track, cars: list[str], timeline: dict,
               interrupted: bool = False) -> dict:
    actors = {car: json.loads((run_dir / "actors" / f"{car}.json").read_text()) for car in cars
              if (run_dir / "actors" / f"{car}.json").is_file()}
    learner_file = run_dir / "learner.json"
    if not actors or not learner_file.is_file():
        return {"map": "builtin" if cfg.map is None else cfg.map, "wall_s": timeline["done"],
                "timeline_s": timeline, "interrupted": interrupted, "cars_reported": sorted(actors),
                "learner_reported": learner_file.is_file()}
    learner = json.loads(learner_file.read_text())
    periods = [a["control_period_ms"] for a in actors.values()]
    latency = np.concatenate([a["weight_latency_ms_all"] for a in actors.values()] or [np.zeros(0)])
    summary = {
        "map": "builtin" if cfg.map is None else cfg.map,
        "actors": len(cars),
        "speedup": cfg.speedup,
        "steps": sum(a["steps"] for a in actors.values()),
        "wall_s": timeline["done"],
        "timeline_s": timeline,     # since the processes were started: first step, cars done, all done
        "laps": sum(a["laps"] for a in actors.values()),
        "interventions": sum(a["interventions"] for a in actors.values()),
        "emergencies": sum(a["emergencies"] for a in actors.values()),
        "collisions": sum(a["crashes"] for a in actors.values()),
        "control_period_ms": {"p50": float(np.median([p["p50"] for p in periods])),
                              "p99": max(p["p99"] for p in periods), "max": max(p["max"] for p in periods),
                              "overruns": sum(p["overruns"] for p in periods)},
        "weight_latency_ms": {"p50": round(float(np.percentile(latency, 50)), 2) if len(latency) else None,
                              "p99": round(float(np.percentile(latency, 99)), 2) if len(latency) else None},
        "policy_lag": learner["policy_lag"],
        "transitions_produced": sum(a["transitions_produced"] for a in actors.values()),
        "transitions_stored": learner["transitions_stored"],
        # what never reached the learner, counted at the cars (their spools' bound, their
        # full queues) and, as the gaps it could not fill, at the learner
        "transitions_lost": {"spool_full": sum(a["experience"]["spool_lost_transitions"] for a in actors.values()),
                             "unspooled": sum(a["experience"]["spool_unspooled"] for a in actors.values()),
                             "learner_skipped": learner.get("transitions_skipped", 0)},
        "learner_updates": learner["learner_updates"],
        "policy_version": learner["policy_version"],
        "cars": {car: {k: a[k] for k in ("steps", "laps", "clean_laps", "interventions", "control_period_ms")}
                 for car, a in actors.items()},
        "config": asdict(cfg),
        "interrupted": interrupted,
    }
    if cfg.eval_laps and not interrupted:
        from learner.evaluate import evaluate, policy_driver
        from shared.policy import NumpyPolicy, load_policy

        policy = NumpyPolicy(load_policy(run_dir))
        summary["eval"] = evaluate(track, policy_driver(policy), laps=cfg.eval_laps, seed=cfg.seed).summary
    write_json(run_dir / SUMMARY, summary)
    return summary
