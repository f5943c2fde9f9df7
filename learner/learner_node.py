"""The learner as a node: experience in from every car, TD3 continuously, weights out.

    ExperienceReceiver -> Trainer (per-car n-step adders, replay, TD3) -> PolicyPublisher

One thread trains and alone touches replay: it drains what the receiver's worker
queued (`receiver.drain(trainer.store)`).  The `Trainer` is the in-process loop's too,
so updates follow the same update-to-data ratio.  Checkpoints (networks, optimisers,
replay, each car's seq state and n-step window, the policy version) are written
atomically on a timer, when the data stops and at the end, the one before kept
(checkpoint.prev.pt).  Acks cover only what *both* files hold, so a learner killed at
any moment, or whose latest file is damaged, resumes without losing or repeating a
transition: the cars' spools still hold the rest.  A restarted learner numbers its
policies above any version a car reports running, so the cars, which refuse older
versions, take its weights at once, and above every version it sent before
(published_version reserves them before they are sent), so no number names two policies.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import zenoh

from learner.experience_receiver import ExperienceReceiver
from learner.policy_publisher import PolicyPublisher, read_record
from learner.td3 import Checkpoint, TD3Config, load_checkpoint, previous_checkpoint, save_checkpoint
from learner.trainer import Trainer
from shared.errors import InputError
from shared.keys import FleetKeys
from shared.messages import LearnerReport, Rejections, decode_telemetry, encode_learner_stats
from shared.policy import MAX_POLICY_VERSION, POLICY_FILE, PolicyWeights, save_policy

log = logging.getLogger("viable.learner")

CHECKPOINT = "checkpoint.pt"
PUBLISHED = "published_version"         # versions reserved, at or above every one sent (policy_publisher.py)
SENT_KEPT = 16          # published versions kept for `export`, beside the one a car reports running


@dataclass(frozen=True)
class LearnerNodeConfig:
    td3: TD3Config = field(default_factory=TD3Config)
    checkpoint_every_s: float = 30.0
    checkpoint_when_quiet_s: float = 1.0    # also checkpoint (and ack) once no experience came for this long
    stats_every_s: float = 1.0
    chunk: int = 8                      # updates between looks at the inbox
    flat_out: bool = False              # train continuously, ignoring the update-to-data ratio
    export_average: bool = True         # the final policy.npz is the averaged actor, where one is kept

    @property
    def publish_interval(self) -> int:
        return max(1, int(round(2 * self.td3.updates_per_step)))      # updates between published policies


@dataclass
class NodeStats:
    published: int = 0
    checkpoints: int = 0
    checkpoint_errors: int = 0          # saves that failed (disk full, gone): nothing acknowledged for them


class LearnerNode:
    """Build with an open session; `run(stop)` trains until the event is set, saves and
    returns the run's figures; `close()` (or `with node:`) then undeclares it."""

    def __init__(self, session: zenoh.Session, fleet: FleetKeys, run_dir: str | Path,
                 config: LearnerNodeConfig = LearnerNodeConfig(), *,
                 recorder=None, on_stats: Callable[[dict], None] | None = None):
        self.session, self.fleet, self.config = session, fleet, config
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.recorder, self.on_stats = recorder, on_stats
        self.stats = NodeStats()
        self.fleet_version = -1             # the newest policy version a car reported running
        self._sent: dict[int, PolicyWeights] = {}     # recent published versions, by version (`export`)
        self.resumed_from: str | None = None
        self.checkpoint_problems: list[str] = []
        ckpt = self._resume(self.run_dir / CHECKPOINT)
        self.trainer = Trainer(config.td3, ckpt)
        # weights sent after the checkpoint it resumed from keep their numbers: new ones go above
        self.trainer.version = max(self.trainer.version, read_record(self.run_dir / PUBLISHED))
        receiver_state = ckpt.extra.get("receiver") if ckpt is not None else None
        if ckpt is not None:
            log.info("resumed from %s: version %d, %d transitions", self.resumed_from, self.trainer.version,
                     len(self.trainer.replay))
        self.receiver = ExperienceReceiver(session, fleet, obs_dim=config.td3.obs_size,
                                           action_dim=config.td3.action_dim, state=receiver_state)
        # What the latest checkpoint holds; acknowledged once the next checkpoint holds it too.
        self._unacked = (receiver_state, self.trainer.stats.stored) if receiver_state is not None else None
        self._acked_stored = 0
        self._last_data = time.monotonic()
        self.publisher = PolicyPublisher(session, fleet, record=self.run_dir / PUBLISHED)
        self._telemetry_rejections = Rejections("telemetry")
        self.tick = TickClock()
        self._due_since: float | None = None
        self._telemetry_sub = session.declare_subscriber(fleet.all_telemetry, self._on_telemetry)
        self._stats_pub = session.declare_publisher(fleet.learner_stats, priority=zenoh.Priority.DATA_LOW,
                                                    congestion_control=zenoh.CongestionControl.DROP)

    @property
    def version(self) -> int:
        return self.trainer.version

    @property
    def replay(self):
        return self.trainer.replay

    def run(self, stop: threading.Event) -> dict:
        cfg, trainer = self.config, self.trainer
        self.receiver.start()
        self.publisher.start()
        self._publish()                       # a late-starting actor gets the current policy at once
        last_ckpt = last_stats = self._last_data = time.monotonic()
        rate_n = trainer.updates                # updates at last_stats
        try:
            while not stop.is_set():
                self._drain()
                before = trainer.updates
                n = trainer.train(cfg.chunk if cfg.flat_out else trainer.updates_due(cfg.chunk))
                if n == 0:
                    stop.wait(0.001)
                # due every publish_interval updates, or when a car runs weights we never sent: renumber
                crossed = trainer.updates // cfg.publish_interval > before // cfg.publish_interval
                if self._due_since is None and (crossed or self.fleet_version >= self.version):
                    self._due_since = time.time()
                if self._due_since is not None and self._publish_now():
                    self._publish()
                now = time.monotonic()
                # When the data stops: checkpoint, and at once again when that one holds
                # everything, so the previous checkpoint does too and all of it is
                # acknowledged (the car's drain waits for that).  After a failed save the
                # next try waits `checkpoint_when_quiet_s`.
                stored = trainer.stats.stored
                latest_holds_all = self._unacked is not None and self._unacked[1] == stored
                quiet = (stored > self._acked_stored
                         and now - self._last_data >= cfg.checkpoint_when_quiet_s
                         and (latest_holds_all or now - last_ckpt >= cfg.checkpoint_when_quiet_s))
                if quiet or now - last_ckpt >= cfg.checkpoint_every_s:
                    self.checkpoint()
                    last_ckpt = now
                if now - last_stats >= cfg.stats_every_s:
                    self._report((trainer.updates - rate_n) / (now - last_stats))
                    last_stats, rate_n = now, trainer.updates
        finally:
            self._drain()
            self.checkpoint()
            self.export()
        return self.summary()

    def close(self) -> None:
        """Undeclare what the node declared (after `run`, whose summary is then safe)."""
        for entity in (self._telemetry_sub, self._stats_pub):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self.receiver.close()
        self.publisher.close()

    def __enter__(self) -> "LearnerNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def summary(self) -> dict:
        receiver, t, s = self.receiver.stats(), self.trainer.stats, self.stats
        return {"transitions_stored": t.stored, "driven_transitions": t.driven,
                "learner_updates": self.trainer.updates, "policies_published": s.published,
                "checkpoints": s.checkpoints, "checkpoint_errors": s.checkpoint_errors,
                "policy_lag": {"p50": self.trainer.lag_p50(), "max": max(t.lag, default=0)},
                "by_car": dict(t.by_car), "policy_version": self.version,
                "transitions_skipped": receiver["skipped"],
                "resumed_from": self.resumed_from, "checkpoint_problems": list(self.checkpoint_problems),
                "receiver": receiver, "publisher": self.publisher.stats()}

    def checkpoint(self) -> None:
        """Atomically save everything a restart needs (the previous file kept), then ack
        what the previous checkpoint held: it is now in both files.  A failed save is
        counted and acknowledges nothing; training goes on."""
        trainer = self.trainer
        state = self.receiver.checkpoint_state(trainer.store)
        try:
            save_checkpoint(self.run_dir / CHECKPOINT, trainer.agent, trainer.replay,
                            {**trainer.state(), "receiver": state}, keep_previous=True, references=trainer.references)
        except OSError as e:
            self.stats.checkpoint_errors += 1
            log.error("checkpoint failed (%s); nothing more is acknowledged until one succeeds", e)
            return
        self.stats.checkpoints += 1
        if self._unacked is not None:
            held, self._acked_stored = self._unacked
            self.receiver.acknowledge(held)
        self._unacked = (state, trainer.stats.stored)

    def _resume(self, path: Path) -> Checkpoint | None:
        """The newest checkpoint that loads: the latest, else the previous one (the cars'
        spools hold everything after it).  One that does not load is counted, logged and
        moved aside (`.corrupt`), so the next save does not rotate it into the fallback's
        place; with neither, training starts afresh."""
        for candidate in (path, previous_checkpoint(path)):
            if not candidate.is_file():
                continue
            try:
                ckpt = load_checkpoint(candidate)
            except InputError as e:
                self.checkpoint_problems.append(str(e))
                log.error("%s; moved aside, trying the previous checkpoint", e)
                candidate.replace(candidate.with_name(candidate.name + ".corrupt"))
                continue
            self.resumed_from = candidate.name
            return ckpt
        return None

    def export(self) -> None:
        """The trained policy as the car runs it (policy.npz): the averaged actor, or
        (`export_average` off) the weights the cars last reported running, as sent, where
        this learner sent them (a car that met its clean-lap goal drove its last lap on
        them; the learner's own newest weights never drove), else its current actor."""
        weights = None if self.config.export_average else self._sent.get(self.fleet_version)
        if weights is None:
            if not self.config.export_average:
                log.warning("no car reported running weights this learner sent: exporting its current actor")
            weights = self.trainer.agent.policy_weights(self.version, average=self.config.export_average)
        save_policy(self.run_dir / POLICY_FILE, weights)

    def _drain(self) -> None:
        """Store what the receiver has queued (not what arrives meanwhile: a fast fleet
        would keep this thread from training)."""
        if self.receiver.drain(self.trainer.store):
            self._last_data = time.monotonic()

    def _publish_now(self) -> bool:
        """Push due weights when they would be in use soonest: a few ms before the car's
        next control step (what waits for a step is stale), or once they have waited a
        whole period, or at once when the car's timing is unknown."""
        now = time.time()
        ahead = self.tick.until_next(now)
        return (ahead is None or now - self._due_since >= self.tick.period
                or TickClock.LEAD_MIN <= ahead <= TickClock.LEAD_MAX)

    def _publish(self) -> None:
        self._due_since = None
        weights = self.trainer.publish(above=self.fleet_version)       # above what any car runs
        self._sent[weights.version] = weights
        running = self.fleet_version         # (read once: the telemetry thread moves it)
        if len(self._sent) > SENT_KEPT:      # the oldest goes, but never what a car reports running
            del self._sent[min(v for v in self._sent if v != running)]
        self.publisher.publish(weights)
        self.stats.published += 1

    def _report(self, updates_per_s: float) -> None:
        t = self.trainer
        losses = t.agent.last_losses
        row = {"wall": time.time(), "updates": t.updates, "updates_per_s": round(updates_per_s, 1),
               "stored": t.stats.stored, "buffer_size": len(t.replay), "policy_version": self.version,
               "receiver_queued": self.receiver.queued, "inbox": self.receiver.waiting,
               "critic_loss": losses["critic"], "actor_loss": losses["actor"], "q": losses.get("q"),
               "lag_p50": t.lag_p50()}
        if self.recorder is not None:
            self.recorder.log_learner(t.stats.stored, row)
        try:                                # for `viable view`; dropped when congested
            self._stats_pub.put(encode_learner_stats(LearnerReport(
                row["wall"], row["updates"], row["updates_per_s"], row["stored"], row["buffer_size"],
                row["policy_version"], row["critic_loss"], row["actor_loss"], row["q"])))
        except zenoh.ZError as e:
            log.debug("learner stats not sent: %s", e)
        if self.on_stats is not None:
            self.on_stats(row)

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        t = self._telemetry_rejections.decode(decode_telemetry, sample)
        if t is None:
            return
        self.tick.observe(t.car, t.time)
        if self.fleet_version < t.policy_version < MAX_POLICY_VERSION:     # e.g. a lost learner's last weights
            self.fleet_version = t.policy_version
        if self.recorder is not None:
            self.recorder.log_telemetry(t, learner_version=self.version)


class TickClock:
    """When the (first) car's next control step starts, from its telemetry time stamps
    (the actor's wall clock: across machines this needs synchronised clocks, and
    without them pushes are simply not aligned)."""

    LEAD_MIN, LEAD_MAX = 0.002, 0.015   # s before the step: room for the transfer, little waiting

    def __init__(self):
        self.car: str | None = None
        self.last: float | None = None
        self.period = 0.1

    def observe(self, car: str, t: float) -> None:
        if self.car is None:
            self.car = car
        if car != self.car:
            return
        if self.last is not None and 0.0 < t - self.last < 0.5:
            self.period += 0.1 * ((t - self.last) - self.period)
        self.last = t

    def until_next(self, now: float) -> float | None:
        if self.last is None or now - self.last > 5 * self.period:
            return None
        return self.period - ((now - self.last) % self.period)
