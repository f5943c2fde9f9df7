"""The learner's experience link: every car's batches in, each transition stored once.

It subscribes to `<root>/<fleet>/*/experience` and keeps, per car and stream (the id of
the car's spool), which seqs are stored: seqs already stored are cut from a batch, so
re-sends and replays are harmless.  What it lacks it pulls from the car's
`experience/replay` queryable (the actor's spool): on a gap, when a car's actor appears
(a restart of either side), and every `sync_every_s` for a car that sent nothing new (a
lost last batch).  Seqs the spool no longer has are given up and counted in `skipped`,
never waited for.

The batches go to a `sink` on the worker thread (tests, benchmarks), or with no sink
(the learner node) wait in an inbox that the owner's thread, which alone touches replay,
empties with `drain(store)`.  Its acks are manual: `checkpoint_state(store)` returns the
seq state matching what was stored, and `acknowledge(state)` follows once checkpoints
hold it, so a learner killed between checkpoints can pull back what it lost.  Each car
also hears, at most every `ack_every_s`, how far its experience is stored (with an
inbox: drained, not queued): what a flow-controlled simulated car paces itself by.  The
contract is in docs/wire.md.

Zenoh callbacks only enqueue; decoding, bookkeeping, acks and pulls happen on the
worker thread.  This module is torch-free.
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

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
        return [(max(a, start), b) for a, b in self.missing(end) if b > start]

    def mark(self, a: int, b: int) -> None:
        """Record [a, b) (not stored before) as stored."""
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
    pulls: int = 0                  # replay requests that fetched seqs it lacked
    closed: bool = False            # the car has moved on to another stream
    reported: int = -1              # the highest `stored` sent to the car
    reported_at: float = 0.0        # monotonic time it was sent


class ExperienceReceiver:
    MAX_STREAMS = 1024
    PULL_TIMEOUT_S, REPLAY_LIMIT = 2.0, 256     # a pull's wait for its replies; batches asked for a round

    def __init__(self, session: zenoh.Session, fleet: FleetKeys,
                 sink: Callable[[ExperienceBatch], None] | None = None, *,
                 obs_dim: int | None = 20, action_dim: int | None = 1, ack: str = "stored", state: dict | None = None,
                 queue_size: int = RECEIVER_QUEUE_BATCHES, sync_every_s: float = 5.0, ack_every_s: float = 0.1):
        """With a sink, acks follow what it stored (`ack="stored"`) or only `acknowledge`
        (`ack="manual"`); with none, an inbox for `drain` and manual acks."""
        if ack not in ("stored", "manual"):
            raise ValueError(f"ack must be 'stored' or 'manual', got {ack!r}")
        self._inbox: collections.deque | None = collections.deque() if sink is None else None
        self.session, self.fleet = session, fleet
        self.sink = sink if sink is not None else self._inbox.append
        self.obs_dim, self.action_dim, self.ack_mode = obs_dim, action_dim, "manual" if sink is None else ack
        self.sync_every_s, self.ack_every_s = sync_every_s, ack_every_s
        # with an inbox: how far the owner's `drain` has stored each stream
        self._confirmed: dict[tuple[str, str], int] | None = {} if sink is None else None
        self._progress_due = 0.0                    # no progress ack is due before this (monotonic) ...
        self._progress_confirmed = None             # ... unless `_confirmed` is no longer this one
        self._changes = 0                           # counts stores and skips: marks to confirm moved
        self._drained_changes = -1                  # `_changes` when `drain` last confirmed
        self._lock = threading.RLock()              # held by the worker while it stores
        self.streams: dict[tuple[str, str], _Stream] = {}
        self.current: dict[str, str] = {}           # car -> the stream it sends now
        # alive cars whose stream is not known yet (their first look got no answer) -> when
        # it was last tried: retried every `sync_every_s` until one answers or the car leaves
        self._first_look: dict[str, float] = {}
        if state:
            self.import_state(state)
        self.rejected = Rejections("experience")
        self.queue_drops = self.batches_received = self.sink_errors = 0
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="experience-receiver", daemon=True)
        self._sub = self._alive = None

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
                with contextlib.suppress(zenoh.ZError):
                    entity.undeclare()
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
        car = self.fleet.car_of(str(sample.key_expr))
        if car is not None:
            self._enqueue(("alive" if sample.kind == zenoh.SampleKind.PUT else "gone", car, None))

    # -- checkpoint support -------------------------------------------------------------

    def import_state(self, state: dict) -> None:
        """Restore a `checkpoint_state()`; ValueError if it is malformed."""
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
        now holds, to save beside replay and `acknowledge` once a checkpoint has it:
        {car: {"current": stream, "streams": {stream: {"next", "above", "stored", "skipped",
        "closed"}}}}.  The worker waits meanwhile, so no batch is half-way between the two."""
        with self._lock:
            self.drain(store)
            out: dict = {}
            for (car, stream), st in self.streams.items():
                entry = out.setdefault(car, {"current": self.current.get(car, ""), "streams": {}})
                entry["streams"][stream] = {**st.seqs.export(), "closed": st.closed}
            return out

    def _stored_seq(self, key: tuple[str, str], st: "_Stream") -> int:
        """How far the stream is stored, as the progress acks say."""
        stored = st.seqs.next - 1
        confirmed = self._confirmed
        return stored if confirmed is None else min(stored, confirmed.get(key, -1))

    def acknowledge(self, state: dict) -> None:
        """Publish acks for `state` (a `checkpoint_state`): the actors may then delete
        those batches from their spools."""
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
            stream = self.current.get(car)
            if stream is None:
                self._first_look[car] = time.monotonic()
            self._pull(car, stream, self._stream(car, stream).seqs.next if stream else 0)
            return
        if what == "gone":
            self._first_look.pop(key_or_car, None)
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

    def _stream(self, car: str, stream: str) -> _Stream:
        st = self.streams.get((car, stream))
        if st is None:
            if len(self.streams) >= self.MAX_STREAMS:
                raise MessageError("stream", f"more than {self.MAX_STREAMS} streams")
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
                st.seqs.skipped += sum(b - a for a, b in st.seqs.add(st.seqs.next, above))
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
        for _ in range(1000):                           # a bounded number of rounds of REPLAY_LIMIT
            params = f"from={first};limit={self.REPLAY_LIMIT}" + (f";to={last}" if last is not None else "")
            if stream is not None:
                params += f";stream={stream}"
                st = self._stream(car, stream)
                st.last_sync = time.monotonic()
                st.pulls += 1
            status, fetched, replied = None, False, {}
            for reply in self.session.get(f"{key}?{params}", timeout=self.PULL_TIMEOUT_S,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    continue
                try:
                    msg = decode_replay_reply(reply.ok.payload.to_bytes(), self.obs_dim, self.action_dim)
                    if msg.car != car:
                        raise MessageError("car", f"replay of {msg.car!r} for {car!r}")
                    if isinstance(msg, ReplayStatus):
                        status = msg
                    else:                       # in the spool, whether or not the sink takes it now
                        replied.setdefault(msg.stream, CarSeqs()).add(msg.seq, msg.end)
                        self._store(msg)
                        fetched = True
                except MessageError as e:
                    self.rejected.count(e, key)
            if status is None:                          # no actor, or the reply timed out: retry later
                return
            if stream is None:                          # a car we knew nothing of: this is its stream
                stream = status.stream
                self.current.setdefault(car, stream)
                self._first_look.pop(car, None)
                if fetched:                             # (the first look counts as a pull if it brought any)
                    self._stream(car, stream).pulls += 1
            elif status.stream != stream:               # the car has a new spool: move on to it
                if self.current.get(car) == stream:
                    self._switch(car, status.stream)
                stream, first, last = status.stream, self._stream(car, status.stream).seqs.next, None
                continue
            target = status.next if last is None else min(last + 1, status.next)
            self._skip_missing(car, stream, first, min(status.upto, target), replied.get(stream, CarSeqs()))
            if status.upto >= target:
                return
            first = status.upto

    def _skip_missing(self, car: str, stream: str, first: int, upto: int, replied: CarSeqs) -> None:
        """The reply covered [first, upto): what is still missing there and was not among
        its batches (`replied`: a batch the sink refused is still in the spool) is not in
        the spool."""
        st = self._stream(car, stream)
        with self._lock:
            gone = [part for a, b in st.seqs.fresh(first, upto) for part in replied.fresh(a, b)]
            for a, b in gone:
                st.seqs.mark(a, b)
                st.seqs.skipped += b - a
                self._stored_more(st)
                log.warning("experience receiver: %s seqs %d-%d are no longer in the actor's spool "
                            "(skipped, %d so far)", car, a, b - 1, st.seqs.skipped)

    def _sync_idle_cars(self) -> None:
        now = time.monotonic()
        for car, tried in list(self._first_look.items()):
            if car in self.current:                 # a live batch told its stream meanwhile
                del self._first_look[car]
            elif now - tried >= self.sync_every_s:
                self._first_look[car] = now
                self._pull(car, None, 0)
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
        `acknowledge` sent.  Called after every message, so it scans the streams only when
        one may be due: after `ack_every_s`, a store (`_stored_more`) or a `drain`."""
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
                for k, v in (("streams", 1), ("stored", st.seqs.stored), ("skipped", st.seqs.skipped),
                             ("duplicates", st.duplicates), ("pulls", st.pulls)):
                    c[k] += v
                if stream == self.current.get(car):
                    c.update(next=st.seqs.next, above=[list(r) for r in st.seqs.above], acked=st.acked)
        return {"batches_received": self.batches_received, "queue_drops": self.queue_drops,
                "queued": self._queue.qsize(), "sink_errors": self.sink_errors, "rejected": self.rejected.as_dict(),
                "cars": cars, "stored": sum(c["stored"] for c in cars.values()),
                "skipped": sum(c["skipped"] for c in cars.values())}
