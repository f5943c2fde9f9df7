"""The learner's experience link: every car's batches in, each transition stored once.

    receiver = ExperienceReceiver(session, FleetKeys("lab"), sink=replay.add_batch)
    receiver.start()
    ...
    receiver.close()

It subscribes to `<root>/<fleet>/*/experience` and keeps, per car and stream (the id
of the car's spool), which seqs are stored: everything below `next`, plus ranges above
it that arrived out of order.  A batch's seqs that are already stored are cut away
(re-sends and replays are harmless); the rest go to `sink` (the replay buffer), from
one worker thread, in arrival order.  A car whose spool was wiped starts a new stream
at seq 0, which is new data, not a repeat.

It pulls what it lacks from the car's `experience/replay` queryable (the actor's spool):
  * on a gap (a batch starts above `next`): the missing range;
  * when a car's actor appears (its liveliness token), e.g. after a restart of either side;
  * every `sync_every_s` for a car that sent nothing new since, which finds a lost last batch.
The reply ends with a ReplayStatus; seqs it covers that the spool no longer has (the
spool was full, or a previous learner acknowledged them and was lost without a
checkpoint) are given up and counted in `skipped`, never waited for forever; so are the
known gaps of a stream the car has left behind.

Two ways to take the batches:
- a `sink` called on the worker thread (tests, benchmarks, a plain store): acks go out
  after storing (`ack="stored"`), or when the caller says so (`ack="manual"`);
- no sink (the learner node): the fresh batches wait in an inbox that the owner's
  thread, which alone touches replay, empties with `drain(store)`.  Acks are manual:
  `checkpoint_state(store)` drains and returns the seq state that matches exactly what
  was stored, to save beside replay; `acknowledge(state)` once the checkpoints hold it,
  so that a learner killed between checkpoints can still pull back what it lost from
  the actors' spools.
Either way each car also hears, at most every `ack_every_s` while its stream advances,
how far its experience is stored (the ack's `stored`; the durable `seq` unchanged):
what a flow-controlled simulated car paces itself by.  With an inbox that is how far
`drain` has stored it, not how far it was queued.

Zenoh callbacks only enqueue; decoding, the exactly-once bookkeeping, acks and pulls
happen on the worker thread.  This module is torch-free.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import zenoh

from shared.flow import RECEIVER_QUEUE_BATCHES
from shared.keys import FleetKeys
from shared.messages import (Ack, ExperienceBatch, MessageError, Rejections, ReplayStatus, decode_experience,
                             decode_replay_reply, encode_ack, is_stream_id)

log = logging.getLogger("viable.experience")


@dataclass
class CarSeqs:
    """Which seqs of one car's stream are stored: all below `next`, and the ranges in `above`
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
class _Stream:
    seqs: CarSeqs
    acked: int = -1                 # last ack published
    last_new: float = 0.0           # monotonic time new data last arrived
    last_sync: float = 0.0
    duplicates: int = 0             # transitions received again (re-sends, replays)
    pulls: int = 0
    closed: bool = False            # the car has moved on to another stream
    reported: int = -1              # the highest `stored` sent to the car
    reported_at: float = 0.0        # monotonic time it was sent


class ExperienceReceiver:
    def __init__(self, session: zenoh.Session, fleet: FleetKeys,
                 sink: Callable[[ExperienceBatch], None] | None = None, *,
                 obs_dim: int | None = 20, action_dim: int | None = 1, ack: str = "stored",
                 state: dict | None = None,
                 cars: Iterable[str] | None = None, max_streams: int = 1024,
                 queue_size: int = RECEIVER_QUEUE_BATCHES,
                 pull_timeout_s: float = 2.0, sync_every_s: float = 5.0, replay_limit: int = 256,
                 ack_every_s: float = 0.1):
        """`sink` None: an inbox for `drain`, and manual acks (see the module docstring)."""
        if ack not in ("stored", "manual"):
            raise ValueError(f"ack must be 'stored' or 'manual', got {ack!r}")
        self._inbox: collections.deque | None = collections.deque() if sink is None else None
        self.session, self.fleet = session, fleet
        self.sink = sink if sink is not None else self._inbox.append
        self.obs_dim, self.action_dim, self.ack_mode = obs_dim, action_dim, "manual" if sink is None else ack
        self.only_cars = set(cars) if cars is not None else None
        self.max_streams, self.pull_timeout_s = max_streams, pull_timeout_s
        self.sync_every_s, self.replay_limit = sync_every_s, replay_limit
        self.ack_every_s = ack_every_s
        # with an inbox: how far the owner's `drain` has stored each stream
        self._confirmed: dict[tuple[str, str], int] | None = {} if sink is None else None
        self._progress_due = 0.0                    # no progress ack is due before this (monotonic) ...
        self._progress_confirmed = None             # ... unless `_confirmed` is no longer this one
        self._changes = 0                           # counts stores and skips: marks to confirm moved
        self._drained_changes = -1                  # `_changes` when `drain` last confirmed
        self._lock = threading.RLock()              # held by the worker while it stores
        self.streams: dict[tuple[str, str], _Stream] = {}
        self.current: dict[str, str] = {}           # car -> the stream it sends now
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
        """{car: {"current": stream, "streams": {stream: {"next", "above", "stored",
        "skipped", "closed"}}}} (with an inbox, `checkpoint_state` pairs it with what was stored)."""
        with self._lock:
            out: dict = {}
            for (car, stream), st in self.streams.items():
                entry = out.setdefault(car, {"current": self.current.get(car, ""), "streams": {}})
                entry["streams"][stream] = {**st.seqs.export(), "closed": st.closed}
            return out

    def import_state(self, state: dict) -> None:
        """Restore `export_state()`; ValueError if it is malformed."""
        if not isinstance(state, dict):
            raise ValueError("receiver state must be a map of car -> state")
        for car, entry in state.items():
            if not isinstance(entry, dict) or not isinstance(entry.get("streams"), dict):
                raise ValueError(f"bad receiver state for car {car!r}")
            for stream, d in entry["streams"].items():
                if not is_stream_id(stream):
                    raise ValueError(f"bad stream id {stream!r} for car {car!r}")
                self.streams[car, stream] = _Stream(CarSeqs.load(d), closed=bool(d.get("closed", False)))
            if is_stream_id(entry.get("current")):
                self.current[car] = entry["current"]

    def drain(self, store: Callable[[ExperienceBatch], None]) -> int:
        """(No-sink receivers, on the owner's thread.)  `store` every batch waiting, in
        arrival order, then let the progress acks say how far that stored each stream;
        returns how many batches.  With nothing new since the last call it returns at
        once, without the lock: the owner may call it on every pass of its loop."""
        changes = self._changes                     # read first: a change after it makes the next call confirm
        inbox = self._inbox
        if not inbox and changes == self._drained_changes:
            return 0
        with self._lock:                            # everything behind these marks is in the inbox already
            marks = {key: st.seqs.next - 1 for key, st in self.streams.items()}
        n = len(inbox)
        for _ in range(n):
            store(inbox.popleft())
        self._confirmed = marks                     # one reference swap, read by the worker
        self._drained_changes = changes
        return n

    def checkpoint_state(self, store: Callable[[ExperienceBatch], None]) -> dict:
        """Drain everything into `store` and return the seq state that matches what it
        now holds (to save beside replay; `acknowledge` it once a checkpoint has it).
        The worker waits meanwhile, so no batch is half-way between the two."""
        with self._lock:
            self.drain(store)
            return self.export_state()

    def _stored_seq(self, key: tuple[str, str], st: "_Stream") -> int:
        """How far the stream is stored, as the progress acks say."""
        stored = st.seqs.next - 1
        confirmed = self._confirmed
        return stored if confirmed is None else min(stored, confirmed.get(key, -1))

    def acknowledge(self, state: dict | None = None) -> None:
        """Publish acks for `state` (default: what is stored now): the actors may then
        delete those batches from their spools."""
        state = self.export_state() if state is None else state
        for car, entry in state.items():
            stream = entry.get("current")
            if stream in entry["streams"]:
                self._send_ack(car, stream, entry["streams"][stream]["next"] - 1)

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
                self._ack_progress()
            except Exception:
                log.exception("experience receiver: unexpected error (continuing)")

    def _handle(self, what: str, key_or_car: str, payload: bytes | None) -> None:
        if what == "alive":
            car = key_or_car
            if self._serves(car):
                stream = self.current.get(car)
                self._pull(car, stream, self._stream(car, stream).seqs.next if stream else 0)
            return
        key_car = self.fleet.car_of(key_or_car)
        try:
            batch = decode_experience(payload, self.obs_dim, self.action_dim)
            if batch.car != key_car:
                raise MessageError("car", f"batch of {batch.car!r} on the key of {key_car!r}")
            st = self._stream(batch.car, batch.stream)
        except MessageError as e:
            self.rejected.count(e, key_or_car)
            return
        self.batches_received += 1
        if self.current.get(batch.car) != batch.stream:     # a live batch: this is the car's stream now
            self._switch(batch.car, batch.stream)
        self._store(batch)
        gaps = st.seqs.missing(batch.seq)
        if gaps:
            self._pull(batch.car, batch.stream, gaps[0][0], gaps[-1][1] - 1)

    def _serves(self, car: str) -> bool:
        return self.only_cars is None or car in self.only_cars

    def _stream(self, car: str, stream: str) -> _Stream:
        st = self.streams.get((car, stream))
        if st is None:
            if not self._serves(car):
                raise MessageError("car", f"car {car!r} is not served")
            if len(self.streams) >= self.max_streams:
                raise MessageError("stream", f"more than {self.max_streams} streams")
            with self._lock:
                st = self.streams[car, stream] = _Stream(CarSeqs())
        return st

    def _switch(self, car: str, stream: str) -> None:
        """The car now sends `stream`: its previous stream is closed, and the gaps known
        in it can no longer be filled (they are counted as skipped)."""
        old = self.current.get(car)
        with self._lock:
            self.current[car] = stream
            if old is not None and (car, old) in self.streams and old != stream:
                st = self.streams[car, old]
                st.closed = True
                above = st.seqs.above[-1][1] if st.seqs.above else st.seqs.next
                for a, b in st.seqs.missing(above):
                    st.seqs.mark(a, b)
                    st.seqs.skipped += b - a
                log.warning("experience receiver: %s moved from stream %s to %s (%d seqs of the old one "
                            "skipped)", car, old, stream, st.seqs.skipped)

    def _store(self, batch: ExperienceBatch) -> None:
        """Hand the seqs not stored yet to the sink; a part the sink refuses (raises) stays
        unstored, so a later pull brings it again."""
        st = self._stream(batch.car, batch.stream)
        with self._lock:
            parts = st.seqs.fresh(batch.seq, batch.end)
            fresh = sum(b - a for a, b in parts)
            st.duplicates += batch.n - fresh
            for a, b in parts:
                try:
                    self.sink(batch.slice(a, b))
                except Exception:
                    self.sink_errors += 1
                    log.exception("experience receiver: the sink failed on %s seqs %d-%d", batch.car, a, b - 1)
                    continue
                st.seqs.mark(a, b)
                st.seqs.stored += b - a
        if fresh:
            st.last_new = time.monotonic()
            self._stored_more(st)

    def _pull(self, car: str, stream: str | None, first: int, last: int | None = None) -> None:
        """Fetch [first, last] of `stream` (None: whatever stream the car has; last None:
        everything its spool holds) from the car's replay queryable, store it, and give
        up on seqs the spool no longer holds."""
        key = self.fleet.car(car).experience_replay
        for _ in range(1000):                           # a bounded number of rounds of replay_limit
            params = f"from={first};limit={self.replay_limit}" + (f";to={last}" if last is not None else "")
            if stream is not None:
                params += f";stream={stream}"
                st = self._stream(car, stream)
                st.last_sync = time.monotonic()
                st.pulls += 1
            status = None
            for reply in self.session.get(f"{key}?{params}", timeout=self.pull_timeout_s,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    continue
                try:
                    msg = decode_replay_reply(reply.ok.payload.to_bytes(), self.obs_dim, self.action_dim)
                    if msg.car != car:
                        raise MessageError("car", f"replay of {msg.car!r} for {car!r}")
                    if isinstance(msg, ReplayStatus):
                        status = msg
                    else:
                        self._store(msg)
                except MessageError as e:
                    self.rejected.count(e, key)
            if status is None:                          # no actor, or the reply timed out: retry later
                return
            if stream is None:                          # a car we knew nothing of: this is its stream
                stream = status.stream
                self.current.setdefault(car, stream)
            elif status.stream != stream:               # the car has a new spool: move on to it
                if self.current.get(car) == stream:
                    self._switch(car, status.stream)
                stream, first, last = status.stream, self._stream(car, status.stream).seqs.next, None
                continue
            target = status.next if last is None else min(last + 1, status.next)
            self._skip_missing(car, stream, first, min(status.upto, target))
            if status.upto >= target:
                return
            first = status.upto

    def _skip_missing(self, car: str, stream: str, first: int, upto: int) -> None:
        """The reply covered [first, upto): what is still missing there is not in the spool."""
        st = self._stream(car, stream)
        with self._lock:
            for a, b in st.seqs.missing(upto):
                a = max(a, first)
                if a < b:
                    st.seqs.mark(a, b)
                    st.seqs.skipped += b - a
                    self._stored_more(st)
                    log.warning("experience receiver: %s seqs %d-%d are no longer in the actor's spool "
                                "(skipped, %d so far)", car, a, b - 1, st.seqs.skipped)

    def _sync_idle_cars(self) -> None:
        now = time.monotonic()
        for car, stream in list(self.current.items()):
            st = self.streams.get((car, stream))
            if st is not None and now - max(st.last_new, st.last_sync) >= self.sync_every_s:
                self._pull(car, stream, st.seqs.next)

    def _stored_more(self, st: _Stream) -> None:
        """`st` has more stored than before: its progress ack is due once its last one is
        `ack_every_s` old; and an inbox's owner has marks to confirm (`drain`)."""
        self._changes += 1
        self._progress_due = min(self._progress_due, st.reported_at + self.ack_every_s)

    def _ack_progress(self) -> None:
        """Tell each car whose stream advanced how far it is stored, at most every
        `ack_every_s`; durable too with ack="stored", else the durable seq stays the last
        `acknowledge` sent.  The worker calls this after every message, so it scans the
        streams only when one may be due: a stream with news not yet told waits out its
        `ack_every_s`; one without waits for a store (`_stored_more`) or a new
        confirmation (`drain`)."""
        now = time.monotonic()
        confirmed = self._confirmed
        if now < self._progress_due and confirmed is self._progress_confirmed:
            return
        self._progress_confirmed = confirmed
        due = math.inf
        for (car, stream), st in list(self.streams.items()):
            if st.closed:
                continue
            stored = self._stored_seq((car, stream), st)
            if stored > st.reported and now >= st.reported_at + self.ack_every_s:
                self._send_ack(car, stream, stored if self.ack_mode == "stored" else st.acked)
            if stored > st.reported:                # too soon, or the ack failed: due later
                due = min(due, st.reported_at + self.ack_every_s)
        self._progress_due = due

    def _send_ack(self, car: str, stream: str, seq: int) -> None:
        """Ack `seq` durably, and as stored whatever of the stream is stored now."""
        st = self.streams.get((car, stream))
        stored = seq if st is None else max(seq, self._stored_seq((car, stream), st))
        try:
            self.session.put(self.fleet.car(car).ack, encode_ack(Ack(car, stream, seq, stored)),
                             congestion_control=zenoh.CongestionControl.DROP)
        except zenoh.ZError as e:
            log.warning("experience receiver: ack to %s failed: %s", car, e)
            return
        if st is not None:
            st.acked = max(st.acked, seq)
            st.reported, st.reported_at = max(st.reported, stored), time.monotonic()

    @property
    def queued(self) -> int:
        """Messages waiting for the worker thread (bounded by `queue_size`)."""
        return self._queue.qsize()

    @property
    def waiting(self) -> int:
        """Batches waiting in the inbox for `drain` (0 with a sink)."""
        return len(self._inbox) if self._inbox is not None else 0

    def stats(self) -> dict:
        """Counters, and per car: its current stream's seqs, and totals over its streams."""
        with self._lock:
            cars: dict = {}
            for (car, stream), st in self.streams.items():
                c = cars.setdefault(car, {"stream": self.current.get(car), "streams": 0, "stored": 0,
                                          "skipped": 0, "duplicates": 0, "pulls": 0})
                c["streams"] += 1
                for k, v in (("stored", st.seqs.stored), ("skipped", st.seqs.skipped),
                             ("duplicates", st.duplicates), ("pulls", st.pulls)):
                    c[k] += v
                if stream == self.current.get(car):
                    c.update(next=st.seqs.next, above=[list(r) for r in st.seqs.above], acked=st.acked)
        return {"batches_received": self.batches_received, "queue_drops": self.queue_drops,
                "queued": self._queue.qsize(), "sink_errors": self.sink_errors,
                "rejected": self.rejected.as_dict(), "cars": cars,
                "stored": sum(c["stored"] for c in cars.values()),
                "skipped": sum(c["skipped"] for c in cars.values())}
