"""Learning to race: a racing policy picks steering and speed; the actor, replay, TD3,
the policy file, the wire and the commands carry both; an intervention still stores the
agent's rejected (steering, speed) with -1 and ends the episode, and otherwise the reward
is progress along the track."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from kernels import build_kernel
from learner.config import TrainConfig
from learner.inline import train_inline
from learner.replay import ReplayAdder, ReplayBuffer
from learner.td3 import TD3, TD3Config
from shared.messages import MessageError, decode_experience, decode_policy, encode_experience, encode_policy
from shared.messages import ExperienceBatch
from shared.policy import (RACE_OBS_SIZE, ActionRange, NumpyPolicy, PolicyWeights, layer_names, load_policy,
                           mlp_architecture, save_policy)
from shared.track import Track
from tests.conftest import SMALL_RACE, race_ring
from vehicle.actor import Actor, ActorConfig
from vehicle.actor_node import untrained_policy
from vehicle.sim import SimCar
from vehicle.sim.platform import SimPlatform
from vehicle.supervisor import Supervisor

ROOT = Path(__file__).resolve().parents[1]
SPEEDS = (2.0, 3.5)
SMALL = SMALL_RACE


@pytest.fixture(scope="module")
def ring_race():
    """The racing ring and its small racing kernel."""
    track = race_ring()
    return track, build_kernel(track, SMALL)


def _racing_td3(**changes) -> TD3:
    return TD3(TD3Config(obs_size=RACE_OBS_SIZE, speeds=SPEEDS, **changes))


def test_a_racing_policy_maps_its_two_outputs_onto_steering_and_the_speed_range():
    r = ActionRange(0.4, SPEEDS)
    np.testing.assert_allclose(r.to_car([1.0, -1.0]), [0.4, 2.0])
    np.testing.assert_allclose(r.to_car([-0.5, 1.0]), [-0.2, 3.5])
    np.testing.assert_allclose(r.to_unit(r.to_car([0.3, 0.2])), [0.3, 0.2])
    agent = _racing_td3(greedy_weight=1.0, greedy_grid=5)
    obs = np.random.default_rng(0).uniform(0, 1, RACE_OBS_SIZE).astype(np.float32)
    policy = NumpyPolicy(agent.policy_weights(3))
    assert policy.racing and policy.obs_size == RACE_OBS_SIZE
    np.testing.assert_allclose(policy.act(obs), agent.act(obs), rtol=1e-5, atol=1e-6)
    lo, hi = SPEEDS
    assert -0.4 <= policy.act(obs)[0] <= 0.4 and lo <= policy.act(obs)[1] <= hi


def test_td3_trains_on_two_action_columns():
    agent = _racing_td3(batch_size=8, greedy_weight=1.0, greedy_grid=5, smooth_spatial=1.0)
    rng = np.random.default_rng(0)
    b = 8
    obs, nxt = (rng.uniform(0, 1, (b, RACE_OBS_SIZE)).astype(np.float32) for _ in range(2))
    import torch
    before = agent.actor.params.clone()
    for _ in range(4):
        agent.update(torch.from_numpy(obs), torch.from_numpy(rng.uniform(-1, 1, (b, 2)).astype(np.float32)),
                     torch.zeros(b, 1), torch.from_numpy(nxt), torch.zeros(b, 1))
    assert not torch.equal(before, agent.actor.params) and torch.isfinite(agent.actor.params).all()


def test_a_racing_policy_file_round_trips_and_says_its_speeds(tmp_path):
    w = _racing_td3().policy_weights(5)
    save_policy(tmp_path / "p.npz", w)
    back = load_policy(tmp_path / "p.npz")
    assert back.architecture["speeds"] == list(SPEEDS) and back.digest() == w.digest()
    bad = PolicyWeights(1, {**w.architecture, "layers": [RACE_OBS_SIZE, 100, 100, 1]},
                        {n: np.zeros(s, np.float32) for n, s in
                         layer_names({**w.architecture, "layers": [RACE_OBS_SIZE, 100, 100, 1]})})
    with pytest.raises(ValueError, match="expected 2 for a racing policy"):
        bad.validate()


def test_racing_messages_go_as_schema_2_and_a_steering_learner_refuses_racing_experience():
    w = _racing_td3().policy_weights(2)
    payload = encode_policy(w)
    assert decode_policy(payload).weights.architecture["speeds"] == list(SPEEDS)
    import msgpack
    m = msgpack.unpackb(payload)
    assert m["schema"] == 2
    m["schema"] = 1                                 # a racing architecture under the steering schema
    with pytest.raises(MessageError) as e:
        decode_policy(msgpack.packb(m, use_bin_type=True))
    assert e.value.reason == "field"
    n = 3
    batch = ExperienceBatch("car0", "0" * 16, 0, np.zeros(n, np.int64), np.zeros((n, RACE_OBS_SIZE), np.float32),
                            np.zeros((n, 2), np.float32), np.zeros(n, np.float32),
                            np.zeros((n, RACE_OBS_SIZE), np.float32), np.zeros(n, bool), np.zeros(n, bool),
                            np.zeros(n, bool), np.zeros(n, bool))
    data = encode_experience(batch)
    assert msgpack.unpackb(data)["schema"] == 2
    assert decode_experience(data, RACE_OBS_SIZE, 2).action.shape == (n, 2)
    with pytest.raises(MessageError) as e:
        decode_experience(data, RACE_OBS_SIZE, 1)
    assert e.value.reason == "shape" and "racing" in e.value.detail


@dataclass(frozen=True)
class _Decision:
    action: float
    intervened: bool
    emergency: bool
    reason: str
    speed: float


class _RacingSupervisor:
    """Rejects the agent's action at the given steps, driving (-0.1 rad, 2 m/s) instead."""

    racing = True

    def __init__(self, reject: set[int]):
        self.reject, self.calls = reject, 0

    def check(self, pose, speed, steering, action, yaw_rate=None):
        self.calls += 1
        if self.calls - 1 in self.reject:
            return _Decision(-0.1, True, False, "mode", 2.0)
        return _Decision(float(action[0]), False, False, "safe", float(action[1]))

    def accepts(self, pose, speed, steering, actions, yaw_offsets=None):
        return np.asarray(actions)[:, 1] < 3.0          # slow candidates only


def _constant_racing_policy(steer: float, speed: float) -> PolicyWeights:
    arch = mlp_architecture(RACE_OBS_SIZE, speeds=SPEEDS)
    arrays = {name: np.zeros(shape, np.float32) for name, shape in layer_names(arch)}
    arrays["l2.bias"][:] = np.arctanh(ActionRange(0.4, SPEEDS).to_unit([steer, speed]))
    return PolicyWeights(0, arch, arrays)


def test_an_intervention_stores_the_agents_rejected_steering_and_speed_and_progress_is_the_reward(ring):
    stored = []
    replay = ReplayBuffer(100, RACE_OBS_SIZE, 2)
    adder = ReplayAdder(replay, ActionRange(0.4, SPEEDS))
    actor = Actor(_constant_racing_policy(0.05, 3.0), _RacingSupervisor({3}),
                  lambda t: (stored.append(t), adder(t)),
                  ActorConfig(exploration_noise=0.0, progress_per_m=1.25, counterfactuals=4))
    platform = SimPlatform(SimCar(ring), seed=0)
    steps = []
    for _ in range(6):
        s = actor.step(platform.sensors())
        platform.drive(s.steering, s.speed)
        steps.append(s)
    assert steps[3].intervened and (steps[3].steering, steps[3].speed) == (-0.1, 2.0)    # the supervisor's, driven
    assert (steps[2].steering, steps[2].speed) == pytest.approx((0.05, 3.0))
    driven = [t for t in stored if not t.counterfactual]
    tr = driven[3]
    assert tr.intervened and tr.terminal and tr.reward == -1.0
    np.testing.assert_allclose(tr.action, [0.05, 3.0], rtol=1e-5)        # the agent's rejected action
    for t in driven[:3]:
        assert not t.terminal and t.reward > 0.05, "progress along the track is the reward"
    labels = [t for t in stored if t.counterfactual]
    assert labels and all(t.terminal and t.reward == -1.0 and t.action[1] >= 3.0 for t in labels), \
        "only the rejected candidates are labelled"
    assert replay.column("action").shape[1] == 2 and np.abs(replay.column("action")).max() <= 1.0


def test_the_supervisors_action_is_stored_too_with_its_driven_outcome(ring):
    """supervisor_transitions: beside the agent's -1, what the supervisor drove in its place
    and what came of it (progress, the next observation, not terminal): at the states where
    the agent is wrong, the critic sees an action that is right."""
    stored = []
    actor = Actor(_constant_racing_policy(0.05, 3.0), _RacingSupervisor({2}), stored.append,
                  ActorConfig(exploration_noise=0.0, progress_per_m=1.25, supervisor_transitions=True))
    platform = SimPlatform(SimCar(ring), seed=0)
    for _ in range(5):
        s = actor.step(platform.sensors())
        platform.drive(s.steering, s.speed)
    agent, shown = stored[2], stored[3]
    assert agent.intervened and agent.terminal and agent.reward == -1.0 and not agent.counterfactual
    assert shown.counterfactual and not shown.terminal and not shown.intervened
    np.testing.assert_allclose(shown.action, [-0.1, 2.0])
    assert shown.reward > 0.0
    np.testing.assert_array_equal(shown.obs, agent.obs)
    np.testing.assert_array_equal(shown.next_obs, agent.next_obs)
    assert [t.counterfactual for t in stored] == [False, False, False, True, False]


def test_racing_margin_labels_mark_accepted_actions_a_little_faster_than_allowed(ring):
    """label_margin with label_speed_margin: an accepted candidate whose speed plus the margin
    is rejected is labelled -1 too (the supervisor here accepts below 3 m/s)."""
    stored = []
    actor = Actor(_constant_racing_policy(0.0, 2.5), _RacingSupervisor(set()), stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=64, label_margin=0.05, label_speed_margin=0.5,
                              seed=1))
    platform = SimPlatform(SimCar(ring), seed=0)
    actor.step(platform.sensors())
    labels = np.array([t.action for t in stored if t.counterfactual])
    assert (labels[:, 1] >= 2.5 - 1e-9).all(), "only those within the margin of 3 m/s, or above it"
    assert ((labels[:, 1] < 3.0) & (labels[:, 1] >= 2.5)).any(), "some accepted ones are margin labels"


def test_predicted_labels_continue_accepted_candidates_to_the_state_the_model_predicts(ring_race):
    """An accepted candidate becomes a transition to the supervisor model's state one
    period on: its next observation is the one the car would see there (the same beams
    as the simulated car's, noise aside), its reward the progress it makes."""
    from vehicle.sim import SimConfig

    track, kernel = ring_race
    sup = Supervisor(kernel, track)
    stored = []
    actor = Actor(_constant_racing_policy(0.0, 2.5), sup, stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=16, progress_per_m=1.25, predicted_labels=True,
                              seed=0))
    car = SimCar(track, SimConfig(lidar_noise=0.0))
    platform = SimPlatform(car, seed=0)
    s = actor.step(platform.sensors())
    predicted = [t for t in stored if t.counterfactual and not t.terminal]
    assert predicted and all(t.reward > 0 for t in predicted)
    # the first candidate driven for real from the same state gives the predicted observation
    t = predicted[0]
    before = car.state.copy()
    platform.drive(float(t.action[0]), float(t.action[1]))
    real = NumpyPolicy(_constant_racing_policy(0.0, 2.5)).observation(platform.sensors())
    np.testing.assert_allclose(t.next_obs[-2:], real[-2:], atol=1e-3)       # speed and steering
    np.testing.assert_allclose(t.next_obs[:-2], real[:-2], atol=0.02)       # beams (0.2 m)
    assert not np.allclose(before, car.state)


def test_a_steering_policy_is_refused_under_a_racing_supervisor():
    from fakes import constant_policy
    with pytest.raises(ValueError, match="racing"):
        Actor(constant_policy(0.0), _RacingSupervisor(set()))
    with pytest.raises(ValueError, match="safe labels"):
        Actor(untrained_policy(SPEEDS), _RacingSupervisor(set()), config=ActorConfig(safe_labels=True))


def test_inline_racing_training_drives_faster_than_the_lowest_level_without_a_crash(ring_race, tmp_path):
    track, kernel = ring_race
    cfg = TrainConfig.from_recipe("race", steps=400, seed=0, td3={"speeds": SPEEDS, "learning_starts": 100,
                                                                  "greedy_grid": 5})
    s = train_inline(track, cfg, Supervisor(kernel, track), tmp_path / "run")
    assert s["crashes"] == 0 and s["emergencies"] == 0 and s["steps"] == 400
    policy = NumpyPolicy(load_policy(tmp_path / "run"))
    assert policy.racing and policy.range.speeds == SPEEDS
    rows = np.genfromtxt(tmp_path / "run" / "steps.csv", delimiter=",", names=True)
    assert rows["speed"].max() > SPEEDS[0] + 0.5, "the agent's speed is driven"
    assert rows["agent_speed"].min() >= SPEEDS[0] and rows["agent_speed"].max() <= SPEEDS[1]


def test_race_learns_from_one_step_returns_and_its_baseline_from_ten():
    # race's predicted transitions are one step each: n-step returns on the driven transitions alone
    # bias the critic towards the speed the agent already drives (docs/racing.md); the baseline has
    # no predicted transitions and keeps the returns it was measured with
    assert TrainConfig.from_recipe("race").td3.n_step == 1
    assert TrainConfig.from_recipe("race", baseline=True).td3.n_step == 10
    assert TrainConfig.from_recipe("race", baseline=True, td3={"n_step": 3}).td3.n_step == 3


def _viable(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viable", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


@pytest.mark.parametrize("flags, named", [(["--race", "--speed", "3"], "--speed"),
                                          (["--race", "--recipe", "fast"], "--recipe")])
def test_train_race_refuses_what_it_cannot_honour(flags, named):
    r = _viable("train", "--sim", "--inline", *flags, timeout=60)
    assert r.returncode == 2 and named in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_eval_drives_a_racing_policy_at_its_own_speed_and_refuses_a_speed(ring_race, tmp_path):
    from learner.evaluate import evaluate, policy_driver

    track, kernel = ring_race
    policy = NumpyPolicy(_constant_racing_policy(0.0, 3.0))
    ev = evaluate(track, policy_driver(policy), laps=1, supervisor=Supervisor(kernel, track))
    assert ev.summary["mean_speed_m_s"] > 2.5 and ev.summary["collisions"] == 0
    assert ev.summary["speed_m_s"] is None and ev.summary["normalised_lap_time"] is None, \
        "no fixed speed to report or normalise by: the policy drives its own"
    save_policy(tmp_path / "p.npz", _constant_racing_policy(0.0, 3.0))
    r = _viable("eval", "--policy", str(tmp_path / "p.npz"), "--laps", "1", "--speed", "2", timeout=60)
    assert r.returncode == 2 and "--speed" in r.stderr and "racing policy" in r.stderr, r.stderr


def test_a_racing_cars_telemetry_carries_both_speeds_as_schema_2():
    import msgpack

    from shared.messages import Telemetry, decode_telemetry, encode_telemetry

    t = Telemetry("car0", 3, 1.0, (0.0, 1.0, 0.2), 4.0, 0.1, 0.05, True, 7, speed_agent=6.5, speed_applied=5.0)
    data = encode_telemetry(t)
    assert msgpack.unpackb(data)["schema"] == 2
    back = decode_telemetry(data)
    assert (back.speed_agent, back.speed_applied) == (6.5, 5.0)
    plain = decode_telemetry(encode_telemetry(Telemetry("car0", 3, 1.0, (0.0, 1.0, 0.2), 2.0, 0.1, 0.05, False, 7)))
    assert plain.speed_agent is None and msgpack.unpackb(encode_telemetry(plain))["schema"] == 1
    m = msgpack.unpackb(data)
    m["schema"] = 1
    with pytest.raises(MessageError):
        decode_telemetry(msgpack.packb(m, use_bin_type=True))


def test_the_raceline_action_is_asked_each_step_and_flagged_where_let_through(ring_race):
    """Reference labels: the last candidate is the supervisor's own raceline action (pure
    pursuit on the raceline at its profile); let through, its predicted transition is the
    one flagged `reference`, and no other is."""
    track, kernel = ring_race
    sup = Supervisor(kernel, track)
    stored = []
    actor = Actor(_constant_racing_policy(0.0, 2.5), sup, stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=8, progress_per_m=1.25, predicted_labels=True,
                              reference_labels=True, seed=0))
    platform = SimPlatform(SimCar(track), seed=0)
    for _ in range(5):
        sensors = platform.sensors()
        expected = sup.reference(sensors.pose, sensors.speed)
        before = len(stored)
        s = actor.step(sensors)
        refs = [t for t in stored[before:] if t.reference]
        assert len(refs) == 1 and refs[0].counterfactual and not refs[0].terminal
        np.testing.assert_allclose(refs[0].action, expected, atol=1e-6)
        assert refs[0].reward > 0
        platform.drive(s.steering, s.speed)
    assert expected[1] == pytest.approx(3.0)            # the ring's raceline profile


def test_the_raceline_action_pulls_only_where_it_keeps_a_heading_margin(ring_race):
    """With a reference margin, the raceline's action is flagged only if the supervisor
    also lets it through with the heading that far off either way; where it does not,
    the action is still an accepted candidate with its predicted transition."""
    track, kernel = ring_race
    flagged = {}
    for margin in (0.0, 0.05, 1.2):
        stored = []
        actor = Actor(_constant_racing_policy(0.0, 2.5), Supervisor(kernel, track), stored.append,
                      ActorConfig(exploration_noise=0.0, counterfactuals=8, progress_per_m=1.25, predicted_labels=True,
                                  reference_labels=True, reference_margin=margin, seed=0))
        actor.step(SimPlatform(SimCar(track), seed=0).sensors())
        flagged[margin] = sum(t.reference for t in stored)
        assert sum(t.counterfactual and not t.terminal for t in stored) >= 1
    assert flagged == {0.0: 1, 0.05: 1, 1.2: 0}, flagged


def test_faster_raceline_actions_pull_at_the_fastest_let_through(ring_race):
    """With faster references, the raceline's steering is also asked at speeds a step of
    the profile's apart up to the top speed; the one flagged is the fastest of those let
    through with the heading margin."""
    track, kernel = ring_race
    margin, step = 0.05, 0.05
    sup = Supervisor(kernel, track)
    stored = []
    actor = Actor(_constant_racing_policy(0.0, 2.5), sup, stored.append,
                  ActorConfig(exploration_noise=0.0, counterfactuals=8, progress_per_m=1.25, predicted_labels=True,
                              reference_labels=True, reference_margin=margin, reference_faster=10,
                              reference_step=step, seed=0))
    platform = SimPlatform(SimCar(track), seed=0)
    picked = []
    for _ in range(8):
        sensors = platform.sensors()
        before = len(stored)
        s = actor.step(sensors)
        steer, profile = sup.reference(sensors.pose, sensors.speed)     # as the step's check left it
        speeds = np.unique(np.minimum(profile * (1.0 + step * np.arange(11)), SPEEDS[1]))
        rows = np.stack([np.full(len(speeds), steer), speeds], axis=1)
        args = (sensors.pose, sensors.speed, sensors.steering)
        clear = np.flatnonzero(sup.accepts(*args, rows) & sup.accepts(*args, rows, np.full(len(rows), -margin))
                               & sup.accepts(*args, rows, np.full(len(rows), margin)))
        refs = [t for t in stored[before:] if t.reference]
        assert len(refs) == (clear.size > 0)
        if clear.size:
            np.testing.assert_allclose(refs[0].action, rows[clear[-1]], atol=1e-6)
            picked.append(speeds[clear[-1]] / profile)
        platform.drive(s.steering, s.speed)
    assert max(picked) > 1.0 + step / 2, picked          # faster than the profile


@pytest.mark.parametrize("free, speed_margin, flagged", [
    ([1, 1, 1, 1, 1, 0], 0.0, 4),         # the fastest let through
    ([1, 1, 1, 1, 1, 0], 0.1, 3),         # less the margin: 3.2 m/s at most
    ([1, 1, 1, 1, 1, 0], 0.3, 2),
    ([1, 1, 1, 1, 1, 0], 0.5, 2),         # not under the profile's 3 m/s, which is let through
    ([0, 0, 1, 1, 0, 0], 0.3, 2),         # none that far under: the slowest let through
    ([1, 1, 0, 0, 0, 0], 0.1, 0),         # under the profile where it is not let through
    ([1, 1, 1, 1, 1, 1], 0.3, 5),         # the top speed needs no margin
    ([0, 0, 0, 0, 0, 0], 0.3, -1),
])
def test_the_flagged_reference_keeps_a_speed_margin_under_the_fastest_let_through(ring_race, free, speed_margin,
                                                                                   flagged):
    track, kernel = ring_race
    actor = Actor(_constant_racing_policy(0.0, 2.5), Supervisor(kernel, track), None,
                  ActorConfig(predicted_labels=True, reference_labels=True, reference_speed_margin=speed_margin))
    refs = np.array([[0.1, v] for v in (2.7, 2.85, 3.0, 3.15, 3.3, SPEEDS[1])])
    assert actor._flagged_reference(None, refs, np.array(free, bool), 3.0) == flagged


def test_the_raceline_action_is_asked_at_slower_and_faster_speeds_within_the_range(ring_race):
    track, kernel = ring_race
    actor = Actor(_constant_racing_policy(0.0, 2.5), Supervisor(kernel, track), None,
                  ActorConfig(reference_faster=3, reference_slower=2, reference_step=0.1))
    np.testing.assert_allclose(actor._references(0.2, 3.0)[:, 1], [2.4, 2.7, 3.0, 3.3, SPEEDS[1]])
    np.testing.assert_allclose(actor._references(0.2, 2.1)[:, 1], [SPEEDS[0], 2.1, 2.31, 2.52, 2.73])
    assert (actor._references(0.2, 3.0)[:, 0] == 0.2).all()


def test_without_other_speeds_the_reference_is_the_raceline_action_alone(ring_race):
    """No faster or slower speeds: the one row is the raceline's action as it is, even
    where its profile is under the policy's range (no clipped row beside it)."""
    track, kernel = ring_race
    actor = Actor(_constant_racing_policy(0.0, 2.5), Supervisor(kernel, track), None, ActorConfig())
    np.testing.assert_array_equal(actor._references(0.2, 1.5), [[0.2, 1.5]])
    np.testing.assert_array_equal(actor._references(-0.1, 3.0), [[-0.1, 3.0]])


def test_no_reference_without_a_raceline_or_at_one_speed(ring_race):
    from kernels.params import KernelParams

    track, kernel = ring_race
    plain = Track("ring-race", track.free, track.resolution, track.origin, track.centerline, track.widths)
    assert plain.raceline_path is None
    assert Supervisor(kernel, plain).reference((0.0, 0.0, 0.0), 2.0) is None
    fixed = build_kernel(track, KernelParams.paper(cells_per_m=20, headings=32, modes=5))
    assert Supervisor(fixed, track).reference((0.0, 0.0, 0.0), 2.0) is None


def test_reference_flags_cross_the_wire_for_a_racing_car_only():
    import msgpack
    n = 3
    batch = ExperienceBatch("car0", "0" * 16, 0, np.zeros(n, np.int64), np.zeros((n, RACE_OBS_SIZE), np.float32),
                            np.zeros((n, 2), np.float32), np.zeros(n, np.float32),
                            np.zeros((n, RACE_OBS_SIZE), np.float32), np.zeros(n, bool), np.zeros(n, bool),
                            np.zeros(n, bool), np.ones(n, bool), reference=np.array([False, True, False]))
    back = decode_experience(encode_experience(batch), RACE_OBS_SIZE, 2)
    assert back.reference.tolist() == [False, True, False]
    assert back.slice(1, 2).reference.tolist() == [True]
    m = msgpack.unpackb(encode_experience(batch))
    del m["reference"]                                  # a racing car from before reference labels
    assert not decode_experience(msgpack.packb(m, use_bin_type=True), RACE_OBS_SIZE, 2).reference.any()
    steering = ExperienceBatch("car0", "0" * 16, 0, np.zeros(n, np.int64), np.zeros((n, 20), np.float32),
                               np.zeros((n, 1), np.float32), np.zeros(n, np.float32), np.zeros((n, 20), np.float32),
                               np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool))
    assert "reference" not in msgpack.unpackb(encode_experience(steering))     # its field set as it was


def test_the_reference_pull_takes_the_actor_to_the_reference_action_and_is_kept_in_checkpoints(tmp_path):
    """Reference transitions go into replay and into their own buffer; with a reference
    weight the actor moves to their actions (the critics alone say nothing here: every
    reward is 0), without one it does not; a checkpoint keeps them."""
    from learner.td3 import load_checkpoint, save_checkpoint
    from learner.trainer import Trainer

    target = np.array([0.2, 3.2])           # (rad, m/s)
    rng = np.random.default_rng(0)
    moved = {}
    for weight in (0.0, 3.0):
        trainer = Trainer(TD3Config(obs_size=RACE_OBS_SIZE, speeds=SPEEDS, learning_starts=10, batch_size=32,
                                    reference_weight=weight, seed=0))
        obs = rng.uniform(0, 1, (64, RACE_OBS_SIZE)).astype(np.float32)
        n = len(obs)
        trainer.store(ExperienceBatch("car0", "0" * 16, 0, np.zeros(n, np.int64), obs, np.tile(target, (n, 1)),
                                      np.zeros(n, np.float32), obs, np.zeros(n, bool), np.zeros(n, bool),
                                      np.zeros(n, bool), np.ones(n, bool), reference=np.ones(n, bool)))
        assert len(trainer.replay) == n
        assert (trainer.references is None) == (weight == 0)
        trainer.train(300)
        moved[weight] = np.abs(np.array([trainer.agent.act(o) for o in obs[:8]]) - target).mean(axis=0)
    assert (moved[3.0] < 0.3 * moved[0.0]).all() and moved[3.0][0] < 0.05, moved
    save_checkpoint(tmp_path / "c.pt", trainer.agent, trainer.replay, references=trainer.references)
    back = Trainer(trainer.config, load_checkpoint(tmp_path / "c.pt"))
    np.testing.assert_array_equal(back.references.column("action"), trainer.references.column("action"))


def test_race_pulls_toward_the_raceline_and_its_baseline_does_not():
    race, baseline = TrainConfig.from_recipe("race"), TrainConfig.from_recipe("race", baseline=True)
    assert race.actor.reference_labels and race.td3.reference_weight > 0 and race.actor.reference_margin > 0
    assert race.actor.reference_faster > 0 and race.actor.reference_speed_margin > 0      # faster than the profile
    assert 0 < race.actor.reference_slower * race.actor.reference_step <= 0.05 + 1e-9    # 10 % under cost f1_gbr
    assert not baseline.actor.reference_labels and baseline.td3.reference_weight == 0
