"""The actor core: what it stores after an intervention (the agent's rejected action,
-1, terminal; never the supervisor's action), the baseline's crash handling, policy
swaps, and that it stays free of torch."""

from __future__ import annotations

import subprocess
import sys
import numpy as np
import pytest

from learner.replay import ReplayAdder, ReplayBuffer
from shared.policy import ActionRange
from fakes import Decision, constant_policy
from vehicle.actor import Actor, ActorConfig
from vehicle.platform import Sensors
from vehicle.sim import SimCar
from vehicle.sim.platform import SimPlatform


def ask_each(pose, actions, yaw_offsets, accepts_one):
    """`Supervisor.accepts` for fakes: one question per action, the heading off by its offset."""
    offsets = np.zeros(len(actions)) if yaw_offsets is None else yaw_offsets
    x, y, yaw = pose
    return np.array([accepts_one((x, y, yaw + e), a) for a, e in zip(actions, offsets)], dtype=bool)


class _AsksByChecking:
    """A fake's `accepts`: its own `check`, counted like one."""

    def accepts(self, pose, speed, steering, actions, yaw_offsets=None):
        return ask_each(pose, actions, yaw_offsets,
                        lambda q, a: not self.check(q, speed, steering, a).intervened)


class ScriptedSupervisor(_AsksByChecking):
    """Intervenes (with `fallback`) on the calls whose index is in `at`."""

    def __init__(self, at: set[int], fallback: float = -0.3):
        self.at, self.fallback, self.calls = at, fallback, 0

    def check(self, pose, speed, steering, action, yaw_rate=None):
        i, self.calls = self.calls, self.calls + 1
        if i in self.at:
            return Decision(self.fallback, True, False, "pure-pursuit")
        return Decision(action, False, False, "safe")


def drive(actor, platform, steps):
    out = []
    for _ in range(steps):
        s = actor.step(platform.sensors())
        out.append(s)
        platform.drive(s.steering, 2.0)
    return out


def test_intervention_stores_the_agents_rejected_action_and_the_car_drives_on(ring):
    replay = ReplayBuffer(100, 20)
    stored = []
    adder = ReplayAdder(replay, ActionRange(0.4))
    actor = Actor(constant_policy(0.2), ScriptedSupervisor({3}, fallback=-0.3),
                  lambda t: (stored.append(t), adder(t)), ActorConfig(exploration_noise=0.0))
    platform = SimPlatform(SimCar(ring), seed=0)
    steps = drive(actor, platform, 7)

    assert steps[3].intervened and steps[3].steering == pytest.approx(-0.3)   # the supervisor's action is driven
    assert steps[3].agent_action == pytest.approx(0.2)
    tr = stored[3]                                    # closed by the sensors of step 4
    assert tr.intervened and tr.terminal and tr.reward == -1.0
    assert tr.action == pytest.approx(0.2)            # the agent's rejected action ...
    assert tr.applied == pytest.approx(-0.3)          # ... not the supervisor's
    assert replay.column("action")[3, 0] == pytest.approx(0.2 / 0.4)
    assert replay.column("reward")[3, 0] == -1.0 and replay.column("terminal")[3, 0] == 1.0
    for i in (0, 1, 2, 4, 5):
        assert stored[i].reward == 0.0 and not stored[i].terminal and not stored[i].intervened
    # not reset: the next episode starts where the intervention left the car
    np.testing.assert_array_equal(stored[4].obs, tr.next_obs)
    assert platform.car.steps == 7 and actor.stats.episodes == 2
    assert actor.stats.interventions == 1 and actor.stats.transitions == 6


def test_each_transition_chains_to_the_next(ring):
    stored = []
    actor = Actor(constant_policy(0.1), ScriptedSupervisor(set()), stored.append, ActorConfig(seed=0))
    drive(actor, SimPlatform(SimCar(ring), seed=0), 20)
    for a, b in zip(stored, stored[1:]):
        np.testing.assert_array_equal(a.next_obs, b.obs)
    assert len({round(t.action, 6) for t in stored}) > 5          # exploration noise is on by default


def _sensors(info=None, pose=(0.0, 0.0, 0.0)):
    return Sensors(ranges=np.full(1080, 3.0, np.float32), angle_min=-2.35, angle_increment=4.7 / 1079,
                   pose=pose, speed=2.0, steering=0.0, info=info or {})


def test_baseline_rewards_progress_laps_and_crashes():
    stored = []
    actor = Actor(constant_policy(0.0), None, stored.append,
                  ActorConfig(exploration_noise=0.0, progress_reward=True, track_length=50.0, lap_reward=1.0))
    actor.step(_sensors({"progress_m": 0.0}))
    actor.step(_sensors({"progress_m": 0.2}))
    actor.step(_sensors({"progress_m": 0.5, "lap_completed": True}))
    crash = actor.step(_sensors({"progress_m": 0.7, "collision": True}))
    assert [round(t.reward, 6) for t in stored] == [round(0.2 / 50, 6), round(0.3 / 50 + 1.0, 6), -1.0]
    assert [t.terminal for t in stored] == [False, False, True]
    assert crash.crashed and actor.stats.crashes == 1 and actor.stats.laps == 1
    # after the platform's reset a new episode opens; nothing dangles from the crash
    assert actor.step(_sensors({"progress_m": 0.0})).transition is None


def test_baseline_crash_on_the_simulated_car_resets_to_the_start(ring):
    """Driving straight in the ring hits the outer wall; the run loop resets the car."""
    stored = []
    actor = Actor(constant_policy(0.0), None, stored.append,
                  ActorConfig(exploration_noise=0.0, progress_reward=True, track_length=ring.length))
    platform = SimPlatform(SimCar(ring), seed=0)
    start = platform.sensors().pose
    for _ in range(100):
        s = actor.step(platform.sensors())
        if s.crashed:
            platform.reset()
            break
        platform.drive(s.steering, 2.0)
    else:
        pytest.fail("driving straight never crashed")
    assert stored[-1].terminal and stored[-1].reward == -1.0
    assert all(not t.terminal and t.reward > -0.5 for t in stored[:-1])
    assert platform.sensors().pose == pytest.approx(start)


def test_policy_swap_takes_effect_on_the_next_step():
    stored = []
    actor = Actor(constant_policy(0.1, version=1), None, stored.append, ActorConfig(exploration_noise=0.0))
    a = actor.step(_sensors())
    actor.set_policy(constant_policy(-0.2, version=2))
    b = actor.step(_sensors())
    actor.step(_sensors())
    assert a.agent_action == pytest.approx(0.1) and b.agent_action == pytest.approx(-0.2)
    assert [t.policy_version for t in stored] == [1, 2]
    assert actor.stats.policy_swaps == 1


def test_lap_reward_in_supervised_mode_and_random_warmup():
    stored = []
    actor = Actor(constant_policy(0.1), ScriptedSupervisor(set()), stored.append,
                  ActorConfig(lap_reward=1.0, random_steps=2, seed=0))
    first = actor.step(_sensors())
    actor.step(_sensors({"lap_completed": True}))
    actor.step(_sensors())
    assert first.agent_action != pytest.approx(0.1)          # warm-up: uniform random
    assert [t.reward for t in stored] == [1.0, 0.0]


def test_the_actor_side_never_imports_torch():
    code = ("import sys, vehicle.actor, vehicle.sim.platform, shared.policy; "
            "assert 'torch' not in sys.modules and 'rerun' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


class ThresholdSupervisor(_AsksByChecking):
    """Rejects every action above `limit` (rad), replacing it with `limit`."""

    def __init__(self, limit: float):
        self.limit, self.calls = limit, 0

    def check(self, pose, speed, steering, action, yaw_rate=None):
        self.calls += 1
        if action > self.limit:
            return Decision(self.limit, True, False, "pure-pursuit")
        return Decision(action, False, False, "safe")


def test_counterfactual_labels_are_rejected_candidates_only_and_never_driven():
    stored = []
    sup = ThresholdSupervisor(0.1)
    actor = Actor(constant_policy(0.0), sup, stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=8, seed=1))
    steps = [actor.step(_sensors()) for _ in range(5)]
    assert sup.calls == 5 * 9                                 # the agent's action + 8 candidates a step
    assert all(s.steering == 0.0 and not s.intervened for s in steps)
    labels = [t for t in stored if t.counterfactual]
    real = [t for t in stored if not t.counterfactual]
    assert len(real) == 4 and all(t.reward == 0.0 and t.action == 0.0 for t in real)
    assert labels and len(labels) == actor.stats.counterfactuals
    assert all(t.action > 0.1 and t.reward == -1.0 and t.terminal and t.intervened for t in labels)
    assert actor.stats.interventions == 0                     # checking a candidate is not an intervention


def test_safe_labels_give_accepted_candidates_value_zero():
    stored = []
    actor = Actor(constant_policy(0.0), ThresholdSupervisor(0.1), stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=10, counterfactual_spread=0.5, safe_labels=True,
                              seed=2))
    for _ in range(3):
        actor.step(_sensors())
    labels = [t for t in stored if t.counterfactual]
    assert len(labels) == 30 and all(t.terminal for t in labels)      # every candidate is a label
    for t in labels:
        assert (t.reward, t.intervened) == ((-1.0, True) if t.action > 0.1 else (0.0, False))
    assert {t.intervened for t in labels} == {True, False}


def test_margin_labels_mark_accepted_candidates_within_the_margin_of_a_rejected_action():
    stored = []
    sup = ThresholdSupervisor(0.1)
    actor = Actor(constant_policy(0.0), sup, stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=40, counterfactual_spread=0.5, safe_labels=True,
                              label_margin=0.05, margin_reward=-0.5, seed=3))
    steps = [actor.step(_sensors()) for _ in range(3)]
    assert all(s.steering == 0.0 and not s.intervened for s in steps)    # the driven action is checked as before
    labels = [t for t in stored if t.counterfactual]
    assert len(labels) == 120
    for t in labels:
        want = (-1.0, True) if t.action > 0.1 else (-0.5, False) if t.action + 0.05 > 0.1 else (0.0, False)
        assert (t.reward, t.intervened) == want, t.action
    assert {t.reward for t in labels} == {-1.0, -0.5, 0.0}
    accepted = sum(not t.intervened for t in labels)
    assert sup.calls == 3 * (1 + 40) + 2 * accepted                # two more checks per accepted candidate
    # the range's end is no edge: a shift past it is clipped back, not rejected
    low = [t for t in labels if t.action - 0.05 < -0.4]
    assert low and all(t.reward == 0.0 for t in low)


class ProgressSupervisor(ThresholdSupervisor):
    """The threshold supervisor, with a progress gain equal to the action (m per rad)."""

    def progress_gain(self, pose, speed, steering, actions, seconds, heading_margin=0.0):
        self.asked = (seconds, heading_margin)
        return np.asarray(actions, float).copy()


@pytest.mark.parametrize("above", [True, False])
def test_lap_time_labels_value_the_accepted_candidates_by_their_progress_gain(above):
    stored = []
    sup = ProgressSupervisor(0.1)
    actor = Actor(constant_policy(0.0), sup, stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=40, counterfactual_spread=0.5, safe_labels=True,
                              label_margin=0.05, progress_labels=4.0, progress_horizon=1.0,
                              progress_heading_margin=0.2, progress_above_pursuit=above, seed=4))
    actor.step(_sensors())
    assert sup.asked == (1.0, 0.2)
    labels = [t for t in stored if t.counterfactual]
    assert len(labels) == 40
    for t in labels:
        gain = t.action if above else min(t.action, 0.0)
        want = -1.0 if t.action + 0.05 > 0.1 else 4.0 * gain / (2.0 * 1.0)   # speed 2 m/s
        assert t.reward == pytest.approx(want), t.action
    assert any(t.reward > 0 for t in labels) == above


class HeadingSupervisor(ThresholdSupervisor):
    """Accepts an action while action + heading <= limit: turned left already, less left
    steering is safe.  Records the headings it was asked from."""

    def __init__(self, limit: float):
        super().__init__(limit)
        self.asked_yaws, self.checked_yaws = [], []

    def check(self, pose, speed, steering, action, yaw_rate=None):
        self.checked_yaws.append(pose[2])
        return super().check(pose, speed, steering, action + pose[2])

    def accepts(self, pose, speed, steering, actions, yaw_offsets=None):
        def one(q, a):
            self.asked_yaws.append(q[2])
            return a + q[2] <= self.limit
        return ask_each(pose, actions, yaw_offsets, one)


@pytest.mark.parametrize("noise", [0.0, 0.1])
def test_heading_noise_asks_each_label_with_the_heading_a_little_off_and_drives_the_true_one(noise):
    stored = []
    sup = HeadingSupervisor(0.1)
    actor = Actor(constant_policy(0.0), sup, stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=40, counterfactual_spread=0.5, safe_labels=True,
                              label_heading_noise=noise, seed=5))
    for _ in range(5):
        actor.step(_sensors())
    assert sup.checked_yaws == [0.0] * 5                      # the driven check: the car's own heading
    offsets = np.asarray(sup.asked_yaws)
    assert len(offsets) == 5 * 40
    if noise == 0.0:
        assert (offsets == 0.0).all()
    else:
        assert 0.07 < offsets.std() < 0.13 and abs(offsets.mean()) < 0.03
    labels = [t for t in stored if t.counterfactual]
    near = [t for t in labels if -0.1 < t.action < 0.1]       # safe from the true heading
    assert near and all(t.reward in (0.0, -1.0) for t in labels)
    assert any(t.reward == -1.0 for t in near) == (noise > 0)  # ... but not always from a heading a bit off
    assert all(t.reward == 0.0 for t in labels if t.action < -0.35)    # far from the edge: always safe
