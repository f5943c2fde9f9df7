"""Actor and learner in one process: the deterministic synchronous training loop.

Each step: the actor reads the simulated car's sensors, chooses (and the supervisor
checks) a steering action, the car drives one 0.1 s step; the transition goes straight
into the replay buffer; the learner makes `updates_per_step` TD3 updates and the actor
gets the new weights.  Everything is seeded (simulator noise, exploration, replay
sampling, target noise), so a run repeats exactly.

Two training modes (DESIGN.md §4):
- supervised (default): the supervisor intervenes on unsafe actions, interventions
  are the only (negative) reward, the car is never reset;
- baseline (`baseline=True`): no supervisor, progress reward, crash -> reset.
"""

from __future__ import annotations

import csv
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Callable

from learner.replay import ReplayAdder, ReplayBuffer
from learner.td3 import TD3, TD3Config, save_checkpoint
from shared.atomic import write_json
from shared.policy import NumpyPolicy, POLICY_FILE, save_policy
from shared.track import Track
from vehicle.actor import Actor, ActorConfig, ActorStep
from vehicle.recipes import ACTOR_RECIPES
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.platform import SimPlatform

LOG_EVERY = 20          # steps per row of log.csv (the paper's training curves)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 6000
    seed: int = 0
    baseline: bool = False              # conventional TD3: no supervisor, crash -> reset
    speed: float = 2.0
    random_steps: int = 0               # uniform random actions before the policy drives
    # the supervisor labels, as in vehicle.actor.ActorConfig (which says what each does)
    counterfactuals: int = 0            # candidate actions the supervisor labels per step (supervised)
    counterfactual_spread: float = 0.0  # > 0: half of them near the agent's action (std, range units)
    safe_labels: bool = False           # label the accepted candidates too (value 0: the kernel is viable)
    label_margin: float = 0.0           # rad: margin labels
    label_heading_noise: float = 0.0    # rad: each label asked with the heading off by N(0, this)
    margin_reward: float = -1.0
    progress_labels: float = 0.0        # lap-time labels (fast: 1.0)
    progress_horizon: float = 2.0
    progress_heading_margin: float = 0.0
    progress_above_pursuit: bool = True
    lap_reward: float | None = None     # None: 0 supervised, +1 baseline
    policy_every: int = 1               # steps between weight exports to the actor
    snapshot_every: int = 0             # save the policy every N steps to RUN_DIR/policies/ (0: never)
    td3: TD3Config = field(default_factory=TD3Config)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["td3"] = self.td3.to_dict()
        return d


# Training recipes: the paper's settings, and the one that spends the learner's spare
# compute and the supervisor's free labels (docs/learning.md has the ablation).  The
# actor's part (exploration, labels) is the car's table, vehicle/recipes.py.
RECIPES = {
    "paper": {"td3": {}, "train": ACTOR_RECIPES["paper"]},
    "fast": {"td3": {"updates_per_step": 4.0, "n_step": 10, "policy_average": 0.001, "smooth_spatial": 3.0,
                     "greedy_weight": 1.0},
             "train": ACTOR_RECIPES["fast"]},
}


def recipe_config(recipe: str, **changes) -> TrainConfig:
    """A TrainConfig from a recipe; `changes` (TrainConfig fields, or TD3Config fields
    under td3={...}) win over it."""
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; choose from {', '.join(RECIPES)}")
    r = RECIPES[recipe]
    td3 = TD3Config(**{**r["td3"], **changes.pop("td3", {})})
    return TrainConfig(**{**r["train"], **changes, "td3": td3})


STEP_COLUMNS = ("step", "x", "y", "agent_steering", "applied_steering", "intervened", "emergency", "crashed",
                "reward", "terminal", "lap", "policy_version", "updates")
LOG_COLUMNS = ("step", "reward", "interventions", "crashes", "laps", "episodes", "updates", "policy_version",
               "critic_loss", "actor_loss", "wall_s")


_TRAIN_FIELDS = {f.name for f in fields(TrainConfig)}


def actor_config(cfg: TrainConfig, track: Track, seed_offset: int = 2) -> ActorConfig:
    """The actor's side of a training config (rewards, exploration, supervisor labels)."""
    lap_reward = cfg.lap_reward if cfg.lap_reward is not None else (1.0 if cfg.baseline else 0.0)
    shared = {f.name: getattr(cfg, f.name) for f in fields(ActorConfig) if f.name in _TRAIN_FIELDS}
    return ActorConfig(**{**shared, "exploration_noise": cfg.td3.exploration_noise, "lap_reward": lap_reward,
                          "progress_reward": cfg.baseline, "track_length": track.length,
                          "counterfactuals": 0 if cfg.baseline else cfg.counterfactuals,
                          "seed": cfg.seed + seed_offset})


def train_inline(track: Track, config: TrainConfig = TrainConfig(), supervisor=None,
                 out_dir: str | Path | None = None,
                 on_step: Callable[[int, dict], None] | None = None) -> dict:
    """Train; returns the summary (also written to out_dir/summary.json with the policy,
    checkpoint, steps.csv and log.csv when out_dir is given)."""
    if not config.baseline and supervisor is None:
        raise ValueError("supervised training needs a supervisor (or baseline=True)")
    cfg, td3_cfg = config, config.td3.replace(seed=config.seed)
    agent = TD3(td3_cfg)
    replay = ReplayBuffer(td3_cfg.buffer_size, td3_cfg.obs_size)
    actor = Actor(agent.policy_weights(version=0), None if cfg.baseline else supervisor,
                  ReplayAdder(replay, td3_cfg.action_scale, td3_cfg.n_step, td3_cfg.gamma),
                  actor_config(cfg, track))
    platform = SimPlatform(SimCar(track, SimConfig(speed=cfg.speed)), seed=cfg.seed)
    if supervisor is not None and hasattr(supervisor, "reset"):
        supervisor.reset()

    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        steps_file = open(out / "steps.csv", "w", newline="")
        log_file = open(out / "log.csv", "w", newline="")
        steps_csv, log_csv = csv.writer(steps_file), csv.writer(log_file)
        steps_csv.writerow(STEP_COLUMNS)
        log_csv.writerow(LOG_COLUMNS)
    version, owed, window_reward = 0, 0.0, 0.0
    window = {"interventions": 0, "crashes": 0}
    last_intervention = -1
    start = time.perf_counter()
    update_time = 0.0
    try:
        for step in range(cfg.steps):
            s: ActorStep = actor.step(platform.sensors())
            if s.crashed:                       # the baseline crashed: back to the start, then act
                platform.reset()
                s = replace(actor.step(platform.sensors()), transition=s.transition, crashed=True)
            x, y, _ = platform.sensors().pose
            platform.drive(s.steering, cfg.speed)

            n_updates = 0
            if len(replay) >= td3_cfg.learning_starts:
                owed += td3_cfg.updates_per_step
                n_updates = int(owed)
                owed -= n_updates
                t0 = time.perf_counter()
                agent.update_from(replay, n_updates)
                update_time += time.perf_counter() - t0
                if n_updates and step % cfg.policy_every == 0:
                    version += 1
                    actor.set_policy(NumpyPolicy(agent.policy_weights(version)))

            tr = s.transition
            window_reward += tr.reward if tr is not None else 0.0
            window["interventions"] += s.intervened
            window["crashes"] += s.crashed
            if s.intervened:
                last_intervention = step
            if out is not None:
                steps_csv.writerow((step, f"{x:.3f}", f"{y:.3f}", f"{s.agent_action:.4f}", f"{s.steering:.4f}",
                                    int(s.intervened), int(s.emergency), int(s.crashed),
                                    "" if tr is None else f"{tr.reward:.5f}", "" if tr is None else int(tr.terminal),
                                    "" if tr is None else int(tr.lap), actor.policy_version, agent.updates))
            if out is not None and cfg.snapshot_every and (step + 1) % cfg.snapshot_every == 0:
                (out / "policies").mkdir(exist_ok=True)
                _save_policies(out / "policies", f"step_{step + 1:06d}", agent, version)
            if (step + 1) % LOG_EVERY == 0:
                row = {"step": step + 1, "reward": round(window_reward, 5), **window,
                       "laps": actor.stats.laps, "episodes": actor.stats.episodes, "updates": agent.updates,
                       "policy_version": actor.policy_version,
                       "critic_loss": round(agent.last_losses["critic"], 6),
                       "actor_loss": round(agent.last_losses["actor"], 6),
                       "wall_s": round(time.perf_counter() - start, 3)}
                if out is not None:
                    log_csv.writerow([row[c] for c in LOG_COLUMNS])
                if on_step is not None:
                    on_step(step + 1, row)
                window_reward, window = 0.0, {"interventions": 0, "crashes": 0}
    finally:
        if out is not None:
            steps_file.close()
            log_file.close()
    wall = time.perf_counter() - start

    weights = agent.policy_weights(version + 1, average=True)
    st = actor.stats
    summary = {
        "map": track.name, "mode": "baseline" if cfg.baseline else "supervised", "seed": cfg.seed,
        "steps": cfg.steps, "wall_s": round(wall, 3), "steps_per_s": round(cfg.steps / wall, 1),
        "learner_updates": agent.updates, "updates_per_s": round(agent.updates / update_time, 1) if update_time else None,
        "laps": st.laps, "interventions": st.interventions, "emergencies": st.emergencies, "crashes": st.crashes,
        "episodes": st.episodes, "transitions_stored": replay.added, "counterfactual_labels": st.counterfactuals,
        "last_intervention_step": last_intervention if last_intervention >= 0 else None,
        "intervention_free_from_step": last_intervention + 1 if last_intervention < cfg.steps - 1 else None,
        "policy_version": weights.version, "policy_sha256": weights.digest(),
        "config": cfg.to_dict(),
    }
    if out is not None:
        _save_policies(out, POLICY_FILE.removesuffix(".npz"), agent, weights.version)
        save_checkpoint(out / "checkpoint.pt", agent, replay,
                        {"train_config": cfg.to_dict(), "policy_version": weights.version, "map": track.name})
        write_json(out / "summary.json", summary)
    return summary


def _save_policies(folder: Path, stem: str, agent: TD3, version: int) -> None:
    """`stem.npz`: the trained policy (the averaged actor where one is kept), and then
    `stem_current.npz`: the actor as it was driving."""
    save_policy(folder / f"{stem}.npz", agent.policy_weights(version, average=True))
    if agent.actor_average is not None:
        save_policy(folder / f"{stem}_current.npz", agent.policy_weights(version, average=False))
