"""A bounded on-disk spool of experience batches the learner has not acknowledged yet.

The experience sender writes every batch here before publishing it, so a learner
restart or a link drop loses nothing: the learner pulls what it misses back through
the actor's `experience/replay` queryable, and acknowledges what it stored, which
deletes it here.  The spool survives an actor restart: it reloads its batches and
continues numbering after the highest seq it ever assigned.

Files (one directory per car):
    <seq:020d>-<n:06d>.batch   one encoded experience batch (seqs seq .. seq+n-1) and the
                               sha256 of it (32 bytes at the end)
    state.json                 {"stream", "next_seq", "acked", loss counters}
    produced                   how many transitions the control loop handed over (below)
Batches and the state are written atomically (`shared.atomic.write_atomic`: write,
fsync, rename, fsync the directory), so a crash leaves either the old or the new file,
never a torn one.  Batches are verified on load and when replayed (the sha256, then a
full decode); a corrupt one is removed and counted, its transitions as lost.

Seqs count within a `stream`, a random id the spool takes when it starts empty and
keeps while it exists.  If the directory is wiped, numbering restarts at 0 in a new
stream, and the learner, which tracks seqs per stream, stores the new data instead of
taking it for what it already has.

When full (`max_batches` or `max_bytes`) the oldest unacknowledged batch is dropped and
its transitions are counted in `lost_transitions`: loss is reported, never silent.  If
the disk refuses a write (full, gone), the batch is kept in memory instead, within the
same bounds, and counted in `write_errors`: it can still be replayed, but not after a
restart.

Seqs number every transition the control loop produced, also the ones that never got
here: transitions the sender dropped from its full queue, and those still in its queue
when the process was killed, are skipped over (`skip`) and counted in `unspooled`.  The
learner sees them as a gap the spool cannot fill and counts them as skipped, so every
loss shows at both ends.  The killed process's count comes from `produced`, an 8-byte
counter the control loop updates through a memory map (a store to memory: no system
call, no waiting on the disk) that outlives the process.

Not thread-safe: one thread (the sender's) owns it.  It does disk I/O and fsyncs, so it
must never be called from the control loop.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import mmap
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.atomic import write_atomic
from shared.messages import MessageError, decode_experience, is_stream_id, new_stream_id

log = logging.getLogger("viable.spool")

_BATCH = re.compile(r"(\d{20})-(\d{6})\.batch")
STATE = "state.json"
PRODUCED = "produced"
_DIGEST = 32                                        # sha256 bytes after each batch
_COUNTERS = ("next_seq", "acked", "lost_batches", "lost_transitions", "unspooled")


@dataclass(frozen=True)
class SpooledBatch:
    seq: int
    n: int
    size: int

    @property
    def end(self) -> int:
        return self.seq + self.n

    @property
    def name(self) -> str:
        return f"{self.seq:020d}-{self.n:06d}.batch"


def _sealed(payload: bytes) -> bytes:
    return payload + hashlib.sha256(payload).digest()


def _unsealed(data: bytes) -> bytes | None:
    """The batch in a file's bytes, or None if its sha256 does not match."""
    payload = data[:-_DIGEST]
    if len(data) > _DIGEST and hashlib.sha256(payload).digest() == data[-_DIGEST:]:
        return payload
    return None


class ProducedCounter:
    """The number of transitions the control loop handed over in a stream, kept in a
    memory-mapped file (the stream id, then an int64): `set` is a store to memory the
    kernel writes back by itself, so it costs the control loop nothing, and it survives
    the process being killed (not a power cut: then it may be a little behind)."""

    SIZE = 24

    def __init__(self, path: Path, stream: str, value: int):
        with open(path, "a+b") as f:
            f.truncate(self.SIZE)
            self._map = mmap.mmap(f.fileno(), self.SIZE)
        self._map[:16] = stream.encode()
        self._value = np.frombuffer(self._map, dtype="<i8", count=1, offset=16)
        self.set(value)

    def set(self, value: int) -> None:
        self._value[0] = value

    @staticmethod
    def read(path: Path, stream: str) -> int | None:
        """The count left in `path` for `stream`, if any."""
        try:
            data = path.read_bytes()
        except OSError:
            return None
        if len(data) != ProducedCounter.SIZE or data[:16] != stream.encode():
            return None
        return int(np.frombuffer(data, dtype="<i8", count=1, offset=16)[0])

    def close(self) -> None:
        self._value = None
        with contextlib.suppress(BufferError):          # a view is still alive: the map goes with it
            self._map.close()


class Spool:
    def __init__(self, directory: str | Path, max_batches: int = 10_000, max_bytes: int = 256 << 20,
                 car: str | None = None):
        if max_batches < 1 or max_bytes < 1:
            raise ValueError("the spool needs room for at least one batch")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.max_batches, self.max_bytes, self.car = max_batches, max_bytes, car
        self.batches: list[SpooledBatch] = []       # ascending seq
        self.stream = ""
        self.bytes = 0
        self.next_seq = 0
        self.acked = -1
        self.lost_batches = self.lost_transitions = 0
        self.unspooled = 0                          # produced, but never reached the spool (see `skip`)
        self.corrupt = self.write_errors = 0
        self._in_memory: dict[int, bytes] = {}     # seq -> payload the disk refused
        self._load()

    # -- start-up -----------------------------------------------------------------------

    def _load(self) -> None:
        state = self._read_state()
        self.stream = state.get("stream", "")
        for k in _COUNTERS:                             # a counter the state lacks keeps __init__'s value
            setattr(self, k, state.get(k, getattr(self, k)))
        for tmp in self.dir.glob("*.tmp"):              # a write that never reached its rename
            tmp.unlink()
        for path in sorted(self.dir.glob("*.batch")):   # by name, which is by seq
            m = _BATCH.fullmatch(path.name)
            b = SpooledBatch(int(m.group(1)), int(m.group(2)), path.stat().st_size) if m else None
            if b is None or not self._verify(path, b):
                self.corrupt += 1
                log.warning("spool %s: removed corrupt batch file %s", self.dir, path.name)
                path.unlink()
                continue
            if b.end - 1 <= self.acked:                 # acknowledged, but the delete was lost
                path.unlink()
                continue
            self.batches.append(b)
            self.bytes += b.size
            self.next_seq = max(self.next_seq, b.end)
        if not self.stream:                             # a new spool (or its state was lost with no batches)
            self.stream, self.next_seq, self.acked = new_stream_id(), 0, -1
        produced = ProducedCounter.read(self.dir / PRODUCED, self.stream)
        if produced is not None and produced > self.next_seq:      # handed over, then the process died
            log.warning("spool %s: %d transitions were produced but not spooled before the actor stopped "
                        "(counted as lost)", self.dir, produced - self.next_seq)
            self.skip(produced - self.next_seq)
        self._write_state()

    def _read_state(self) -> dict:
        path = self.dir / STATE
        if not path.exists():
            return {}
        try:
            state = json.loads(path.read_text())
            if not isinstance(state, dict) or not is_stream_id(state.get("stream")):
                raise ValueError("no valid stream id")
            if not all(type(state.get(k, 0)) is int for k in _COUNTERS):
                raise ValueError("non-integer field")
            return state
        except (ValueError, OSError) as e:
            self.corrupt += 1
            log.warning("spool %s: ignoring unreadable %s (%s); the stream and seqs continue from the "
                        "stored batches, if any", self.dir, STATE, e)
            return {}

    def _verify(self, path: Path, entry: SpooledBatch) -> bool:
        """The file decodes, matches its name, this car and this spool's stream (the first
        good batch names the stream when the state file was lost)."""
        try:
            payload = self._payload(path.read_bytes())
            batch = decode_experience(payload) if payload is not None else None
        except (MessageError, OSError):
            return False
        if (batch is None or batch.seq != entry.seq or batch.n != entry.n
                or (self.car is not None and batch.car != self.car)):
            return False
        if not self.stream:
            self.stream = batch.stream
        return batch.stream == self.stream

    @staticmethod
    def _payload(data: bytes) -> bytes | None:
        """The batch in a file, if its sha256 matches (or, for a file written before batches
        carried one, if it is exactly one message: a damaged sealed file is never that)."""
        payload = _unsealed(data)
        if payload is None:
            with contextlib.suppress(MessageError):
                decode_experience(data)
                payload = data
        return payload

    def _write_state(self) -> None:
        self._write(self.dir / STATE, json.dumps({"stream": self.stream, **{k: getattr(self, k)
                                                                             for k in _COUNTERS}}).encode())

    def produced_counter(self) -> ProducedCounter | None:
        """The control loop's count of handed-over transitions (starting at `next_seq`),
        or None if the file cannot be made."""
        try:
            return ProducedCounter(self.dir / PRODUCED, self.stream, self.next_seq)
        except (OSError, ValueError) as e:
            log.warning("spool %s: no produced-transition counter (%s); a kill would lose up to a batch "
                        "uncounted", self.dir, e)
            return None

    def _write(self, path: Path, data: bytes) -> bool:
        try:
            write_atomic(path, data)
            return True
        except OSError as e:
            self.write_errors += 1
            if self.write_errors == 1 or self.write_errors % 1000 == 0:
                log.error("spool %s: cannot write %s (%s); keeping batches in memory (%d write errors)",
                          self.dir, path.name, e, self.write_errors)
            return False

    # -- the sender's calls -------------------------------------------------------------

    def allocate(self, n: int) -> int:
        """The first seq for a new batch of `n` transitions."""
        seq = self.next_seq
        self.next_seq += n
        return seq

    def append(self, seq: int, n: int, payload: bytes) -> None:
        """Store an encoded batch durably, making room by dropping the oldest if full."""
        entry = SpooledBatch(seq, n, len(payload))
        while self.batches and (len(self.batches) >= self.max_batches
                                or self.bytes + entry.size > self.max_bytes):
            self._drop_oldest()
        if not self._write(self.dir / entry.name, _sealed(payload)):
            self._in_memory[seq] = payload
        self.batches.append(entry)
        self.bytes += entry.size
        self.next_seq = max(self.next_seq, entry.end)
        self._write_state()

    def skip(self, n: int) -> None:
        """`n` transitions were produced but will never be spooled: give them seqs anyway,
        so the learner sees the gap and counts it."""
        if n > 0:
            self.next_seq += n
            self.unspooled += n
            self._write_state()

    def _drop_oldest(self) -> None:
        b = self.batches.pop(0)
        self.bytes -= b.size
        self.lost_batches += 1
        self.lost_transitions += b.n
        self._forget(b)
        log.warning("spool %s full: dropped unacknowledged seqs %d-%d (%d transitions lost so far)",
                    self.dir, b.seq, b.end - 1, self.lost_transitions)

    def ack(self, seq: int) -> int:
        """The learner stored everything up to `seq`: delete those batches.  Returns how
        many were deleted."""
        if seq <= self.acked:
            return 0
        self.acked = seq
        done = 0
        while self.batches and self.batches[0].end - 1 <= seq:
            b = self.batches.pop(0)
            self.bytes -= b.size
            self._forget(b)
            done += 1
        self._write_state()
        return done

    def _forget(self, b: SpooledBatch) -> None:
        if self._in_memory.pop(b.seq, None) is None:
            (self.dir / b.name).unlink(missing_ok=True)

    def get_range(self, first: int, last: int, limit: int | None = None) -> list[tuple[SpooledBatch, bytes]]:
        """The stored batches holding any seq in [first, last], oldest first (at most
        `limit` of them), with their encoded bytes."""
        out, damaged = [], []
        for b in self.batches:
            if b.end <= first:
                continue
            if b.seq > last or (limit is not None and len(out) >= limit):
                break
            payload = self._in_memory.get(b.seq)
            if payload is None:
                try:
                    payload = self._payload((self.dir / b.name).read_bytes())
                except OSError as e:
                    log.warning("spool %s: cannot read %s: %s", self.dir, b.name, e)
                if payload is None:
                    damaged.append(b)
                    continue
            out.append((b, payload))
        for b in damaged:                               # gone or damaged since it was written: lost, counted
            self.corrupt += 1
            self.lost_transitions += b.n
            self.batches.remove(b)
            self.bytes -= b.size
            (self.dir / b.name).unlink(missing_ok=True)
            log.warning("spool %s: batch %s is damaged; its %d transitions are lost", self.dir, b.name, b.n)
        if damaged:
            self._write_state()
        return out

    @property
    def first_seq(self) -> int:
        """The oldest seq still held (== next_seq when empty)."""
        return self.batches[0].seq if self.batches else self.next_seq

    def __len__(self) -> int:
        return len(self.batches)

    def stats(self) -> dict:
        return {"stream": self.stream, "batches": len(self.batches), "in_memory": len(self._in_memory),
                "bytes": self.bytes, "first_seq": self.first_seq, "next_seq": self.next_seq, "acked": self.acked,
                "lost_batches": self.lost_batches, "lost_transitions": self.lost_transitions,
                "unspooled": self.unspooled, "corrupt_files": self.corrupt, "write_errors": self.write_errors}
