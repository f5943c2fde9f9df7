"""What the learner does with experience, with no threads and no network.

    trainer = Trainer(TD3Config.from_recipe("fast"))
    trainer.store(batch)                    # one car's ExperienceBatch, its seqs in order
    trainer.train(trainer.updates_due())    # the recipe's updates per driven transition
    weights = trainer.publish()             # the next version, for the cars

The learner node (learner/learner_node.py) and the in-process loop (learner/inline.py)
both train through it, so the same experience stores the same rows and owes the same
updates.  Each car's transitions are folded into n-step returns by a `ReplayAdder` of
its own, which never folds across a break.  The updates owed count driven transitions
(not the supervisor's labels), once replay holds `learning_starts` rows.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from learner.replay import ReplayAdder, ReplayBuffer
from learner.td3 import TD3, Checkpoint, TD3Config
from shared.messages import ExperienceBatch
from shared.policy import PolicyWeights


@dataclass
class TrainerStats:
    stored: int = 0                     # transitions in replay (driven + labelled)
    driven: int = 0                     # driven transitions (what the update-to-data ratio counts)
    lag: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100_000))
    by_car: dict = field(default_factory=dict)


class Trainer:
    def __init__(self, config: TD3Config = TD3Config(), checkpoint: Checkpoint | None = None):
        """A new learner, or the one `checkpoint` holds (its extra from `state()`)."""
        self.config = config
        self.stats = TrainerStats()
        self.adders: dict[str, ReplayAdder] = {}
        self.version = 0
        self._owed = 0.0
        if checkpoint is None:
            self.agent = TD3(config)
            self.replay = ReplayBuffer(config.buffer_size, config.obs_size, config.action_dim)
            self.references = self._references()
            return
        self.agent, self.replay = checkpoint.agent, checkpoint.replay
        self.config = checkpoint.agent.config
        self.references = checkpoint.references if checkpoint.references is not None else self._references()
        extra = checkpoint.extra
        self.version = int(extra.get("version", 0))
        self._owed = float(extra.get("owed", 0.0))
        self.stats.stored, self.stats.driven = int(extra.get("stored", 0)), int(extra.get("driven", 0))
        self.stats.by_car = dict(extra.get("by_car", {}))
        for car, state in extra.get("windows", {}).items():
            self._adder(car).load_state_dict(state)

    @property
    def updates(self) -> int:
        return self.agent.updates

    def store(self, batch: ExperienceBatch) -> None:
        """Put one car's batch into replay; its driven transitions owe updates."""
        self._adder(batch.car).add_batch(batch)
        driven = int(batch.n - batch.counterfactual.sum())
        s = self.stats
        s.stored += batch.n
        s.driven += driven
        s.by_car[batch.car] = s.by_car.get(batch.car, 0) + batch.n
        s.lag.extend((self.version - batch.policy_version[~batch.counterfactual]).tolist())
        if len(self.replay) >= self.config.learning_starts:
            self._owed += driven * self.config.updates_per_step

    def updates_due(self, limit: int | None = None) -> int:
        """The updates owed (at most `limit`), taken off the debt."""
        n = int(self._owed) if limit is None else min(int(self._owed), limit)
        self._owed -= n
        return n

    def train(self, n: int) -> int:
        """Make `n` TD3 updates (none before replay holds `learning_starts` rows)."""
        if n <= 0 or len(self.replay) < self.config.learning_starts:
            return 0
        self.agent.update_from(self.replay, n, self.references)
        return n

    def publish(self, above: int = -1) -> PolicyWeights:
        """The current actor as the next version, numbered above `above` too (what a car
        reports running: a restarted learner's weights must be newer)."""
        self.version = max(self.version, above) + 1
        return self.agent.policy_weights(self.version)

    def state(self) -> dict:
        """What a checkpoint holds beside the networks and replay (`Trainer(checkpoint=)`)."""
        s = self.stats
        return {"version": self.version, "owed": self._owed, "stored": s.stored, "driven": s.driven,
                "by_car": dict(s.by_car), "windows": {car: a.state_dict() for car, a in self.adders.items()}}

    def lag_p50(self) -> float:
        return float(np.percentile(self.stats.lag, 50)) if self.stats.lag else 0.0

    def _references(self) -> ReplayBuffer | None:
        """Where the reference transitions are kept apart too, for the pull toward them
        (TD3Config.reference_weight; None: not pulled, not kept)."""
        cfg = self.config
        return ReplayBuffer(cfg.buffer_size, cfg.obs_size, cfg.action_dim) if cfg.reference_weight > 0 else None

    def _adder(self, car: str) -> ReplayAdder:
        if car not in self.adders:
            cfg = self.config
            self.adders[car] = ReplayAdder(self.replay, cfg.action_range, cfg.n_step, cfg.gamma, self.references)
        return self.adders[car]
