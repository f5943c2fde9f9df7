"""Who is there: Zenoh liveliness tokens for the actor and the learner (`alive/...`).

A token disappears at once when its process dies (the link closes) and after the lease
(10 s by default) when its host goes silent.  The car uses the learner's presence for
status only; it keeps driving safely, with the weights it has, either way.
"""

from __future__ import annotations

import threading
from typing import Callable

import zenoh


def announce(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare presence under `key` until the token is undeclared or the session closes."""
    return session.liveliness().declare_token(key)


class Presence:
    """The set of live tokens matching a key expression, kept up to date by a
    liveliness subscriber (with history, so tokens declared earlier count too)."""

    def __init__(self, session: zenoh.Session, key_expr: str,
                 on_change: Callable[[str, bool], None] | None = None):
        self.key_expr = key_expr
        self.on_change = on_change
        self._alive: frozenset[str] = frozenset()
        self._lock = threading.Lock()                   # between zenoh callback threads only
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, up = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self._alive = self._alive | {key} if up else self._alive - {key}
        if self.on_change is not None:
            self.on_change(key, up)

    @property
    def alive(self) -> frozenset[str]:
        """The live keys (a snapshot; reading it takes no lock)."""
        return self._alive

    def __bool__(self) -> bool:
        return bool(self._alive)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass
