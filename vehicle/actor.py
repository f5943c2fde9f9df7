"""The actor: what runs on the car each 10 Hz step (numpy only, no learner imports).

    sensors -> observation -> policy + exploration noise -> supervisor -> steering (, speed)

A steering policy's action is a steering angle and the car holds `speed`; a racing
policy's (shared/policy.py) is (steering, speed target), checked by a racing supervisor
that governs both.

`Actor.step(sensors)` also closes the previous step's transition, now that its outcome
is known, and hands it to an *adder* (the actor loop's seam, vehicle/actor_loop.py):
the experience sender over Zenoh, the learner's store in one process.  Each transition
says whether it starts an episode (`first`), so the learner's n-step returns never
reach back across a start, an intervention, a reset or a hold.  New weights arrive
through `set_policy` (from any thread) and are swapped in at the start of the next step.

Rewards (docs/design.md §4):
- supervised (the paper's method): 0 per step; when the supervisor intervenes the
  transition stores the agent's *rejected* action with -1 and is terminal.  The car is
  not reset: the supervisor's action is applied, driving goes on and a new episode
  starts.  Optionally +lap_reward per lap.
- conventional (the baseline, no supervisor): progress / track length per step,
  +1 per lap, -1 and terminal on a crash, after which the platform is reset.
- racing (`progress_per_m` > 0, either mode): + progress x progress_per_m per step, so a
  faster safe line is worth more; interventions and crashes as above.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from shared.messages import Transition as WireTransition
from shared.policy import NumpyPolicy, PolicyWeights
from shared.recipes import recipe
from vehicle.platform import Sensors
from vehicle.predicted_labels import PredictedTransitions


@dataclass(frozen=True)
class Transition(WireTransition):
    """One step of experience: the wire's fields (obs, the agent's action in rad also when
    the supervisor replaced it, reward, next_obs, terminal, intervened, lap,
    policy_version, counterfactual: a supervisor label, a candidate action asked about and
    never driven, see Actor._counterfactuals) and what only the car knows."""

    applied: float = 0.0            # the steering that was driven (the supervisor's, after an intervention;
                                    # NaN for a supervisor label, never driven)


@dataclass(frozen=True)
class ActorConfig:
    speed: float = 2.0                  # m/s commanded
    exploration_noise: float = 0.1      # Gaussian std, in units of the action range
    speed_noise: float | None = None    # racing: the speed's own (None: exploration_noise)
    random_steps: int = 0               # uniform random actions for the first steps (TD3 warm-up)
    intervention_reward: float = -1.0
    crash_reward: float = -1.0
    lap_reward: float = 0.0             # supervised default; the baseline uses +1
    progress_reward: bool = False       # the baseline: + progress / track length per step
    progress_per_m: float = 0.0         # > 0 (racing): + this x (progress - progress_floor_m) per step
    progress_floor_m: float = 0.0       # racing: the progress per step that is worth nothing (the slowest
                                        # speed's: then surviving slowly is worth no more than an intervention
                                        # costs, and only speed has value)
    track_length: float = 0.0           # needed when progress_reward is on
    counterfactuals: int = 0            # extra candidate actions the supervisor checks per step
    counterfactual_spread: float = 0.0  # > 0: half the candidates ~ N(agent's action, spread x range)
    safe_labels: bool = False           # also label the candidates the supervisor accepts (value 0)
    label_margin: float = 0.0           # > 0 (rad): an accepted candidate is labelled 0 only if the
                                        # supervisor also accepts it shifted by +-label_margin
    label_heading_noise: float = 0.0    # > 0 (rad): each label is asked with the car's heading off by
                                        # N(0, this), so a label near the edge is sometimes -1
    margin_reward: float = -1.0         # the label of an accepted candidate that fails a margin
    label_speed_margin: float = 0.0     # racing, with label_margin: also a margin (m/s) to a faster speed
    supervisor_transitions: bool = False  # after an intervention also store the supervisor's action with the
                                          # driven outcome (reward, next observation), beside the agent's -1
    predicted_labels: bool = False      # racing: each accepted candidate becomes a transition to the state the
                                        # supervisor's model predicts (vehicle/predicted_labels.py)
    reference_labels: bool = False      # racing, with predicted_labels: also ask about the raceline's own action
                                        # (Supervisor.reference); let through, its predicted transition is
                                        # flagged `reference`, an action the learner pulls its actor toward
    reference_margin: float = 0.0       # rad: ... and flagged only if also let through with the heading this far
                                        # off either way (no pull where the raceline skims the supervisor's edge)
    reference_faster: int = 0           # ... and at this many faster and slower speeds on the raceline's steering,
    reference_slower: int = 0           # each reference_step x the profile's speed from the last (within the
    reference_step: float = 0.05        # policy's range): the fastest let through, less reference_speed_margin
    reference_speed_margin: float = 0.0  # (m/s; none at the top speed), is the one flagged, and under the profile's
                                         # speed only where nothing at or over it is let through
    progress_labels: float = 0.0        # > 0: the other accepted candidates are labelled this x the model's
                                        # progress over pure pursuit's action / (speed x progress_horizon)
    progress_horizon: float = 2.0       # s: how far ahead that progress is predicted
    progress_heading_margin: float = 0.0  # rad: the progress counts while the car would stay in the kernel
                                          # with its heading this far off
    progress_above_pursuit: bool = True   # False: a gain over pure pursuit counts as 0 (shortfalls only)
    seed: int | None = None

    @classmethod
    def from_recipe(cls, name: str, **changes) -> "ActorConfig":
        """The actor's half of a recipe (shared/recipes.py); `changes` win over it."""
        return cls(**{**recipe(name).actor, **changes})


@dataclass(frozen=True)
class ActorStep:
    """What one call of `Actor.step` decided."""

    steering: float                     # command this to the platform
    agent_action: float | np.ndarray    # what the policy (plus noise) wanted (racing: steering, speed)
    intervened: bool
    emergency: bool
    transition: Transition | None       # the previous step's, closed by these sensors
    crashed: bool = False               # the sensors report a collision: reset the platform, then call
                                        # step again (nothing to drive from a crashed state)
    speed: float = 0.0                  # and this speed (m/s): the config's, or the racing decision's


@dataclass
class _Pending:
    obs: np.ndarray
    action: float | np.ndarray
    applied: float
    intervened: bool
    progress: float
    applied_action: float | np.ndarray      # what was driven, as an action (racing: steering, speed)
    policy_version: int
    first: bool                     # the first step of an episode


@dataclass
class ActorStats:
    steps: int = 0
    interventions: int = 0
    emergencies: int = 0
    crashes: int = 0
    laps: int = 0
    episodes: int = 0
    transitions: int = 0
    counterfactuals: int = 0
    policy_swaps: int = 0
    reasons: dict = field(default_factory=dict)


class Actor:
    """Chooses steering from sensors; closes and emits transitions through `adder`."""

    def __init__(self, policy: NumpyPolicy | PolicyWeights, supervisor=None,
                 adder: Callable[[Transition], None] | None = None, config: ActorConfig = ActorConfig()):
        self.policy = policy if isinstance(policy, NumpyPolicy) else NumpyPolicy(policy)
        self.supervisor, self.adder, self.config = supervisor, adder, config
        if config.progress_reward and config.track_length <= 0:
            raise ValueError("progress_reward needs the track length")
        if supervisor is not None and bool(getattr(supervisor, "racing", False)) != self.policy.racing:
            raise ValueError("a racing policy (steering and speed) needs a racing kernel's supervisor, and a "
                             "steering policy a fixed-speed one")
        if self.policy.racing and config.safe_labels:
            raise ValueError("safe labels (value 0) are for a steering policy; a racing one's accepted actions "
                             "are worth their progress, so only rejected ones are labelled")
        self.rng = np.random.default_rng(config.seed)
        self.stats = ActorStats()
        self._next_policy: NumpyPolicy | None = None
        self._pending: _Pending | None = None
        self._predictor = (PredictedTransitions(supervisor.track)
                           if supervisor is not None and self.policy.racing and config.predicted_labels else None)

    # ----------------------------------------------------------------- policy
    def set_policy(self, policy: NumpyPolicy | PolicyWeights) -> None:
        """Install new weights before the next step.  Safe to call from another thread:
        a single reference assignment, read once per step by the control loop."""
        self._next_policy = policy if isinstance(policy, NumpyPolicy) else NumpyPolicy(policy)

    @property
    def policy_version(self) -> int:
        return self.policy.version

    # ------------------------------------------------------------------- step
    def step(self, sensors: Sensors) -> ActorStep:
        nxt = self._next_policy
        if nxt is not None:
            self._next_policy, self.policy = None, nxt
            self.stats.policy_swaps += 1
        obs = self.policy.observation(sensors)
        info = sensors.info
        crashed = bool(info.get("collision", False))
        transition = self._close(obs, info, crashed)
        if crashed:
            self.stats.crashes += 1
            self._pending = None
            return ActorStep(0.0, 0.0, False, False, transition, crashed=True, speed=self.config.speed)

        action = self._choose(obs)
        applied, speed = (float(action[0]), float(action[1])) if self.policy.racing else (action, self.config.speed)
        intervened = emergency = False
        if self.supervisor is not None:
            d = self._check(sensors, action)
            applied, intervened, emergency = float(d.action), bool(d.intervened), bool(d.emergency)
            speed = float(d.speed) if self.policy.racing else speed
            if intervened:
                self.stats.interventions += 1
                self.stats.reasons[d.reason] = self.stats.reasons.get(d.reason, 0) + 1
            self.stats.emergencies += emergency
            if self.config.counterfactuals and not emergency:
                self._counterfactuals(sensors, obs, action)
        first = self._pending is None
        self.stats.episodes += first
        self._pending = _Pending(obs, action, applied, intervened, float(info.get("progress_m", 0.0)),
                                 np.array([applied, speed]) if self.policy.racing else applied,
                                 self.policy.version, first)
        self.stats.steps += 1
        return ActorStep(applied, action, intervened, emergency, transition, speed=speed)

    def warm_up(self, sensors: Sensors) -> None:
        """Run once what a step runs, the supervisor's labels included, and forget it: the
        supervisor, the exploration noise and the counts are as they were, nothing is added."""
        obs = self.policy.observation(sensors)
        action = self.policy.act(obs)
        sup = self.supervisor
        if sup is None:
            return
        self._check(sensors, action)
        if self.config.counterfactuals:
            rng, stats, adder = self.rng.bit_generator.state, replace(self.stats), self.adder
            self.adder = None
            try:
                self._counterfactuals(sensors, obs, action)
            finally:
                self.rng.bit_generator.state, self.stats, self.adder = rng, stats, adder
        if hasattr(sup, "reset"):
            sup.reset()

    def end_episode(self) -> None:
        """Forget the open step (the platform held or reset the car): the next transition
        starts a new episode (`first`), so no n-step return reaches back across the break."""
        self._pending = None

    # -------------------------------------------------------------- internals
    def _counterfactuals(self, sensors: Sensors, obs: np.ndarray, action: float) -> None:
        """Labels the supervisor gives for free.  Under the supervised reward, taking an
        action the supervisor rejects *is* reward -1 and the end of the episode, whatever
        happens next; so every rejected candidate is an exact terminal transition (its
        next observation is never used).  Candidates drawn over the whole range teach the
        critic where the safe actions end, from states the car actually visited; those
        drawn near the agent's own action tell it when that action is only just safe,
        which pushes the policy to the middle of the safe interval.  With reference labels
        the last candidates are the raceline's own action (`Supervisor.reference`) and its
        steering at other speeds, one of them a predicted transition flagged `reference`."""
        cfg = self.config
        k = cfg.counterfactuals
        candidates = self._candidates(action, k)
        predicted = self.policy.racing and cfg.predicted_labels
        ref = self.supervisor.reference(sensors.pose, sensors.speed) if predicted and cfg.reference_labels else None
        if ref is not None:             # the last candidates
            refs = self._references(*ref)
            candidates, k = np.concatenate([candidates, refs]), k + len(refs)
        # each label asks as if the heading were a little off (heading noise), or as it is
        offsets = self.rng.normal(0.0, cfg.label_heading_noise, k) if cfg.label_heading_noise > 0 else np.zeros(k)
        if predicted:
            ok, states = self.supervisor.predict(sensors.pose, sensors.speed, sensors.steering, candidates, offsets)
            rejected = ~ok
        else:
            rejected = ~self._accepts(sensors, candidates, offsets)
        reward = np.where(rejected, cfg.intervention_reward, 0.0)
        free = ~rejected
        racing = self.policy.racing
        if (cfg.safe_labels or racing) and cfg.label_margin > 0:     # (only accepted labels are refined)
            edge = np.flatnonzero(free)[self._near_edge(sensors, candidates[free], offsets[free])]
            reward[edge], free[edge] = cfg.margin_reward, False
        if cfg.safe_labels and cfg.progress_labels > 0 and free.any():
            gain = self.supervisor.progress_gain(sensors.pose, sensors.speed, sensors.steering, candidates[free],
                                                 cfg.progress_horizon, cfg.progress_heading_margin)
            if not cfg.progress_above_pursuit:
                gain = np.minimum(gain, 0.0)
            reward[free] = cfg.progress_labels * gain / (cfg.speed * cfg.progress_horizon)
        # racing: the rejected and the margin labels (the others' value is their progress, unknown here)
        keep = np.ones_like(rejected) if cfg.safe_labels else rejected | (reward < 0)
        self.stats.counterfactuals += int(keep.sum())
        if self.adder is not None:
            for a, r, bad in zip(candidates[keep], reward[keep], rejected[keep]):
                self.adder(Transition(obs, a if racing else float(a), float(r), obs, True, bool(bad), False,
                                      self.policy.version, counterfactual=True, applied=float("nan")))
        if predicted and free.any():
            reference = np.zeros(k, dtype=bool)
            if ref is not None:
                j = self._flagged_reference(sensors, refs, free[k - len(refs):], ref[1])
                if j >= 0:
                    reference[k - len(refs) + j] = True
            self._predicted(sensors, obs, candidates[free], states[free], reference[free])

    def _references(self, steer: float, speed: float) -> np.ndarray:
        """The raceline's own action from here (`Supervisor.reference`: steering, the
        profile's speed), and its steering at `reference_slower` slower and
        `reference_faster` faster speeds: rows, slowest first, none twice, the others
        within the policy's speed range.  The profile is a lap the supervisor mostly lets
        through, not the fastest one: it corners at 4.45 m/s^2 where the tyres give 10.3,
        and where the kernel holds more the supervisor lets more through (docs/racing.md)."""
        cfg = self.config
        lo, hi = self.policy.range.speeds
        k = np.arange(-cfg.reference_slower, cfg.reference_faster + 1)
        others = np.clip(speed * (1.0 + cfg.reference_step * k[k != 0]), lo, hi)
        speeds = np.unique(np.append(others, speed))
        return np.stack([np.full(len(speeds), steer), speeds], axis=1)

    def _flagged_reference(self, sensors: Sensors, refs: np.ndarray, free: np.ndarray, profile: float) -> int:
        """Which of `refs` (slowest first) to pull toward, or -1.  Of those let through
        (`free`), and also with the heading `reference_margin` off either way: the fastest
        less `reference_speed_margin` (the slowest, if none is that much slower; the top
        speed needs no margin), and slower than the `profile`'s speed only where nothing
        at or over it is let through.  A policy copies the raceline's steering from its
        beams with an error, and its speed too: where the raceline passes a wall close, or
        at the fastest the supervisor allows, that error is a crash once the supervisor is
        gone."""
        cfg = self.config
        ok = np.flatnonzero(free)
        m = cfg.reference_margin
        if m > 0 and ok.size:
            both = self._accepts(sensors, np.repeat(refs[ok], 2, axis=0), np.tile([-m, m], ok.size))
            ok = ok[both.reshape(-1, 2).all(axis=1)]
        if ok.size == 0:
            return -1
        speeds = refs[ok, 1]
        if speeds[-1] >= self.policy.range.speeds[1]:
            return int(ok[-1])
        under = ok[speeds <= speeds[-1] - cfg.reference_speed_margin]
        j = under[-1] if under.size else ok[0]
        if refs[j, 1] < profile and speeds[-1] >= profile:
            j = ok[speeds >= profile][0]
        return int(j)

    def _predicted(self, sensors: Sensors, obs: np.ndarray, actions: np.ndarray, states: np.ndarray,
                   reference: np.ndarray) -> None:
        """Accepted racing candidates as transitions to their predicted next states (the
        reference row `_flagged_reference` picks flagged `reference`)."""
        cfg = self.config
        r = self.policy.range
        nxt = self._predictor.observations(states, r.speeds[1], r.scale)
        reward = (self._predictor.progress(sensors.pose, states) - cfg.progress_floor_m) * cfg.progress_per_m
        self.stats.counterfactuals += len(actions)
        if self.adder is not None:
            for a, rw, o, is_ref in zip(actions, reward, nxt, reference):
                self.adder(Transition(obs, a, float(rw), o, False, False, False, self.policy.version,
                                      counterfactual=True, reference=bool(is_ref), applied=float("nan")))

    def _candidates(self, action, k: int) -> np.ndarray:
        """k actions to ask the supervisor about: half near the agent's (with a spread),
        the rest uniform over the range; a racing policy's are (steering, speed) rows,
        drawn in units of each action's range."""
        cfg = self.config
        near = k // 2 if cfg.counterfactual_spread > 0 else 0
        if self.policy.racing:
            r = self.policy.range
            u = np.concatenate([r.to_unit(action) + self.rng.normal(0.0, cfg.counterfactual_spread, (near, 2)),
                                self.rng.uniform(-1.0, 1.0, (k - near, 2))])
            return r.to_car(np.clip(u, -1.0, 1.0))
        scale = self.policy.scale
        candidates = np.concatenate([action + self.rng.normal(0.0, cfg.counterfactual_spread * scale, near),
                                     self.rng.uniform(-scale, scale, k - near)])
        return np.clip(candidates, -scale, scale)

    def _check(self, sensors: Sensors, action):
        return self.supervisor.check(pose=sensors.pose, speed=sensors.speed, steering=sensors.steering,
                                     action=action if self.policy.racing else float(action),
                                     yaw_rate=sensors.yaw_rate)

    def _accepts(self, sensors: Sensors, actions: np.ndarray, yaw_offsets: np.ndarray) -> np.ndarray:
        """Asked, never driven: the supervisor's state stays the driven action's."""
        return self.supervisor.accepts(sensors.pose, sensors.speed, sensors.steering, actions, yaw_offsets)

    def _near_edge(self, sensors: Sensors, actions: np.ndarray, yaw_offsets: np.ndarray) -> np.ndarray:
        """Margin labels: is each accepted action within `label_margin` of one the
        supervisor rejects (asked with the same heading)?  Such a candidate is safe but
        only just; labelling it `margin_reward` asks the critic for a margin in action
        space, so the policy keeps that far from the edge of the safe interval however
        smooth it is.  (The range's own ends are no edge: a shift past them is clipped
        back.)  A racing action is shifted in steering either way, and by
        `label_speed_margin` to a faster speed."""
        cfg, n, scale = self.config, len(actions), self.policy.scale
        if self.policy.racing:
            hi = self.policy.range.speeds[1]
            shifts = [(-cfg.label_margin, 0.0), (cfg.label_margin, 0.0), (0.0, cfg.label_speed_margin)]
            shifted = np.concatenate([actions + d for d in shifts])
            shifted[:, 0] = np.clip(shifted[:, 0], -scale, scale)
            shifted[:, 1] = np.minimum(shifted[:, 1], hi)
        else:
            shifts = [-cfg.label_margin, cfg.label_margin]
            shifted = np.clip(np.concatenate([actions + d for d in shifts]), -scale, scale)
        ok = self._accepts(sensors, shifted, np.tile(yaw_offsets, len(shifts))).reshape(len(shifts), n)
        return ~ok.all(axis=0)

    def _choose(self, obs: np.ndarray):
        cfg, scale = self.config, self.policy.scale
        if self.policy.racing:          # noise in units of each action's range
            r = self.policy.range
            if self.stats.steps < cfg.random_steps:
                return r.to_car(self.rng.uniform(-1.0, 1.0, 2))
            u = r.to_unit(self.policy.act(obs))
            speed_noise = cfg.exploration_noise if cfg.speed_noise is None else cfg.speed_noise
            noise = np.array([cfg.exploration_noise, speed_noise])
            if noise.any():
                u += self.rng.normal(0.0, noise)
            return r.to_car(np.clip(u, -1.0, 1.0))
        if self.stats.steps < cfg.random_steps:
            return float(self.rng.uniform(-scale, scale))
        a = self.policy.act(obs)
        if cfg.exploration_noise > 0:
            a += float(self.rng.normal(0.0, cfg.exploration_noise * scale))
        return float(min(scale, max(-scale, a)))

    def _close(self, obs: np.ndarray, info: dict, crashed: bool) -> Transition | None:
        """The pending step's transition, now that its outcome is in these sensors."""
        p, cfg = self._pending, self.config
        if p is None:
            return None
        lap = bool(info.get("lap_completed", False))
        driven, done = 0.0, crashed                  # the outcome of what was driven
        if crashed:
            driven = cfg.crash_reward
        elif cfg.progress_reward or cfg.progress_per_m > 0:
            gain = float(info.get("progress_m", p.progress)) - p.progress
            driven = gain / cfg.track_length if cfg.progress_reward else (gain - cfg.progress_floor_m) * cfg.progress_per_m
        if lap:
            driven += cfg.lap_reward
            self.stats.laps += 1
        # the agent's own action: after an intervention, -1 and the end of the episode
        reward, terminal = (cfg.intervention_reward + (cfg.lap_reward if lap else 0.0), True) \
            if p.intervened and not crashed else (driven, done)
        tr = Transition(p.obs, p.action, reward, obs, terminal, p.intervened, lap, p.policy_version,
                        first=p.first, applied=p.applied)
        self._pending = None if terminal else self._pending
        self.stats.transitions += 1
        if self.adder is not None:
            self.adder(tr)
            if p.intervened and cfg.supervisor_transitions:
                # what the supervisor drove instead, and its outcome: experience of an action the agent did
                # not pick (so a label, outside the n-step windows), of a state where its own was unsafe
                self.adder(Transition(p.obs, p.applied_action, driven, obs, done, False, lap, p.policy_version,
                                      counterfactual=True, applied=p.applied))
                self.stats.counterfactuals += 1
        return tr
