"""The learner's experience link: every car's batches in, each transition stored once.

    receiver = ExperienceReceiver(session, FleetKeys("lab"), sink=replay.add_batch)
    receiver.start()
    ...
    receiver.close()

It subscribes to `<root>/<fleet>/*/experience` and keeps, per car, which seqs are
stored: everything below `next`, plus ranges above it that arrived out of order.  A
batch's seqs that are already stored are cut away (re-sends and replays are harmless);
the rest go to `sink` (the replay buffer), from one worker thread, in arrival order.

It pulls what it lacks from the car's `experience/replay` queryable (the actor's spool):
  * on a gap (a batch starts above `next`): the missing range;
  * when a car's actor appears (its liveliness token), e.g. after a restart of either side;
  * every `sync_every_s` for a car that sent nothing new since, which finds a lost last batch.
The reply ends with a ReplayStatus; seqs it covers that the spool no longer has (the
spool was full, or a previous learner acknowledged them and was lost without a
checkpoint) are given up and counted in `skipped`, never waited for forever.

Acks (`<car>/ack`, the highest contiguous seq) go out after storing (`ack="stored"`),
or only when the caller says its checkpoint holds the data (`ack="manual"`,
`acknowledge(state)`), so that a learner killed between checkpoints can still pull
back what it lost from the actors' spools.

Per-car state is exported/imported with the learner's checkpoint: take the snapshot of
the replay buffer and `export_state()` together while holding `receiver.lock`, which the
worker holds while it stores.  Zenoh callbacks only enqueue; decoding, storing, acks and
pulls happen on the worker thread.  This module is torch-free.
"""

from __future__ import annotations

import bisect
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import zenoh

from shared.keys import FleetKeys
from shared.messages import (Ack, ExperienceBatch, MessageError, Rejections, ReplayStatus, decode_experience,
                             decode_replay_reply, encode_ack)

log = logging.getLogger("viable.experience")


@dataclass
class CarSeqs:
    """Which seqs of one car are stored: all below `next`, and the ranges in `above`
    (sorted, disjoint, half-open [start, end), all beyond `next`)."""

    next: int = 0
    above: list[list[int]] = field(default_factory=list)
    stored: int = 0             # transitions handed to the sink
    skipped: int = 0            # seqs given up: no longer in the actor's spool

    def fresh(self, start: int, end: int) -> list[tuple[int, int]]:
        """The parts of [start, end) not stored yet."""
        parts = []
        cursor = max(start, self.next)
        i = bisect.bisect_right([r[1] for r in self.above], cursor)     # first range ending after cursor
        while cursor < end:
            if i < len(self.above) and self.above[i][0] <= cursor:
                cursor = self.above[i][1]                   # inside a stored range: skip it
                i += 1
                continue
            stop = min(end, self.above[i][0]) if i < len(self.above) else end
            parts.append((cursor, stop))
            cursor = stop
        return parts

    def mark(self, a: int, b: int) -> None:
        """Record [a, b) (not stored before) as stored."""
        if a == self.next:
            self.next = b
        else:
            bisect.insort(self.above, [a, b])
        merged = []
        for r in self.above:
            if merged and merged[-1][1] >= r[0]:
                merged[-1][1] = max(merged[-1][1], r[1])
            else:
                merged.append(r)
        while merged and merged[0][0] <= self.next:
            self.next = max(self.next, merged.pop(0)[1])
        self.above = merged

    def add(self, start: int, end: int) -> list[tuple[int, int]]:
        """Record [start, end) as stored; return the parts that were not stored before."""
        parts = self.fresh(start, end)
        for a, b in parts:
            self.mark(a, b)
        return parts

    def missing(self, upto: int) -> list[tuple[int, int]]:
        """The gaps below `upto`."""
        gaps, cursor = [], self.next
        for a, b in self.above:
            if a >= upto:
                break
            if a > cursor:
                gaps.append((cursor, a))
            cursor = max(cursor, b)
        if cursor < upto:
            gaps.append((cursor, upto))
        return gaps

    def export(self) -> dict:
        return {"next": self.next, "above": [list(r) for r in self.above], "stored": self.stored,
                "skipped": self.skipped}

    @classmethod
    def load(cls, d: dict) -> "CarSeqs":
        if not isinstance(d, dict) or not isinstance(d.get("next"), int) or d["next"] < 0:
            raise ValueError(f"bad per-car state {d!r}")
        above = d.get("above", [])
        if (not isinstance(above, list) or any(not isinstance(r, list) or len(r) != 2 or
                                                not all(isinstance(v, int) for v in r) or r[0] >= r[1]
                                                for r in above)):
            raise ValueError(f"bad stored ranges {above!r}")
        s = cls(d["next"], [], int(d.get("stored", 0)), int(d.get("skipped", 0)))
        for a, b in above:
            s.add(a, b)
        return s


@dataclass
class _Car:
    seqs: CarSeqs
    acked: int = -1                 # last ack published
    last_new: float = 0.0           # monotonic time new data last arrived
    last_sync: float = 0.0
    duplicates: int = 0             # transitions received again (re-sends, replays)
    pulls: int = 0


class ExperienceReceiver:
    def __init__(self, session: zenoh.Session, fleet: FleetKeys, sink: Callable[[ExperienceBatch], None], *,
                 obs_dim: int | None = 20, ack: str = "stored", state: dict | None = None,
                 cars: Iterable[str] | None = None, max_cars: int = 256, queue_size: int = 4096,
                 pull_timeout_s: float = 2.0, sync_every_s: float = 5.0, replay_limit: int = 256):
        if ack not in ("stored", "manual"):
            raise ValueError(f"ack must be 'stored' or 'manual', got {ack!r}")
        self.session, self.fleet, self.sink = session, fleet, sink
        self.obs_dim, self.ack_mode = obs_dim, ack
        self.only_cars = set(cars) if cars is not None else None
        self.max_cars, self.pull_timeout_s = max_cars, pull_timeout_s
        self.sync_every_s, self.replay_limit = sync_every_s, replay_limit
        self.lock = threading.RLock()               # held by the worker while it stores
        self.cars: dict[str, _Car] = {}
        if state:
            self.import_state(state)
        self.rejected = Rejections("experience")
        self.queue_drops = 0
        self.batches_received = 0
        self.sink_errors = 0
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="experience-receiver", daemon=True)
        self._sub = None
        self._alive = None

    # -- lifecycle ----------------------------------------------------------------------

    def start(self) -> "ExperienceReceiver":
        self._thread.start()
        self._sub = self.session.declare_subscriber(
            self.fleet.all_experience, lambda s: self._enqueue(("batch", str(s.key_expr), s.payload.to_bytes())))
        self._alive = self.session.liveliness().declare_subscriber(
            self.fleet.all_alive_actors, self._on_alive, history=True)
        return self

    def close(self, timeout: float = 5.0) -> None:
        for entity in (self._alive, self._sub):
            if entity is not None:
                try:
                    entity.undeclare()
                except zenoh.ZError:
                    pass
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def __enter__(self) -> "ExperienceReceiver":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- zenoh callbacks: enqueue only ---------------------------------------------------

    def _enqueue(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:                              # recovered later by a pull from the spool
            self.queue_drops += 1

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            car = self.fleet.car_of(str(sample.key_expr))
            if car is not None:
                self._enqueue(("alive", car, None))

    # -- checkpoint support -------------------------------------------------------------

    def export_state(self) -> dict:
        """{car: {"next", "above", "stored", "skipped"}}; hold `lock` to pair it with a
        replay-buffer snapshot."""
        with self.lock:
            return {car: c.seqs.export() for car, c in self.cars.items()}

    def import_state(self, state: dict) -> None:
        if not isinstance(state, dict):
            raise ValueError("receiver state must be a map of car -> state")
        for car, d in state.items():
            self.cars[car] = _Car(CarSeqs.load(d))

    def acknowledge(self, state: dict | None = None) -> None:
        """Publish acks for `state` (default: what is stored now): the actors may then
        delete those batches from their spools."""
        state = self.export_state() if state is None else state
        for car, d in state.items():
            self._send_ack(car, d["next"] - 1)

    # -- the worker thread --------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                item = None
            try:
                if item is not None:
                    self._handle(*item)
                else:                                       # caught up: look for what never arrived
                    self._sync_idle_cars()
                if self.ack_mode == "stored":
                    self._ack_progress()
            except Exception:
                log.exception("experience receiver: unexpected error (continuing)")

    def _handle(self, what: str, key_or_car: str, payload: bytes | None) -> None:
        if what == "alive":
            if self._car(key_or_car) is not None:
                self._pull(key_or_car, self.cars[key_or_car].seqs.next)
            return
        key_car = self.fleet.car_of(key_or_car)
        try:
            batch = decode_experience(payload, self.obs_dim)
            if batch.car != key_car:
                raise MessageError("car", f"batch of {batch.car!r} on the key of {key_car!r}")
            if self._car(batch.car) is None:
                raise MessageError("car", f"car {batch.car!r} is not served (or too many cars)")
        except MessageError as e:
            self.rejected.count(e, key_or_car)
            return
        self.batches_received += 1
        self._store(batch)
        gaps = self.cars[batch.car].seqs.missing(batch.seq)
        if gaps:
            self._pull(batch.car, gaps[0][0], gaps[-1][1] - 1)

    def _car(self, car: str) -> _Car | None:
        c = self.cars.get(car)
        if c is None:
            if (self.only_cars is not None and car not in self.only_cars) or len(self.cars) >= self.max_cars:
                return None
            with self.lock:
                c = self.cars[car] = _Car(CarSeqs())
        return c

    def _store(self, batch: ExperienceBatch) -> None:
        """Hand the seqs not stored yet to the sink; a part the sink refuses (raises) stays
        unstored, so a later pull brings it again."""
        c = self.cars[batch.car]
        with self.lock:
            parts = c.seqs.fresh(batch.seq, batch.end)
            fresh = sum(b - a for a, b in parts)
            c.duplicates += batch.n - fresh
            for a, b in parts:
                try:
                    self.sink(batch.slice(a, b))
                except Exception:
                    self.sink_errors += 1
                    log.exception("experience receiver: the sink failed on %s seqs %d-%d", batch.car, a, b - 1)
                    continue
                c.seqs.mark(a, b)
                c.seqs.stored += b - a
        if fresh:
            c.last_new = time.monotonic()

    def _pull(self, car: str, first: int, last: int | None = None) -> None:
        """Fetch [first, last] (last None: everything the spool has) from the car's
        replay queryable, store it, and give up on seqs the spool no longer holds."""
        c = self.cars[car]
        c.last_sync = time.monotonic()
        key = self.fleet.car(car).experience_replay
        for _ in range(1000):                           # a bounded number of rounds of replay_limit
            selector = f"{key}?from={first};limit={self.replay_limit}" + (f";to={last}" if last is not None else "")
            status = None
            c.pulls += 1
            for reply in self.session.get(selector, timeout=self.pull_timeout_s,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    continue
                try:
                    msg = decode_replay_reply(reply.ok.payload.to_bytes(), self.obs_dim)
                    if msg.car != car:
                        raise MessageError("car", f"replay of {msg.car!r} for {car!r}")
                except MessageError as e:
                    self.rejected.count(e, key)
                    continue
                if isinstance(msg, ReplayStatus):
                    status = msg
                else:
                    self._store(msg)
            if status is None:                          # no actor, or the reply timed out: retry later
                return
            target = status.next if last is None else min(last + 1, status.next)
            with self.lock:
                for a, b in c.seqs.missing(min(status.upto, target)):
                    a = max(a, first)
                    if a < b:
                        c.seqs.add(a, b)
                        c.seqs.skipped += b - a
                        log.warning("experience receiver: %s seqs %d-%d are no longer in the actor's spool "
                                    "(skipped, %d so far)", car, a, b - 1, c.seqs.skipped)
            if status.upto >= target:
                return
            first = status.upto

    def _sync_idle_cars(self) -> None:
        now = time.monotonic()
        for car, c in list(self.cars.items()):
            if now - max(c.last_new, c.last_sync) >= self.sync_every_s:
                self._pull(car, c.seqs.next)

    def _ack_progress(self) -> None:
        for car, c in self.cars.items():
            if c.seqs.next - 1 > c.acked:
                self._send_ack(car, c.seqs.next - 1)

    def _send_ack(self, car: str, seq: int) -> None:
        c = self.cars.get(car)
        try:
            self.session.put(self.fleet.car(car).ack, encode_ack(Ack(car, seq)),
                             congestion_control=zenoh.CongestionControl.DROP)
        except zenoh.ZError as e:
            log.warning("experience receiver: ack to %s failed: %s", car, e)
            return
        if c is not None:
            c.acked = max(c.acked, seq)

    def stats(self) -> dict:
        with self.lock:
            cars = {car: {**c.seqs.export(), "duplicates": c.duplicates, "pulls": c.pulls, "acked": c.acked}
                    for car, c in self.cars.items()}
        return {"batches_received": self.batches_received, "queue_drops": self.queue_drops,
                "queued": self._queue.qsize(), "sink_errors": self.sink_errors,
                "rejected": self.rejected.as_dict(), "cars": cars,
                "stored": sum(c["stored"] for c in cars.values()),
                "skipped": sum(c["skipped"] for c in cars.values())}


class StoredCounter:
    """A sink (or a wrapper around one) that counts how often each (car, seq) was
    stored: the evidence for "every transition stored exactly once"."""

    def __init__(self, sink: Callable[[ExperienceBatch], None] | None = None):
        self.sink = sink
        self.counts: dict[tuple[str, int], int] = {}
        self._lock = threading.Lock()

    def __call__(self, batch: ExperienceBatch) -> None:
        if self.sink is not None:
            self.sink(batch)
        with self._lock:
            for seq in range(batch.seq, batch.end):
                self.counts[batch.car, seq] = self.counts.get((batch.car, seq), 0) + 1

    def report(self, car: str) -> tuple[int, int]:
        """(distinct seqs stored, seqs stored more than once) for one car."""
        with self._lock:
            mine = [c for (k, _), c in self.counts.items() if k == car]
        return len(mine), sum(c > 1 for c in mine)

    def seqs(self, car: str) -> list[int]:
        with self._lock:
            return sorted(s for (k, s) in self.counts if k == car)

    def exactly_once(self, car: str, n: int) -> bool:
        """Seqs 0..n-1 of `car` were each stored once, and nothing else."""
        with self._lock:
            mine = {s: c for (k, s), c in self.counts.items() if k == car}
        return sorted(mine) == list(range(n)) and all(c == 1 for c in mine.values())
