"""The actor's policy link: receive, validate, and offer new weights for a swap between
control steps.

    policies = PolicySubscriber(session, CarKeys("lab", "car1"), current=weights)
    policies.fetch_latest(timeout=2.0)     # at start: the learner's current policy, if any
    ...
    new = policies.take()                  # in the loop, between steps: a NumpyPolicy or None
    if new is not None:
        policy = new

Weights arrive on a Zenoh callback thread, which validates them (size, schema,
architecture, shapes, finite values, sha256, and a version newer than any accepted
before: older and replayed versions are refused), builds the `NumpyPolicy`, and
publishes it by one reference assignment.  `take()` only reads that reference: the
control loop never waits for the network and never takes a lock.  Bad messages are
counted by reason (`rejected`).

Latency: each message carries the learner's wall-clock time of `publish`; `take()`
records publish->in-use for pushed weights (`in_use_latency_ms`), the callback
publish->received (`receive_latency_ms`).  Across two machines these need synchronised
clocks (NTP/chrony).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from dataclasses import dataclass

import zenoh

from shared.keys import CarKeys
from shared.messages import MessageError, Rejections, VersionGate, decode_policy
from shared.policy import NumpyPolicy, PolicyWeights, policy_kind

log = logging.getLogger("viable.policy")


@dataclass(frozen=True, eq=False)
class ReceivedPolicy:
    policy: NumpyPolicy
    weights: PolicyWeights
    published_at: float         # learner's clock
    pushed: bool                # False: fetched from policy/latest


class PolicySubscriber:
    def __init__(self, session: zenoh.Session, keys: CarKeys, *, current: PolicyWeights | None = None,
                 like: NumpyPolicy | None = None, history: int = 1000):
        """`like`: accept only policies that take and give what this one does (the same
        observation size and actions: a steering car refuses a racing policy)."""
        self.session, self.keys, self.like = session, keys, like
        self.gate = VersionGate(current.version if current is not None else -1)
        self.rejected = Rejections("policy")
        self.received = 0
        self._accept_lock = threading.Lock()            # between zenoh threads; never the control loop
        self._newest: ReceivedPolicy | None = None
        self._taken: ReceivedPolicy | None = None
        self.receive_latency_ms: collections.deque = collections.deque(maxlen=history)
        self.in_use_latency_ms: collections.deque = collections.deque(maxlen=history)
        self._sub = session.declare_subscriber(keys.policy, lambda s: self._accept(s.payload.to_bytes(), True))

    def _accept(self, payload: bytes, pushed: bool) -> bool:
        now = time.time()
        with self._accept_lock:
            self.received += 1
            try:
                msg = decode_policy(payload, self.gate)
                policy = NumpyPolicy(msg.weights)
                self._check_like(msg.weights)
                self.gate.accept(msg.weights.version)
            except MessageError as e:
                self.rejected.count(e, self.keys.policy)
                return False
            except ValueError as e:                     # NumpyPolicy's own validation
                self.rejected.count(MessageError("field", str(e)), self.keys.policy)
                return False
            if pushed:
                self.receive_latency_ms.append(1000.0 * (now - msg.published_at))
            self._newest = ReceivedPolicy(policy, msg.weights, msg.published_at, pushed)
        return True

    def _check_like(self, weights: PolicyWeights) -> None:
        like = self.like
        if like is None:
            return
        got, want = weights.architecture["layers"][0], like.obs_size
        if policy_kind(weights) != policy_kind(like.weights) or got != want:
            raise MessageError("shape", f"a {policy_kind(weights)} policy of {got} inputs; this car drives a "
                                        f"{policy_kind(like.weights)} one of {want}")

    def fetch_latest(self, timeout: float = 2.0) -> bool:
        """Ask the learner's `policy/latest`; True if newer valid weights came back.
        Returns within `timeout` (at once when no learner is reachable)."""
        got = False
        try:
            for reply in self.session.get(self.keys.policy_latest, timeout=timeout):
                if reply.ok is not None:
                    got = self._accept(reply.ok.payload.to_bytes(), pushed=False) or got
        except zenoh.ZError as e:
            log.warning("policy subscriber: policy/latest query failed: %s", e)
        return got

    def take(self) -> NumpyPolicy | None:
        """The newest valid policy if it is newer than the last one taken, else None.
        For the control loop: one attribute read, no lock."""
        newest = self._newest
        if newest is None or newest is self._taken:
            return None
        self._taken = newest
        if newest.pushed:
            self.in_use_latency_ms.append(1000.0 * (time.time() - newest.published_at))
        return newest.policy

    @property
    def version(self) -> int:
        """The version of the last policy taken (-1: none)."""
        return self._taken.weights.version if self._taken is not None else -1

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()

    def __enter__(self) -> "PolicySubscriber":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict:
        return {"received": self.received, "accepted_version": self.gate.current, "in_use_version": self.version,
                "rejected": self.rejected.as_dict()}
