"""The actor: what runs on the car each 10 Hz step (numpy only, no learner imports).

    sensors -> observation -> policy + exploration noise -> supervisor -> steering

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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from shared.messages import Transition as WireTransition
from shared.policy import NumpyPolicy, PolicyWeights
from shared.recipes import recipe
from vehicle.platform import Sensors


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
    random_steps: int = 0               # uniform random actions for the first steps (TD3 warm-up)
    intervention_reward: float = -1.0
    crash_reward: float = -1.0
    lap_reward: float = 0.0             # supervised default; the baseline uses +1
    progress_reward: bool = False       # the baseline: + progress / track length per step
    track_length: float = 0.0           # needed when progress_reward is on
    counterfactuals: int = 0            # extra candidate actions the supervisor checks per step
    counterfactual_spread: float = 0.0  # > 0: half the candidates ~ N(agent's action, spread x range)
    safe_labels: bool = False           # also label the candidates the supervisor accepts (value 0)
    label_margin: float = 0.0           # > 0 (rad): an accepted candidate is labelled 0 only if the
                                        # supervisor also accepts it shifted by +-label_margin
    label_heading_noise: float = 0.0    # > 0 (rad): each label is asked with the car's heading off by
                                        # N(0, this), so a label near the edge is sometimes -1
    margin_reward: float = -1.0         # the label of an accepted candidate that fails a margin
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
    agent_action: float                 # what the policy (plus noise) wanted
    intervened: bool
    emergency: bool
    transition: Transition | None       # the previous step's, closed by these sensors
    crashed: bool = False               # the sensors report a collision: reset the platform, then call
                                        # step again (nothing to drive from a crashed state)


@dataclass
class _Pending:
    obs: np.ndarray
    action: float
    applied: float
    intervened: bool
    progress: float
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
        self.rng = np.random.default_rng(config.seed)
        self.stats = ActorStats()
        self._next_policy: NumpyPolicy | None = None
        self._pending: _Pending | None = None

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
            self._next_policy = None
            self.policy = nxt
            self.stats.policy_swaps += 1
        obs = sensors.observation()
        info = sensors.info
        crashed = bool(info.get("collision", False))
        transition = self._close(obs, info, crashed)
        if crashed:
            self.stats.crashes += 1
            self._pending = None
            return ActorStep(0.0, 0.0, False, False, transition, crashed=True)

        action = self._choose(obs)
        applied, intervened, emergency = action, False, False
        if self.supervisor is not None:
            d = self._check(sensors, action)
            applied, intervened, emergency = float(d.action), bool(d.intervened), bool(d.emergency)
            if intervened:
                self.stats.interventions += 1
                self.stats.reasons[d.reason] = self.stats.reasons.get(d.reason, 0) + 1
            self.stats.emergencies += emergency
            if self.config.counterfactuals and not emergency:
                self._counterfactuals(sensors, obs, action)
        first = self._pending is None
        self.stats.episodes += first
        self._pending = _Pending(obs, action, applied, intervened, float(info.get("progress_m", 0.0)),
                                 self.policy.version, first)
        self.stats.steps += 1
        return ActorStep(applied, action, intervened, emergency, transition)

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
        which pushes the policy to the middle of the safe interval."""
        cfg, scale = self.config, self.policy.scale
        k = cfg.counterfactuals
        near = k // 2 if cfg.counterfactual_spread > 0 else 0
        candidates = np.concatenate([action + self.rng.normal(0.0, cfg.counterfactual_spread * scale, near),
                                     self.rng.uniform(-scale, scale, k - near)])
        candidates = np.clip(candidates, -scale, scale)
        # each label asks as if the heading were a little off (heading noise), or as it is
        offsets = self.rng.normal(0.0, cfg.label_heading_noise, k) if cfg.label_heading_noise > 0 else np.zeros(k)
        rejected = ~self._accepts(sensors, candidates, offsets)
        reward = np.where(rejected, cfg.intervention_reward, 0.0)
        free = ~rejected
        if cfg.safe_labels and cfg.label_margin > 0:     # (only accepted labels are refined)
            edge = np.flatnonzero(free)[self._near_edge(sensors, candidates[free], offsets[free])]
            reward[edge], free[edge] = cfg.margin_reward, False
        if cfg.safe_labels and cfg.progress_labels > 0 and free.any():
            gain = self.supervisor.progress_gain(sensors.pose, sensors.speed, sensors.steering, candidates[free],
                                                 cfg.progress_horizon, cfg.progress_heading_margin)
            if not cfg.progress_above_pursuit:
                gain = np.minimum(gain, 0.0)
            reward[free] = cfg.progress_labels * gain / (cfg.speed * cfg.progress_horizon)
        keep = rejected if not cfg.safe_labels else np.ones_like(rejected)
        self.stats.counterfactuals += int(keep.sum())
        if self.adder is not None:
            for a, r, bad in zip(candidates[keep], reward[keep], rejected[keep]):
                self.adder(Transition(obs, float(a), float(r), obs, True, bool(bad), False,
                                      self.policy.version, counterfactual=True, applied=float("nan")))

    def _check(self, sensors: Sensors, action: float):
        return self.supervisor.check(pose=sensors.pose, speed=sensors.speed, steering=sensors.steering,
                                     action=float(action))

    def _accepts(self, sensors: Sensors, actions: np.ndarray, yaw_offsets: np.ndarray) -> np.ndarray:
        """Asked, never driven: the supervisor's state stays the driven action's."""
        return self.supervisor.accepts(sensors.pose, sensors.speed, sensors.steering, actions, yaw_offsets)

    def _near_edge(self, sensors: Sensors, actions: np.ndarray, yaw_offsets: np.ndarray) -> np.ndarray:
        """Margin labels: is each accepted action within `label_margin` of one the
        supervisor rejects (asked with the same heading)?  Such a candidate is safe but
        only just; labelling it `margin_reward` asks the critic for a margin in action
        space, so the policy keeps that far from the edge of the safe interval however
        smooth it is.  (The range's own ends are no edge: a shift past them is clipped
        back.)"""
        m, scale = self.config.label_margin, self.policy.scale
        shifted = np.clip(np.concatenate([actions - m, actions + m]), -scale, scale)
        ok = self._accepts(sensors, shifted, np.concatenate([yaw_offsets, yaw_offsets]))
        return ~(ok[:len(actions)] & ok[len(actions):])

    def _choose(self, obs: np.ndarray) -> float:
        cfg, scale = self.config, self.policy.scale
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
        reward, terminal = 0.0, False
        if p.intervened:
            reward, terminal = cfg.intervention_reward, True
        if crashed:
            reward, terminal = cfg.crash_reward, True
        elif cfg.progress_reward:
            reward += (float(info.get("progress_m", p.progress)) - p.progress) / cfg.track_length
        if lap:
            reward += cfg.lap_reward
            self.stats.laps += 1
        tr = Transition(p.obs, p.action, reward, obs, terminal, p.intervened, lap, p.policy_version,
                        first=p.first, applied=p.applied)
        self._pending = None if terminal else self._pending
        self.stats.transitions += 1
        if self.adder is not None:
            self.adder(tr)
        return tr
