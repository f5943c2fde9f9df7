"""A training run's settings, composed: the actor's (what the car does each step), the
learner's (TD3) and the run's own, all from one recipe (shared/recipes.py).

    config = TrainConfig.from_recipe("fast", steps=3000, seed=0, actor={"speed": 2.0})

The in-process loop (learner/inline.py) and the distributed run (learner/distributed.py)
take the same TrainConfig; `viable train` maps its flags onto it in one place.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from learner.td3 import TD3Config
from shared.errors import InputError
from shared.track import Track
from vehicle.actor import ActorConfig

# What the conventional baseline changes in the actor: no supervisor labels, the
# progress reward and +1 a lap (docs/design.md §4).
BASELINE_ACTOR = {"counterfactuals": 0, "progress_reward": True, "lap_reward": 1.0}
# and a racing one: no labels (nor the raceline's action to pull toward); the racing recipe's progress
# reward already values time.  Its
# learner keeps the 10-step returns it was measured with (docs/racing.md): `race` went to one
# step for its predicted transitions, and the baseline has none.
BASELINE_RACING_ACTOR = {"counterfactuals": 0, "reference_labels": False}
BASELINE_RACING_TD3 = {"n_step": 10, "reference_weight": 0.0}


@dataclass(frozen=True)
class TrainConfig:
    recipe: str = "paper"               # what the actor and TD3 were made from (the defaults: the paper's)
    steps: int = 3000                   # agent steps (0.1 s each), per car
    seed: int = 0                       # seeds the whole run, TD3 included
    baseline: bool = False              # conventional TD3: no supervisor, progress reward, crash -> reset
    actor: ActorConfig = field(default_factory=ActorConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    eval_laps: int = 0                  # laps driven without the supervisor at the end (0: skip)
    policy_every: int = 1               # in one process: steps between weight exports to the actor
    snapshot_every: int = 0             # in one process: save the policy every N steps to RUN_DIR/policies/

    def __post_init__(self):
        if self.td3.seed != self.seed:
            object.__setattr__(self, "td3", replace(self.td3, seed=self.seed))

    @classmethod
    def from_recipe(cls, recipe: str = "fast", *, baseline: bool = False, actor: dict | None = None,
                    td3: dict | None = None, **run) -> "TrainConfig":
        """The recipe's actor and TD3 settings with `actor` / `td3` changes over them (the
        baseline's changes first), and the run's own fields."""
        t = TD3Config.from_recipe(recipe, **(td3 or {}))
        if baseline and t.action_dim > 1:       # (the caller's `td3` still wins)
            t = replace(t, **{k: v for k, v in BASELINE_RACING_TD3.items() if k not in (td3 or {})})
        base = (BASELINE_RACING_ACTOR if t.action_dim > 1 else BASELINE_ACTOR) if baseline else {}
        a = ActorConfig.from_recipe(recipe, **{**base, **(actor or {})})
        return cls(recipe=recipe, baseline=baseline, actor=a, td3=t, **run)

    @property
    def racing(self) -> bool:
        """The policy picks speed as well as steering (under a racing kernel)."""
        return self.td3.action_dim > 1

    def over_speeds(self, speed_range: tuple[float, float]) -> "TrainConfig":
        """This run under a kernel holding `speed_range` (m/s): a racing policy's speed range
        is the kernel's (a steering run is unchanged)."""
        if not self.racing or tuple(self.td3.speeds) == tuple(speed_range):
            return self
        return replace(self, td3=replace(self.td3, speeds=tuple(float(v) for v in speed_range)))

    def actor_for(self, track: Track, car: int = 0) -> ActorConfig:
        """Car `car`'s actor settings on `track` (each car explores with its own seed)."""
        return replace(self.actor, track_length=track.length, seed=self.seed + 2 + 1000 * car)

    def to_dict(self) -> dict:
        return {**asdict(self), "td3": self.td3.to_dict()}

    def same_run(self, other: dict) -> list[str]:
        """The settings in which `other` (a `to_dict()`, e.g. from a checkpoint) differs from
        this run's, as "field: theirs, not ours", but for how long it runs: a resumed run
        must train as it began."""
        def leaves(d: dict, prefix: str = "") -> dict:
            out = {}
            for k, v in d.items():
                out.update(leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
            return out

        # a setting added since `other` was written holds its default there
        mine, theirs = leaves(self.to_dict()), {**leaves(TrainConfig().to_dict()), **leaves(other)}
        skip = {"steps", "eval_laps", "td3.seed"}          # td3.seed follows seed
        keys = sorted(set(mine) | set(theirs), key=lambda k: ("." in k, k))     # the run's own fields first
        return [f"{k}: {theirs.get(k)!r}, not {mine.get(k)!r}" for k in keys
                if k not in skip and mine.get(k) != theirs.get(k)]

    def resumes(self, other: dict, run_dir) -> None:
        """An InputError naming `run_dir` unless `other` (the settings it holds) trains as this run."""
        differ = self.same_run(other)
        if differ:
            raise InputError(run_dir, f"holds a run with other settings ({', '.join(differ)}); give the same ones "
                                      f"to resume it, or another --out")
