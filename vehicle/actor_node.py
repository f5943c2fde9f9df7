"""The actor as a node: the one actor loop (vehicle/actor_loop.py) on a platform, linked
to the learner over Zenoh.

    sensors -> Actor (numpy policy + exploration, supervisor) -> drive

Everything networked happens off the loop, behind its two seams: a transition goes to
the ExperienceSender (a deque append), new weights come from the PolicySubscriber (a
reference read); the telemetry record is a reference assignment.  With no learner the
car drives on the weights it has and the supervisor keeps it safe; its experience waits
in the spool.  A simulated car faster than real time may be flow-controlled by what the
learner's acks say it has stored (`LoopConfig.flow_window`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from shared.keys import CarKeys
from shared.messages import Telemetry
from shared.presence import Presence
from shared.policy import OBS_SIZE, RACE_OBS_SIZE, PolicyWeights, layer_names, mlp_architecture
from vehicle.actor import Actor, ActorStep
from vehicle.actor_loop import LoopConfig, OnStep, percentiles, run_actor
from vehicle.experience_sender import ExperienceSender
from vehicle.platform import Sensors
from vehicle.policy_subscriber import PolicySubscriber
from vehicle.spool import Spool
from vehicle.telemetry import TelemetryPublisher


@dataclass(frozen=True)
class ActorNodeConfig:
    loop: LoopConfig = field(default_factory=LoopConfig)
    spool_dir: str = "spool"
    spool_batches: int = 10_000         # the spool's bound (batches of `batch_size`)
    batch_size: int = 20                # transitions per experience batch (or what waited `batch_delay_s`)
    batch_delay_s: float = 0.02
    fetch_timeout_s: float = 2.0        # how long to ask for the learner's current policy at start
    drain_timeout_s: float = 15.0       # after driving, wait this long for the learner to ack everything
    scan_decimation: int = 4            # telemetry carries every n-th beam
    listener_wait_s: float = 0.0        # before driving, wait up to this long for a recorder (its liveliness
                                        # token): a recorded simulated run, so that its recording has every step


def experience_sender(session: zenoh.Session, keys: CarKeys, config: ActorNodeConfig) -> ExperienceSender:
    """The car's experience sender over its spool, as `config` sizes them (not started)."""
    spool = Spool(Path(config.spool_dir), max_batches=config.spool_batches)
    return ExperienceSender(session, keys, spool, batch_size=config.batch_size, max_delay_s=config.batch_delay_s)


def run_node(platform, actor: Actor, session: zenoh.Session, keys: CarKeys, config: ActorNodeConfig,
             stop: threading.Event, *, on_step: OnStep | None = None,
             reset: Callable[[], None] | None = None, park: Callable[[], None] | None = None,
             sender: ExperienceSender | None = None) -> dict:
    """Drive (`run_actor`) with the Zenoh seams until `stop` is set or the loop's goal is
    met; returns the run's figures.  `reset` puts a crashed car back (the simulator);
    `park` stops a real car once driving ends, before waiting for the learner's acks.
    `sender` (default: `experience_sender` for `config`) is the one a caller keeps to
    watch its queues; run_node starts and closes it."""
    sender = sender if sender is not None else experience_sender(session, keys, config)
    policies = PolicySubscriber(session, keys, current=None, like=actor.policy)
    telemetry = TelemetryPublisher(session, keys, scan_decimation=config.scan_decimation)
    recorder = Presence(session, keys.alive_recorder) if config.listener_wait_s > 0 else None
    sender.start()
    telemetry.start()
    try:
        policies.fetch_latest(timeout=config.fetch_timeout_s)     # the loop's first take() installs it
        # a recorded run: wait for the recorder's token, not just for some subscriber (the
        # learner reads every car's telemetry too; a car that drove once the learner's
        # subscription matched lost its first 12 records, 0.3 s, on a loaded machine)
        deadline = time.monotonic() + config.listener_wait_s
        while (recorder is not None and not (recorder.alive and telemetry.listening)
               and time.monotonic() < deadline and not stop.wait(0.02)):
            pass

        def observe(step: int, tick: float, sensors: Sensors, s: ActorStep | None, hold: str) -> None:
            telemetry.publish(_telemetry(keys.car, step, tick, sensors, s, actor, hold))

        result = run_actor(platform, actor, sender.put, policies, config.loop, stop, on_step=on_step,
                           observe=observe, reset=reset, in_flight=lambda: sender.in_flight)
        if park is not None:
            park()
        result["unacked_at_exit"] = _drain(sender, config.drain_timeout_s)
        latency = list(policies.in_use_latency_ms)
        return result | {"weight_latency_ms": percentiles(latency), "weight_latency_ms_all": latency,
                         "experience": sender.stats(), "policy": policies.stats(),
                         "telemetry": telemetry.stats()}
    finally:
        if recorder is not None:
            recorder.close()
        telemetry.close()
        policies.close()
        sender.close()


def _drain(sender: ExperienceSender, timeout: float) -> int:
    """Wait (bounded) until the learner has acknowledged every transition, so a finished
    run leaves nothing only this car's spool holds; returns how many are still unacked
    (they stay in the spool for the next run)."""
    deadline = time.monotonic() + timeout
    while True:
        st = sender.stats()
        unacked = st["queued"] + max(0, st["spool_next_seq"] - 1 - st["spool_acked"])
        if unacked == 0 or time.monotonic() >= deadline:
            return unacked
        time.sleep(0.05)


def _telemetry(car: str, step: int, tick: float, sensors, s: ActorStep | None, actor: Actor,
               hold: str = "") -> Telemetry:
    """The step as viewers see it; `s` is None while the platform holds the car (`hold`
    says why, in the record's `emergency`; a racing car's speeds are then 0)."""
    applied = float(s.steering) if s is not None else float(sensors.steering)
    speeds = {}
    if actor.policy.racing:         # asked for and commanded
        speeds = ({"speed_agent": 0.0, "speed_applied": 0.0} if s is None else
                  {"speed_agent": float(s.agent_action[1]), "speed_applied": float(s.speed)})
    return Telemetry(car=car, step=step, time=tick, pose=tuple(map(float, sensors.pose)), speed=float(sensors.speed),
                     steer_agent=float(np.atleast_1d(s.agent_action)[0]) if s is not None else applied,
                     steer_applied=applied, intervened=bool(s is not None and s.intervened),
                     policy_version=int(actor.policy_version),
                     reward=float(s.transition.reward) if s is not None and s.transition is not None else 0.0,
                     laps=int(actor.stats.laps), collision=bool(sensors.info.get("collision", False)),
                     emergency=hold or ("emergency" if s is not None and s.emergency else ""),
                     scan=np.asarray(sensors.ranges, np.float32), scan_angle_min=float(sensors.angle_min),
                     scan_angle_increment=float(sensors.angle_increment), **speeds)


def untrained_policy(speeds: tuple[float, float] | None = None) -> PolicyWeights:
    """Version 0, until the learner's first weights arrive: all zeros, so it steers
    straight (plus exploration) and the supervisor does the rest; with `speeds`, a racing
    policy (steering and speed, the middle of the range)."""
    arch = mlp_architecture(OBS_SIZE if speeds is None else RACE_OBS_SIZE, speeds=speeds)
    return PolicyWeights(0, arch, {name: np.zeros(shape, np.float32) for name, shape in layer_names(arch)})
