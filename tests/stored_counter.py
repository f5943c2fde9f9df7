"""A sink that counts every (car, stream, seq) it stores: the tests' evidence for "every
transition stored exactly once"."""

from __future__ import annotations

import threading
from typing import Callable

from shared.messages import ExperienceBatch


class StoredCounter:
    """A sink (or a wrapper around one) that counts how often each (car, stream, seq) was
    stored: the evidence for "every transition stored exactly once"."""

    def __init__(self, sink: Callable[[ExperienceBatch], None] | None = None):
        self.sink = sink
        self.counts: dict[tuple[str, str, int], int] = {}
        self._lock = threading.Lock()

    def __call__(self, batch: ExperienceBatch) -> None:
        if self.sink is not None:
            self.sink(batch)
        with self._lock:
            for seq in range(batch.seq, batch.end):
                key = (batch.car, batch.stream, seq)
                self.counts[key] = self.counts.get(key, 0) + 1

    def _of(self, car: str, stream: str | None = None) -> dict[tuple[str, int], int]:
        with self._lock:
            return {(st, seq): c for (k, st, seq), c in self.counts.items()
                    if k == car and (stream is None or st == stream)}

    def report(self, car: str) -> tuple[int, int]:
        """(distinct transitions stored, transitions stored more than once) for one car."""
        mine = self._of(car)
        return len(mine), sum(c > 1 for c in mine.values())

    def streams(self, car: str) -> list[str]:
        return sorted({st for st, _ in self._of(car)})

    def seqs(self, car: str, stream: str | None = None) -> list[int]:
        return sorted(seq for _, seq in self._of(car, stream))

    def exactly_once(self, car: str, n: int, stream: str | None = None) -> bool:
        """Seqs 0..n-1 of `car`'s stream (its only one, if not named) were each stored
        once, and nothing else."""
        if stream is None:
            streams = self.streams(car)
            if len(streams) != 1:
                return False
            stream = streams[0]
        mine = self._of(car, stream)
        return sorted(seq for _, seq in mine) == list(range(n)) and all(c == 1 for c in mine.values())
