"""No n-step return reaches across a break in a car's experience.

The distributed path end to end (the actor node's loop, the experience sender and its
spool, Zenoh, the receiver, the learner node's n-step folding), driven through every
break the learner cannot see in the data itself: a watchdog hold, transitions the
sender's full queue dropped, a batch lost on the wire and pulled back late from the
spool, and a car restart.  Each observation carries the platform's clock (one tick a
control iteration, held ones too), so a stored row whose next_obs is more ticks on
than its `steps` spans a break.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from fakes import Decision, constant_policy
from learner.learner_node import LearnerNode, LearnerNodeConfig
from learner.td3 import TD3Config
from shared.keys import CarKeys, FleetKeys
from vehicle.actor import Actor, ActorConfig
from vehicle.actor_loop import LoopConfig
from vehicle.actor_node import ActorNodeConfig, run_node
from vehicle.experience_sender import ExperienceSender
from vehicle.platform import Sensors
from vehicle.spool import Spool
from wire_util import sessions, wait_until

N_STEP, TICK = 10, 1 / 4096           # obs[0] = clock x TICK: exact in float32


@dataclass
class ClockSensors(Sensors):
    clock: int = 0

    def observation(self) -> np.ndarray:
        obs = np.zeros(20, np.float32)
        obs[0] = self.clock * TICK
        return obs


class ClockPlatform:
    """A car whose clock ticks once a control iteration; held (the watchdog) at `holds`."""

    def __init__(self, clock: list, holds: range):
        self.clock, self.holds = clock, holds

    def sensors(self) -> ClockSensors:
        t = self.clock[0]
        return ClockSensors(np.ones(1080, np.float32), -2.35, 4.7 / 1080, (0.0, 0.0, 0.0), 2.0, 0.0,
                            info={"stop": "stale-scan: held" if t in self.holds else None}, clock=t)

    def drive(self, steering: float, speed: float) -> None:
        self.clock[0] += 1


class EveryNth:
    """A supervisor that steps in at every n-th check (terminal transitions too)."""

    def __init__(self, n: int):
        self.n, self.checks = n, 0

    def check(self, pose, speed, steering, action, yaw_rate=None):
        self.checks += 1
        return Decision(0.0, self.checks % self.n == 0, False, "pure-pursuit" if self.checks % self.n == 0 else "safe")


class StallingSender(ExperienceSender):
    """The sender thread stalls (a stuck link) while `stalled` is set: the car's puts
    overflow its small queue, and the oldest transitions are dropped (given seqs, never sent)."""

    stalled = threading.Event()

    def _tick(self) -> None:
        while self.stalled.is_set():
            time.sleep(0.005)
        super()._tick()


def _drive(session, tmp_path, clock, holds, steps, lose_from=None, stall_at=None):
    keys = CarKeys("t", "car1")
    node = ActorNodeConfig(LoopConfig(period_s=0.002, steps=steps), fetch_timeout_s=0.1, drain_timeout_s=10.0)
    lost = []

    def lose(seq: int) -> bool:                     # the first batch from `lose_from` on never arrives
        if lose_from is not None and seq >= lose_from and not lost:
            lost.append(seq)
            return True
        return False
    sender = StallingSender(session, keys, Spool(tmp_path / "spool"), batch_size=5, max_delay_s=0.01, queue_size=8,
                            drop_publish=lose)
    actor = Actor(constant_policy(0.0), EveryNth(23), None, ActorConfig(exploration_noise=0.0))

    def on_step(step, _s, _sensors):
        if stall_at is not None:
            if step == stall_at:
                StallingSender.stalled.set()
            elif step == stall_at + 20:
                StallingSender.stalled.clear()
    return run_node(ClockPlatform(clock, holds), actor, session, keys, node, threading.Event(), on_step=on_step,
                    sender=sender)


def test_no_stored_n_step_row_spans_a_hold_a_drop_a_late_gap_or_a_restart(tmp_path):
    td3 = TD3Config(hidden=(8, 8), n_step=N_STEP, learning_starts=10 ** 9)     # store only
    clock = [0]
    with sessions(tmp_path) as (learner_s, car_s):
        node = LearnerNode(learner_s, FleetKeys("t"), tmp_path / "run", LearnerNodeConfig(td3=td3))
        stop = threading.Event()
        learner = threading.Thread(target=node.run, args=(stop,), daemon=True)
        learner.start()
        try:
            first = _drive(car_s, tmp_path, clock, holds=range(60, 160), steps=300, lose_from=100,
                           stall_at=200)
            clock[0] += 50                                # the car is off while it restarts
            second = _drive(car_s, tmp_path, clock, holds=range(0), steps=150)
            produced = first["transitions_produced"] + second["transitions_produced"]
            lost = sum(r["experience"]["dropped_queue_full"] for r in (first, second))
            wait_until(lambda: node.trainer.stats.stored + lost >= produced, timeout=30, what="everything stored")
        finally:
            stop.set()
            learner.join(30)
            node.close()
    assert first["held_steps"] == 100 and lost > 0, (first["held_steps"], lost)
    assert node.receiver.stats()["cars"]["car1"]["pulls"] >= 1, "the lost batch was pulled back"

    replay = node.trainer.replay
    t0 = np.rint(replay.column("obs")[:, 0] / TICK).astype(int)
    t1 = np.rint(replay.column("next_obs")[:, 0] / TICK).astype(int)
    steps = replay.column("steps")[:, 0].astype(int)
    bad = np.flatnonzero(t1 - t0 != steps)
    assert len(bad) == 0, [(int(t0[i]), int(t1[i]), int(steps[i])) for i in bad[:10]]
    assert len(steps) > 100 and steps.max() == N_STEP and (steps < N_STEP).any()     # folded, and cut short
