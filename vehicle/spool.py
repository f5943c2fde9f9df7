"""A bounded on-disk spool of experience batches the learner has not acknowledged yet.

The experience sender writes every batch here before publishing it, so a learner
restart or a link drop loses nothing: the learner pulls what it misses back through
the actor's `experience/replay` queryable, and acknowledges what it stored, which
deletes it here.  The spool survives an actor restart: it reloads its batches and
continues numbering after the highest seq it ever assigned.

Files (one directory per car):
    <seq:020d>-<n:06d>.batch   one encoded experience batch (seqs seq .. seq+n-1)
    state.json                 {"stream", "next_seq", "acked", "lost_batches", "lost_transitions"}
Each is written atomically (write a temporary file, fsync, rename, fsync the directory),
so a crash leaves either the old or the new file, never a torn one.  Batches are
verified (decoded) on load; a corrupt one is removed and counted.

Seqs count within a `stream`, a random id the spool takes when it starts empty and
keeps while it exists.  If the directory is wiped, numbering restarts at 0 in a new
stream, and the learner, which tracks seqs per stream, stores the new data instead of
taking it for what it already has.

When full (`max_batches` or `max_bytes`) the oldest unacknowledged batch is dropped and
its transitions are counted in `lost_transitions`: loss is reported, never silent.  If
the disk refuses a write (full, gone), the batch is kept in memory instead, within the
same bounds, and counted in `write_errors`: it can still be replayed, but not after a
restart.

Not thread-safe: one thread (the sender's) owns it.  It does disk I/O and fsyncs, so it
must never be called from the control loop.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

from shared.messages import MessageError, decode_experience, is_stream_id, new_stream_id

log = logging.getLogger("viable.spool")

_BATCH = re.compile(r"(\d{20})-(\d{6})\.batch")
STATE = "state.json"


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


def write_atomic(path: Path, data: bytes) -> None:
    """Write, fsync, rename, fsync the directory."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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
        self.lost_batches = 0
        self.lost_transitions = 0
        self.corrupt = 0
        self.write_errors = 0
        self._in_memory: dict[int, bytes] = {}     # seq -> payload the disk refused
        self._load()

    # -- start-up -----------------------------------------------------------------------

    def _load(self) -> None:
        state = self._read_state()
        self.stream = state.get("stream", "")
        self.next_seq = state.get("next_seq", 0)
        self.acked = state.get("acked", -1)
        self.lost_batches = state.get("lost_batches", 0)
        self.lost_transitions = state.get("lost_transitions", 0)
        for tmp in self.dir.glob("*.tmp"):              # a write that never reached its rename
            tmp.unlink()
        found = []
        for path in sorted(self.dir.glob("*.batch")):
            m = _BATCH.fullmatch(path.name)
            entry = SpooledBatch(int(m.group(1)), int(m.group(2)), path.stat().st_size) if m else None
            if entry is None or not self._verify(path, entry):
                self.corrupt += 1
                log.warning("spool %s: removed corrupt batch file %s", self.dir, path.name)
                path.unlink()
                continue
            found.append(entry)
        found.sort(key=lambda b: b.seq)
        for b in found:
            if b.end - 1 <= self.acked:                 # acknowledged, but the delete was lost
                (self.dir / b.name).unlink()
                continue
            self.batches.append(b)
            self.bytes += b.size
            self.next_seq = max(self.next_seq, b.end)
        if not self.stream:                             # a new spool (or its state was lost with no batches)
            self.stream, self.next_seq, self.acked = new_stream_id(), 0, -1
        self._write_state()

    def _read_state(self) -> dict:
        path = self.dir / STATE
        if not path.exists():
            return {}
        try:
            state = json.loads(path.read_text())
            if not isinstance(state, dict) or not is_stream_id(state.get("stream")):
                raise ValueError("no valid stream id")
            if not all(isinstance(state.get(k, 0), int) for k in ("next_seq", "acked", "lost_batches",
                                                                    "lost_transitions")):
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
            batch = decode_experience(path.read_bytes())
        except (MessageError, OSError):
            return False
        if batch.seq != entry.seq or batch.n != entry.n or (self.car is not None and batch.car != self.car):
            return False
        if not self.stream:
            self.stream = batch.stream
        return batch.stream == self.stream

    def _write_state(self) -> None:
        self._write(self.dir / STATE, json.dumps({
            "stream": self.stream, "next_seq": self.next_seq, "acked": self.acked,
            "lost_batches": self.lost_batches, "lost_transitions": self.lost_transitions}).encode())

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
        if not self._write(self.dir / entry.name, payload):
            self._in_memory[seq] = payload
        self.batches.append(entry)
        self.bytes += entry.size
        self.next_seq = max(self.next_seq, entry.end)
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
        out = []
        for b in self.batches:
            if b.end <= first:
                continue
            if b.seq > last or (limit is not None and len(out) >= limit):
                break
            payload = self._in_memory.get(b.seq)
            try:
                out.append((b, payload if payload is not None else (self.dir / b.name).read_bytes()))
            except OSError as e:                        # deleted under us: report, carry on
                log.warning("spool %s: cannot read %s: %s", self.dir, b.name, e)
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
                "corrupt_files": self.corrupt, "write_errors": self.write_errors}
