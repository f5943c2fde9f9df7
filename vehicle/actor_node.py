"""The actor as a node: the 10 Hz control loop on a platform, linked to the learner.

    sensors -> Actor (numpy policy + exploration, supervisor) -> drive

Everything networked happens off this loop: a transition goes to the ExperienceSender
(a deque append), new weights come from the PolicySubscriber (a reference read), the
telemetry record is a reference assignment.  With no learner the car drives on the
weights it has and the supervisor keeps it safe; its experience waits in the spool.

While the platform holds the car (`sensors().info["stop"]`: the real car's watchdog
saw a stale scan or pose, a jump, an overrun) the actor does not act: it commands
speed 0, ends the episode, and records nothing, because what happens to a held car
says nothing about the action that was chosen before.

A simulated car running faster than real time may be flow-controlled
(`ActorNodeConfig.flow_window` > 0): its clock can wait where a real car's cannot, so
after a step its loop pauses while more than the window of its transitions are not yet
stored at the learner (the learner's acks say how far).  A burst of simulated cars then
runs as fast as the learner takes their experience, instead of overflowing the queues
between them.  0 (the default, and what a real car or a paced simulator uses): never wait.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from shared.keys import CarKeys
from shared.messages import Telemetry
from shared.policy import PolicyWeights
from vehicle.actor import Actor, ActorConfig, ActorStep
from vehicle.experience_sender import ExperienceSender
from vehicle.policy_subscriber import PolicySubscriber
from vehicle.spool import Spool
from vehicle.telemetry import TelemetryPublisher


@dataclass(frozen=True)
class ActorNodeConfig:
    period_s: float = 0.1               # the control period (10 Hz on the car; shorter runs the sim faster)
    steps: int = 0                      # stop after this many control steps (0: until stopped)
    stop_after_clean_laps: int = 0      # stop after this many consecutive laps without an intervention
    spool_dir: str = "spool"
    spool_batches: int = 10_000         # the spool's bound (batches of `batch_size`)
    batch_size: int = 20                # transitions per experience batch (or what waited `batch_delay_s`)
    batch_delay_s: float = 0.02
    fetch_timeout_s: float = 2.0        # how long to ask for the learner's current policy at start
    drain_timeout_s: float = 15.0       # after driving, wait this long for the learner to ack everything
    scan_decimation: int = 4            # telemetry carries every n-th beam
    flow_window: int = 0                # simulated cars only: pause while more transitions than this are
                                        # not yet stored at the learner (0: never pause; a real car's value)


@dataclass
class ControlTiming:
    """Periods between control steps (ms) and deadline overruns."""

    periods_ms: list
    overruns: int = 0

    def summary(self) -> dict:
        p = np.asarray(self.periods_ms) if self.periods_ms else np.zeros(1)
        return {"p50": round(float(np.percentile(p, 50)), 2), "p99": round(float(np.percentile(p, 99)), 2),
                "max": round(float(p.max()), 2), "overruns": self.overruns}


def experience_sender(session: zenoh.Session, keys: CarKeys, config: ActorNodeConfig) -> ExperienceSender:
    """The car's experience sender over its spool, as `config` sizes them (not started)."""
    spool = Spool(Path(config.spool_dir), max_batches=config.spool_batches)
    return ExperienceSender(session, keys, spool, batch_size=config.batch_size, max_delay_s=config.batch_delay_s)


def run_actor(platform, actor: Actor, session: zenoh.Session, keys: CarKeys, config: ActorNodeConfig,
              stop: threading.Event, *, on_step: Callable[[int, ActorStep, dict], None] | None = None,
              reset: Callable[[], None] | None = None, park: Callable[[], None] | None = None,
              sender: ExperienceSender | None = None) -> dict:
    """Drive until `stop` is set, `config.steps` are done or the clean-lap goal is met;
    returns the run's figures.  `reset` puts a crashed car back (the simulator); `park`
    stops a real car once driving ends, before waiting for the learner's acks.  `sender`
    (default: `experience_sender` for `config`) is the one a caller keeps to watch its
    queues; run_actor starts and closes it."""
    sender = sender if sender is not None else experience_sender(session, keys, config)
    policies = PolicySubscriber(session, keys, current=None)
    telemetry = TelemetryPublisher(session, keys, scan_decimation=config.scan_decimation)
    sender.start()
    telemetry.start()
    actor.adder = sender.put
    try:
        policies.fetch_latest(timeout=config.fetch_timeout_s)     # the loop's first take() installs it
        in_flight = (lambda: sender.in_flight) if config.flow_window > 0 else None
        result = _loop(platform, actor, policies, telemetry, keys.car, config, stop, on_step, reset, in_flight)
        if park is not None:
            park()
        result["unacked_at_exit"] = _drain(sender, config.drain_timeout_s)
        latency = list(policies.in_use_latency_ms)
        return result | {"weight_latency_ms": _percentiles(latency), "weight_latency_ms_all": latency,
                         "experience": sender.stats(), "policy": policies.stats(),
                         "telemetry": telemetry.stats()}
    finally:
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


def _warm_up(platform, actor: Actor) -> None:
    """Call what the loop calls once before the clock starts (numba loads compiled code
    on first use)."""
    sensors = platform.sensors()
    actor.policy.act(sensors.observation())
    if actor.supervisor is not None:
        actor.supervisor.check(pose=sensors.pose, speed=sensors.speed, steering=sensors.steering, action=0.0)


def _wait_for_learner(in_flight: Callable[[], int], window: int, stop: threading.Event) -> float:
    """Flow control: sleep (briefly, stop-aware) while more than `window` transitions are
    not yet stored at the learner; returns the seconds waited."""
    if in_flight() <= window:
        return 0.0
    start = time.monotonic()
    while in_flight() > window and not stop.wait(0.002):
        pass
    return time.monotonic() - start


def _loop(platform, actor, policies, telemetry, car, config, stop, on_step, reset, in_flight=None) -> dict:
    _warm_up(platform, actor)
    timing = ControlTiming([])
    flow_waits, flow_wait_s = 0, 0.0                  # pauses for the learner (flow control) and their time
    speed = actor.config.speed
    clean_laps = 0
    lap_interventions = 0
    step = 0
    held, holds = 0, {}                               # iterations the platform held the car, by reason
    steering = 0.0                                    # the last steering commanded
    start = time.monotonic()
    deadline = start
    last = None
    while not stop.is_set() and (config.steps == 0 or step < config.steps):
        now = time.monotonic()
        tick = time.time()                            # telemetry's stamp: when this step began
        if last is not None:
            timing.periods_ms.append((now - last) * 1000.0)
        last = now

        new = policies.take()
        if new is not None:
            actor.set_policy(new)
        sensors = platform.sensors()
        hold = sensors.info.get("stop")
        if hold:                                      # the platform holds the car: no action, no experience
            actor.end_episode()
            held += 1
            kind = hold.split(":", 1)[0]
            holds[kind] = holds.get(kind, 0) + 1
            platform.drive(steering, 0.0)             # keeps the command fresh, so the car may go on
            telemetry.publish(_telemetry(car, step, tick, sensors, None, actor, hold))
        else:
            s = actor.step(sensors)
            closed = s.transition
            if s.crashed and reset is not None:      # the baseline's crash: put the car back
                reset()
                sensors = platform.sensors()
                s = actor.step(sensors)
            steering = s.steering
            platform.drive(steering, speed)
            if closed is not None and closed.lap:     # the lap the actor just counted
                clean_laps = clean_laps + 1 if lap_interventions == 0 else 0
                lap_interventions = 0
            lap_interventions += s.intervened
            telemetry.publish(_telemetry(car, step, tick, sensors, s, actor))
            step += 1
            if on_step is not None:
                on_step(step, s, sensors.info)
            if config.stop_after_clean_laps and clean_laps >= config.stop_after_clean_laps:
                break

        if in_flight is not None:                     # a paused simulator's clock stops: its periods exclude it
            waited = _wait_for_learner(in_flight, config.flow_window, stop)
            if waited:
                flow_waits, flow_wait_s = flow_waits + 1, flow_wait_s + waited
                deadline += waited
                last += waited
        deadline += config.period_s
        wait = deadline - time.monotonic()
        if wait > 0:
            stop.wait(wait)
        else:                                         # late: count it, do not try to catch up
            timing.overruns += 1
            deadline = time.monotonic()
    st = actor.stats
    return {"steps": step, "wall_s": round(time.monotonic() - start, 3), "laps": st.laps,
            "clean_laps": clean_laps, "interventions": st.interventions, "emergencies": st.emergencies,
            "crashes": st.crashes, "transitions_produced": st.transitions + st.counterfactuals,
            "policy_version": actor.policy_version, "policy_swaps": st.policy_swaps,
            "held_steps": held, "held_by_reason": holds, "control_period_ms": timing.summary(),
            "flow_waits": flow_waits, "flow_wait_s": round(flow_wait_s, 3)}


def _percentiles(values: list) -> dict:
    if not values:
        return {"p50": None, "p99": None}
    return {"p50": round(float(np.percentile(values, 50)), 2), "p99": round(float(np.percentile(values, 99)), 2)}


def _telemetry(car: str, step: int, tick: float, sensors, s: ActorStep | None, actor: Actor,
               hold: str = "") -> Telemetry:
    """The step as viewers see it; `s` is None while the platform holds the car (`hold`
    says why, in the record's `emergency`)."""
    tr = s.transition if s is not None else None
    applied = float(s.steering) if s is not None else float(sensors.steering)
    emergency = hold or ("emergency" if s is not None and s.emergency else "")
    return Telemetry(car=car, step=step, time=tick, pose=tuple(map(float, sensors.pose)),
                     speed=float(sensors.speed), steer_agent=float(s.agent_action) if s is not None else applied,
                     steer_applied=applied, intervened=bool(s is not None and s.intervened),
                     policy_version=int(actor.policy_version),
                     reward=float(tr.reward) if tr is not None else 0.0, laps=int(actor.stats.laps),
                     collision=bool(sensors.info.get("collision", False)), emergency=emergency,
                     scan=np.asarray(sensors.ranges, np.float32), scan_angle_min=float(sensors.angle_min),
                     scan_angle_increment=float(sensors.angle_increment))


def untrained_policy() -> PolicyWeights:
    """Version 0, until the learner's first weights arrive: all zeros, so it steers
    straight (plus exploration) and the supervisor does the rest."""
    from shared.policy import layer_names, mlp_architecture

    arch = mlp_architecture()
    return PolicyWeights(0, arch, {name: np.zeros(shape, np.float32) for name, shape in layer_names(arch)})
