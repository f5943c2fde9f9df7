"""Actor and learner in one process: the one actor loop with in-process seams.

    train_inline(track, TrainConfig.from_recipe("fast", steps=3000), supervisor, "runs/m")

The car's loop (`vehicle.actor_loop.run_actor`) drives the simulated car unpaced; after
each step its transitions go to the `Trainer` as one batch (`InProcessLink`: what the
experience sender would send), the trainer makes the updates they owe, and the new
weights wait in a `LatestPolicy` for the next step.  Everything is seeded, so a run
repeats exactly and stores what the same loop over Zenoh would, row for row.

Supervised, interventions are the only (negative) reward and the car is never reset;
the baseline (`baseline=True`) has no supervisor, a progress reward, and a reset after
a crash.  A run stopped early (`stop`: Ctrl-C, SIGTERM) saves what it learned;
`train_inline` on the same RUN_DIR resumes it: the learner exactly as it was, the car
from the start line.
"""

from __future__ import annotations

import csv
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from learner.config import TrainConfig
from learner.evaluate import evaluate_run
from learner.td3 import TD3, load_checkpoint, save_checkpoint
from learner.trainer import Trainer
from shared.atomic import write_json
from shared.errors import InputError
from shared.messages import ExperienceBatch
from shared.policy import NumpyPolicy, POLICY_FILE, save_policy
from shared.track import Track
from vehicle.actor import Actor, ActorStats, ActorStep
from vehicle.actor_loop import LatestPolicy, LoopConfig, run_actor
from vehicle.platform import Sensors
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.platform import SimPlatform

LOG_EVERY = 20          # steps per row of log.csv (the paper's training curves)
CAR, STREAM = "car0", "0" * 16      # the in-process car and its one stream of seqs

STEP_COLUMNS = ("step", "x", "y", "agent_steering", "applied_steering", "intervened", "emergency", "crashed",
                "reward", "terminal", "lap", "policy_version", "updates", "agent_speed", "speed")
LOG_COLUMNS = ("step", "reward", "interventions", "crashes", "laps", "episodes", "updates", "policy_version",
               "critic_loss", "actor_loss", "wall_s")


class InProcessLink:
    """The in-process experience seam: the actor's adder collects a step's transitions,
    `flush` numbers them as the experience sender would (seqs of one stream) and hands
    them over as one batch, through `transport` (default: as they are)."""

    def __init__(self, deliver: Callable[[ExperienceBatch], None],
                 transport: Callable[[ExperienceBatch], ExperienceBatch] | None = None, seq: int = 0):
        self.deliver, self.transport, self.seq = deliver, transport, seq
        self._step: list = []

    def add(self, transition) -> None:
        self._step.append(transition)

    def flush(self) -> None:
        if not self._step:
            return
        batch = ExperienceBatch.from_transitions(CAR, STREAM, self.seq, self._step)
        self.seq += len(self._step)
        self._step = []
        self.deliver(self.transport(batch) if self.transport is not None else batch)


def train_inline(track: Track, config: TrainConfig, supervisor, out_dir: str | Path,
                 on_step: Callable[[int, dict], None] | None = None, stop: threading.Event | None = None,
                 on_lap: Callable | None = None,
                 transport: Callable[[ExperienceBatch], ExperienceBatch] | None = None) -> dict:
    """Train (or resume the run `out_dir` holds), then drive `config.eval_laps` laps
    without the supervisor (`on_lap` hears each); returns the summary, also written to
    out_dir/summary.json with the policy, checkpoint, steps.csv and log.csv.  `on_step`
    gets every LOG_EVERY-th step's log row; `stop` ends the run early, saved to resume."""
    cfg, out = config, Path(out_dir)
    if not cfg.baseline and supervisor is None:
        raise ValueError("supervised training needs a supervisor (or baseline=True)")
    ckpt = _resumable(out, cfg)
    extra = ckpt.extra if ckpt is not None else {}
    trainer = Trainer(cfg.td3, ckpt)
    done = int(extra.get("step", 0))
    actor = Actor(trainer.agent.policy_weights(trainer.version), None if cfg.baseline else supervisor, None,
                  cfg.actor_for(track))
    if ckpt is not None:
        actor.stats = ActorStats(**extra["actor_stats"])
        actor.rng.bit_generator.state = extra["actor_rng"]
    platform = SimPlatform(SimCar(track, SimConfig(speed=cfg.actor.speed)), seed=cfg.seed + done)
    if supervisor is not None and hasattr(supervisor, "reset"):
        supervisor.reset()
    link = InProcessLink(trainer.store, transport, seq=int(extra.get("seq", 0)))
    policies = LatestPolicy()
    out.mkdir(parents=True, exist_ok=True)
    steps_file, steps_csv = _csv_writer(out / "steps.csv", STEP_COLUMNS, resume=ckpt is not None)
    log_file, log_csv = _csv_writer(out / "log.csv", LOG_COLUMNS, resume=ckpt is not None)
    window = {"reward": 0.0, "interventions": 0, "crashes": 0}
    last_intervention = extra.get("last_intervention", -1)
    start = time.perf_counter()
    update_time = 0.0

    def after_step(n: int, s: ActorStep, sensors: Sensors) -> None:
        nonlocal update_time, last_intervention
        step = done + n - 1                     # 0-based, over every session of the run
        link.flush()
        t0 = time.perf_counter()
        updates = trainer.train(trainer.updates_due())
        update_time += time.perf_counter() - t0
        if updates and step % cfg.policy_every == 0:
            policies.put(NumpyPolicy(trainer.publish()))
        tr = s.transition
        window["reward"] += tr.reward if tr is not None else 0.0
        window["interventions"] += s.intervened
        window["crashes"] += s.crashed
        if s.intervened:
            last_intervention = step
        x, y, _ = sensors.pose
        agent = np.atleast_1d(s.agent_action)
        steps_csv.writerow((step, f"{x:.3f}", f"{y:.3f}", f"{agent[0]:.4f}", f"{s.steering:.4f}", int(s.intervened),
                            int(s.emergency), int(s.crashed), "" if tr is None else f"{tr.reward:.5f}",
                            "" if tr is None else int(tr.terminal), "" if tr is None else int(tr.lap),
                            actor.policy_version, trainer.updates, f"{agent[1]:.3f}" if len(agent) > 1 else "",
                            f"{s.speed:.3f}"))
        if cfg.snapshot_every and (step + 1) % cfg.snapshot_every == 0:
            (out / "policies").mkdir(exist_ok=True)
            _save_policies(out / "policies", f"step_{step + 1:06d}", trainer.agent, trainer.version)
        if (step + 1) % LOG_EVERY == 0:
            losses = trainer.agent.last_losses
            row = {"step": step + 1, "reward": round(window["reward"], 5), "interventions": window["interventions"],
                   "crashes": window["crashes"], "laps": actor.stats.laps, "episodes": actor.stats.episodes,
                   "updates": trainer.updates, "policy_version": actor.policy_version,
                   "critic_loss": round(losses["critic"], 6), "actor_loss": round(losses["actor"], 6),
                   "wall_s": round(time.perf_counter() - start, 3)}
            log_csv.writerow([row[c] for c in LOG_COLUMNS])
            if on_step is not None:
                on_step(step + 1, row)
            window.update(reward=0.0, interventions=0, crashes=0)

    try:
        result = run_actor(platform, actor, link.add, policies, LoopConfig(period_s=0.0, steps=cfg.steps - done),
                           stop, on_step=after_step, reset=platform.reset)
    finally:
        steps_file.close()
        log_file.close()
    link.flush()                                # a step cut short by the stop
    wall = time.perf_counter() - start
    steps = done + result["steps"]
    finished = steps >= cfg.steps
    weights = trainer.agent.policy_weights(trainer.version + 1, average=True)
    st = actor.stats
    summary = {
        "map": track.name, "run_dir": str(out), "mode": "baseline" if cfg.baseline else "supervised",
        "recipe": cfg.recipe, "seed": cfg.seed, "steps": steps, "resumed_at_step": done if ckpt is not None else None,
        "interrupted": not finished, "wall_s": round(wall, 3), "steps_per_s": round(result["steps"] / wall, 1),
        "learner_updates": trainer.updates,
        "updates_per_s": round(trainer.updates / update_time, 1) if update_time else None,
        "laps": st.laps, "interventions": st.interventions, "emergencies": st.emergencies, "crashes": st.crashes,
        "episodes": st.episodes, "transitions_stored": trainer.replay.added,
        "counterfactual_labels": st.counterfactuals,
        "last_intervention_step": last_intervention if last_intervention >= 0 else None,
        "intervention_free_from_step": last_intervention + 1 if last_intervention < steps - 1 else None,
        "policy_version": weights.version, "policy_sha256": weights.digest(), "config": cfg.to_dict(),
    }
    _save_policies(out, POLICY_FILE.removesuffix(".npz"), trainer.agent, weights.version)
    save_checkpoint(out / "checkpoint.pt", trainer.agent, trainer.replay,
                    {**trainer.state(), "train_config": cfg.to_dict(), "step": steps, "seq": link.seq,
                     "actor_stats": asdict(st), "actor_rng": actor.rng.bit_generator.state,
                     "last_intervention": last_intervention, "map": track.name}, references=trainer.references)
    write_json(out / "summary.json", summary)
    if cfg.eval_laps and finished:              # (a stop now leaves the run's summary without it)
        summary["eval"] = evaluate_run(track, out, cfg, on_lap)
        write_json(out / "summary.json", summary)
    return summary


def resume_point(out: str | Path, config: TrainConfig) -> int | None:
    """The step `train_inline` would resume `out`'s run at (None: a new run); an
    InputError for a run there with other settings, or one already as long as asked."""
    ckpt = _resumable(Path(out), config)
    return int(ckpt.extra["step"]) if ckpt is not None else None


def _resumable(out: Path, cfg: TrainConfig):
    """The checkpoint of this run's last session in `out` (None: a new run; the errors: `resume_point`'s)."""
    path = out / "checkpoint.pt"
    if not path.is_file():
        return None
    ckpt = load_checkpoint(path)
    before = ckpt.extra.get("train_config")
    if "step" not in ckpt.extra or not isinstance(before, dict):
        raise InputError(path, "not a checkpoint of viable train --inline; give another --out")
    cfg.resumes(before, out)
    if int(ckpt.extra["step"]) >= cfg.steps:
        raise InputError(out, f"holds a finished run of {ckpt.extra['step']} steps; give --steps above that to "
                              f"train on, or another --out")
    return ckpt


def _csv_writer(path: Path, header: tuple, resume: bool):
    """`path` opened for its csv rows, and a writer on it: a resumed run appends to the
    file it left, anything else starts it with the header."""
    append = resume and path.is_file()
    f = open(path, "a" if append else "w", newline="")
    writer = csv.writer(f)
    if not append:
        writer.writerow(header)
    return f, writer


def _save_policies(folder: Path, stem: str, agent: TD3, version: int) -> None:
    """`stem.npz`: the trained policy (the averaged actor where one is kept), and then
    `stem_current.npz`: the actor as it was driving."""
    save_policy(folder / f"{stem}.npz", agent.policy_weights(version, average=True))
    if agent.actor_average is not None:
        save_policy(folder / f"{stem}_current.npz", agent.policy_weights(version, average=False))
