"""The actor's experience link: the control loop hands over transitions, a sender
thread does everything that can wait (batching, the spool's fsyncs, the network).

    sender = ExperienceSender(session, CarKeys("lab", "car1"), Spool(dir))
    sender.start()
    ...  sender.put(transition)      # in the 10 Hz loop: an append to a bounded deque
    sender.close()

`put` never blocks and takes no lock: when the deque is full (the sender thread is
stuck behind a stalled link) the oldest transition is dropped and counted; it also
stores the running count in the spool's memory-mapped `produced` counter, so a restart
after a kill can count what had not reached the spool.  The sender
thread groups transitions into batches (`batch_size` of them, or whatever has waited
`max_delay_s`), numbers them, writes them to the spool, and publishes them with a
reliable, blocking publisher, so a congested link slows this thread only.  Dropped
transitions get seqs too (`Spool.skip`), so the learner sees and counts the gap.  It also
applies the learner's acks (deleting the durably acknowledged batches from the spool;
an ack's `stored`, how far the learner's replay holds the stream, only sets
`in_flight`, what a flow-controlled simulated car paces itself by), serves the
`experience/replay` queryable from the spool (the learner pulls what it lacks; the
sender never guesses), and holds the actor's liveliness token `<car>/alive/actor`.
Zenoh callbacks only append to deques; the spool is touched by this thread alone.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from typing import Callable

import zenoh

from shared.keys import CarKeys
from shared.messages import (ExperienceBatch, MessageError, Rejections, ReplayStatus, decode_ack,
                             encode_experience, encode_replay_status)
from shared.presence import announce
from vehicle.spool import Spool

log = logging.getLogger("viable.experience")

MSGPACK = zenoh.Encoding("application/msgpack")


class ExperienceSender:
    def __init__(self, session: zenoh.Session, keys: CarKeys, spool: Spool, *, batch_size: int = 20,
                 max_delay_s: float = 0.1, queue_size: int = 10_000, replay_limit: int = 256, tick_s: float = 0.01,
                 drop_publish: Callable[[int], bool] | None = None):
        """`drop_publish(seq) -> True` skips publishing that batch (it is still spooled):
        a test hook that stands in for a lost message."""
        self.session, self.keys, self.spool = session, keys, spool
        self.batch_size, self.max_delay_s = batch_size, max_delay_s
        self.replay_limit, self.tick_s = replay_limit, tick_s
        self.drop_publish = drop_publish
        self._queue: collections.deque = collections.deque(maxlen=queue_size)
        self._puts = 0              # written by the control loop only
        self._taken = 0             # written by the sender thread only
        self._skipped = 0           # drops given seqs (sender thread)
        self._base = spool.next_seq             # the seq of the first transition put
        self._produced = spool.produced_counter()
        self._oldest_at = 0.0       # when the oldest waiting transition arrived (sender thread)
        self._stored = spool.acked  # the highest seq the learner said it stored (sender thread)
        self._acks: collections.deque = collections.deque()      # from the ack callback
        self._queries: collections.deque = collections.deque()   # from the replay queryable
        self.rejected = Rejections("ack")
        self.batches_published = self.replays_served = self.publish_errors = 0
        self._stop = threading.Event()
        self._flush_on_stop = True
        self._thread = threading.Thread(target=self._run, name=f"experience-sender-{keys.car}", daemon=True)
        self._pub = session.declare_publisher(keys.experience, encoding=MSGPACK,
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE,
                                              priority=zenoh.Priority.DATA)
        self._ack_sub = session.declare_subscriber(keys.ack, lambda s: self._acks.append(s.payload.to_bytes()))
        self._replay = session.declare_queryable(keys.experience_replay, self._queries.append, complete=True)
        self._token = None

    # -- the control loop's side --------------------------------------------------------

    def put(self, transition) -> None:
        """Queue one transition (see `shared.messages.Transition`).  Never blocks."""
        self._queue.append(transition)
        self._puts += 1
        if self._produced is not None:
            self._produced.set(self._base + self._puts)

    @property
    def queued(self) -> int:
        """Transitions waiting for the sender thread."""
        return len(self._queue)

    @property
    def in_flight(self) -> int:
        """Transitions put but not yet stored at the learner (as its last ack said): in
        the queue, the spool, on the wire or in the learner's queues.  Read by the
        control loop without a lock (two int reads)."""
        return max(0, self._base + self._puts - 1 - self._stored)

    @property
    def listening(self) -> bool:
        """Whether a learner's subscriber matches the experience key now."""
        return self._pub.matching_status.matching

    @property
    def dropped(self) -> int:
        """Transitions dropped from the in-memory queue because it was full (never spooled).
        (`_puts` is read before the queue's length, so a concurrent put can only make this
        lag, never overcount.)"""
        return max(0, self._puts - self._taken - len(self._queue))

    # -- lifecycle ----------------------------------------------------------------------

    def start(self) -> "ExperienceSender":
        self._thread.start()
        self._token = announce(self.session, self.keys.alive_actor)     # learners pull on seeing it
        return self

    def close(self, flush: bool = True, timeout: float = 5.0) -> None:
        """Stop the thread (first batching and spooling what is queued, if `flush`) and
        undeclare; the session stays open (its owner closes it)."""
        self._flush_on_stop = flush
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if self._thread.is_alive():                     # stuck in a blocking put: the session's close ends it
            log.warning("experience sender: still blocked on the network after %.1f s; leaving it to the "
                        "session's close", timeout)
            return
        for entity in (self._token, self._replay, self._ack_sub, self._pub):
            if entity is not None:
                with contextlib.suppress(zenoh.ZError):     # the session was closed first
                    entity.undeclare()
        while self._queries:                            # finalize queries nobody will answer
            self._queries.popleft().drop()
        if self._produced is not None:
            self._produced.close()

    def __enter__(self) -> "ExperienceSender":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the sender thread --------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:                           # keep sending whatever happens
                log.exception("experience sender: unexpected error (continuing)")
            self._stop.wait(self.tick_s)
        if self._flush_on_stop:
            try:
                while self._queue:
                    self._send_batch()
                self._skip_dropped()
            except Exception:
                log.exception("experience sender: flush at close failed")

    def _tick(self) -> None:
        self._apply_acks()
        self._serve_queries()
        now = time.monotonic()
        if self._queue and not self._oldest_at:
            self._oldest_at = now
        while len(self._queue) >= self.batch_size or (self._queue and now - self._oldest_at >= self.max_delay_s):
            self._send_batch()
            self._oldest_at = now if self._queue else 0.0

    def _skip_dropped(self) -> None:
        """Give the transitions dropped from the full queue seqs of their own (see the spool)."""
        n = self.dropped - self._skipped
        if n > 0:
            self.spool.skip(n)
            self._skipped += n

    def _send_batch(self) -> None:
        self._skip_dropped()
        items = []
        while self._queue and len(items) < self.batch_size:
            items.append(self._queue.popleft())
        self._taken += len(items)
        if not items:
            return
        seq = self.spool.allocate(len(items))
        payload = encode_experience(ExperienceBatch.from_transitions(self.keys.car, self.spool.stream, seq, items,
                                                                     time.time()))
        self.spool.append(seq, len(items), payload)      # on disk, or in memory if the disk refuses
        self._publish(seq, payload)

    def _publish(self, seq: int, payload: bytes) -> None:
        if self.drop_publish is not None and self.drop_publish(seq):
            return
        try:
            self._pub.put(payload)
            self.batches_published += 1
        except zenoh.ZError as e:                       # the batch is in the spool: a replay recovers it
            self.publish_errors += 1
            log.warning("experience sender: publish of seq %d failed: %s", seq, e)

    def _apply_acks(self) -> None:
        highest = stored = None
        while self._acks:
            try:
                ack = decode_ack(self._acks.popleft())
            except MessageError as e:
                self.rejected.count(e, self.keys.ack)
                continue
            if ack.car != self.keys.car:
                self.rejected.count(MessageError("car", f"ack for {ack.car!r}"), self.keys.ack)
                continue
            if ack.stream != self.spool.stream:         # for this car's earlier spool: nothing to delete
                self.rejected.count(MessageError("stream", f"ack for stream {ack.stream}"), self.keys.ack)
                continue
            highest = ack.seq if highest is None else max(highest, ack.seq)
            stored = ack.stored if stored is None else max(stored, ack.stored)
        if highest is not None and highest > self.spool.acked:
            self.spool.ack(highest)
        if stored is not None and stored > self._stored:
            self._stored = min(stored, self.spool.next_seq - 1)     # never beyond what was assigned

    def _serve_queries(self) -> None:
        while self._queries:
            query = self._queries.popleft()
            try:
                self._answer(query)
            except Exception as e:
                log.warning("experience sender: replay query failed: %s", e)
            finally:
                query.drop()

    def _answer(self, query: zenoh.Query) -> None:
        """Reply with the spooled batches overlapping [from, to] (at most `limit`), then a
        ReplayStatus saying which seqs the reply covers.  A query for another `stream`
        (this car's earlier spool) gets the status alone."""
        params, spool = query.parameters, self.spool
        first = _param_int(params, "from", 0)
        last = _param_int(params, "to", spool.next_seq - 1)
        limit = max(1, min(_param_int(params, "limit", self.replay_limit), self.replay_limit))
        asked = params.get("stream")
        batches = spool.get_range(first, last, limit) if asked in (None, spool.stream) else []
        for _, payload in batches:
            query.reply(query.key_expr, payload, encoding=MSGPACK)
        if asked not in (None, spool.stream):
            upto = 0
        elif len(batches) < limit or batches[-1][0].end > last:
            upto = min(last + 1, spool.next_seq)
        else:
            upto = batches[-1][0].end
        status = ReplayStatus(self.keys.car, spool.stream, spool.first_seq, spool.next_seq, max(upto, 0))
        query.reply(query.key_expr, encode_replay_status(status), encoding=MSGPACK)
        self.replays_served += 1

    def stats(self) -> dict:
        return {"transitions_put": self._puts, "queued": len(self._queue), "dropped_queue_full": self.dropped,
                "in_flight": self.in_flight, "stored_seq": self._stored, "batches_published": self.batches_published,
                "replays_served": self.replays_served, "publish_errors": self.publish_errors,
                "acks_rejected": self.rejected.as_dict(), **{f"spool_{k}": v for k, v in self.spool.stats().items()}}


def _param_int(params: zenoh.Parameters, name: str, default: int) -> int:
    value = params.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise MessageError("range", f"query parameter {name}={value!r} is not an integer") from None
