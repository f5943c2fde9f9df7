"""The one actor loop: sensors -> actor (policy, supervisor) -> drive, through two seams.

    run_actor(platform, actor, adder, policies, LoopConfig(period_s=0.1), stop)

The car and both `viable train --sim` modes run it, differing only behind its seams
(docs/design.md §3): `adder(transition)` (the Zenoh experience sender, or the learner's
store in one process) and `policies.take()` (the policy subscriber, or `LatestPolicy`),
neither blocking; and in the pacing: 0.1 s on the car, 0 for none (the in-process
learner's updates then interleave deterministically, in `on_step`).

While the platform holds the car (`sensors().info["stop"]`: a stale scan or pose, a
jump, an overrun) the actor does not act: speed 0, the episode ends, nothing is
recorded.  A simulated car faster than real time may pause after a step while more
than `flow_window` of its transitions are not yet stored at the learner; a real car's
clock never waits.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, Protocol

import numpy as np

from shared.policy import NumpyPolicy, PolicyWeights
from vehicle.actor import Actor, ActorStep, Transition
from vehicle.platform import Sensors

Adder = Callable[[Transition], None]


class PolicySource(Protocol):
    def take(self) -> NumpyPolicy | PolicyWeights | None:
        """The newest weights not taken before, or None; never blocks."""


class LatestPolicy:
    """The in-process policy source: the learner `put`s weights, the loop `take`s the newest."""

    def __init__(self):
        self._newest = None

    def put(self, weights: NumpyPolicy | PolicyWeights) -> None:
        self._newest = weights

    def take(self):
        newest, self._newest = self._newest, None
        return newest


@dataclass(frozen=True)
class LoopConfig:
    period_s: float = 0.1               # the control period (10 Hz on the car; 0: no pacing)
    steps: int = 0                      # stop after this many control steps (0: until stopped)
    stop_after_clean_laps: int = 0      # stop after this many consecutive laps without an intervention, the
                                        # last of them driven by one policy (no new weights taken in it; so a
                                        # goal of 1 is met by the clean lap after a clean lap)
    flow_window: int = 0                # simulated cars only: pause while more transitions than this are
                                        # not yet stored at the learner (0: never pause; a real car's value)


# on_step(step, s, sensors): after each driven step (`step` counts from 1), with the
# sensors the action was chosen from.  observe(step, tick, sensors, s, hold): every
# iteration, held ones too (s None, hold the reason): what telemetry publishes.
OnStep = Callable[[int, ActorStep, Sensors], None]
Observe = Callable[[int, float, Sensors, "ActorStep | None", str], None]


def run_actor(platform, actor: Actor, adder: Adder, policies: PolicySource, config: LoopConfig,
              stop: threading.Event | None = None, *, on_step: OnStep | None = None,
              observe: Observe | None = None, reset: Callable[[], None] | None = None,
              in_flight: Callable[[], int] | None = None) -> dict:
    """Drive until `stop` is set, `config.steps` are done or the clean-lap goal is met;
    returns the run's figures.  `reset` puts a crashed car back (the simulator)."""
    stop = stop if stop is not None else threading.Event()
    actor.adder = adder
    actor.warm_up(platform.sensors())                 # numba's first calls load (or compile) code: before the clock
    paced = config.period_s > 0
    periods, overruns = [], 0                         # ms between control steps; deadlines missed
    flow_waits, flow_wait_s = 0, 0.0                  # pauses for the learner (flow control) and their time
    clean_laps = lap_interventions = step = 0
    goal = config.stop_after_clean_laps
    # the goal's last lap is one policy's: new weights wait from the lap that can meet it
    # (and at least one clean lap behind), so the policy the car ends on drove a whole lap
    # without an intervention; an intervention lets new weights in again at once
    holding = False
    held, holds = 0, {}                               # iterations the platform held the car, by reason
    steering = 0.0                                    # the last steering commanded
    start = deadline = time.monotonic()
    last = None
    while not stop.is_set() and (config.steps == 0 or step < config.steps):
        now = time.monotonic()
        tick = time.time()                            # telemetry's stamp: when this step began
        if last is not None and paced:
            periods.append((now - last) * 1000.0)
        last = now

        new = None if holding else policies.take()      # (held: they stay the newest, not taken)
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
            if observe is not None:
                observe(step, tick, sensors, None, hold)
        else:
            s = actor.step(sensors)
            if s.crashed and reset is not None:       # the baseline's crash: put the car back, act from there
                reset()
                sensors = platform.sensors()
                s = replace(actor.step(sensors), transition=s.transition, crashed=True)
            steering = s.steering
            platform.drive(steering, s.speed)
            done = False
            if s.transition is not None and s.transition.lap:     # the lap the actor just counted
                clean_laps = clean_laps + 1 if lap_interventions == 0 else 0
                lap_interventions = 0
                done = goal > 0 and clean_laps >= goal and holding
                holding = goal > 0 and clean_laps >= max(goal - 1, 1)
            lap_interventions += s.intervened
            holding = holding and not s.intervened
            if observe is not None:
                observe(step, tick, sensors, s, "")
            step += 1
            if on_step is not None:
                on_step(step, s, sensors)
            if done:
                break

        if in_flight is not None and config.flow_window > 0:   # a paused simulator's clock stops
            waited = _wait_for_learner(in_flight, config.flow_window, stop)
            if waited:
                flow_waits, flow_wait_s = flow_waits + 1, flow_wait_s + waited
                deadline += waited
                last += waited
        if paced:
            deadline += config.period_s
            wait = deadline - time.monotonic()
            if wait > 0:
                stop.wait(wait)
            else:                                     # late: count it, do not try to catch up
                overruns += 1
                deadline = time.monotonic()
    st = actor.stats
    period_ms = percentiles(periods, 0.0) | {"max": round(max(periods, default=0.0), 2), "overruns": overruns}
    return {"steps": step, "wall_s": round(time.monotonic() - start, 3), "laps": st.laps,
            "clean_laps": clean_laps, "interventions": st.interventions, "emergencies": st.emergencies,
            "crashes": st.crashes, "transitions_produced": st.transitions + st.counterfactuals,
            "policy_version": actor.policy_version, "policy_swaps": st.policy_swaps,
            "held_steps": held, "held_by_reason": holds, "control_period_ms": period_ms,
            "flow_waits": flow_waits, "flow_wait_s": round(flow_wait_s, 3)}


def percentiles(values, empty=None) -> dict:
    """p50 and p99 of `values`, rounded to 0.01 (each `empty` when there are none)."""
    if len(values) == 0:
        return {"p50": empty, "p99": empty}
    return {f"p{q}": round(float(np.percentile(values, q)), 2) for q in (50, 99)}


def _wait_for_learner(in_flight: Callable[[], int], window: int, stop: threading.Event) -> float:
    """Flow control: sleep (briefly, stop-aware) while more than `window` transitions are
    not yet stored at the learner; returns the seconds waited."""
    if in_flight() <= window:
        return 0.0
    start = time.monotonic()
    while in_flight() > window and not stop.wait(0.002):
        pass
    return time.monotonic() - start
