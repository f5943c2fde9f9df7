"""Helpers for the transport tests: sample transitions, batches and weights; Zenoh
sessions on explicit unix-socket endpoints under a test's tmp_path (multicast scouting
off, shared memory off, always closed)."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np
import zenoh

from shared.messages import ExperienceBatch, Transition
from shared.policy import PolicyWeights, layer_names, mlp_architecture
from shared.zenoh_session import make_config


def make_transitions(n, seed=0, obs_dim=20, first_version=0):
    rng = np.random.default_rng(seed)
    return [Transition(obs=rng.random(obs_dim, dtype=np.float32), action=float(rng.uniform(-0.4, 0.4)),
                       reward=float(-(i % 7 == 6)), next_obs=rng.random(obs_dim, dtype=np.float32),
                       terminal=i % 7 == 6, intervened=i % 7 == 6, lap=i == 3,
                       policy_version=first_version + i // 5)
            for i in range(n)]


STREAM = "0123456789abcdef"


def make_batch(n=20, seq=100, car="car1", seed=0, stream=STREAM):
    return ExperienceBatch.from_transitions(car, stream, seq, make_transitions(n, seed), sent_at=1234.5)


def make_weights(version=3, seed=0):
    rng = np.random.default_rng(seed)
    arch = mlp_architecture()
    return PolicyWeights(version, arch, {name: rng.normal(0, 0.1, shape).astype(np.float32)
                                         for name, shape in layer_names(arch)})


def endpoint(tmp_path: Path, name: str = "z") -> str:
    return f"unixsock-stream/{tmp_path / (name + '.sock')}"


def listen_config(tmp_path: Path, name: str = "z") -> zenoh.Config:
    return make_config(listen=[endpoint(tmp_path, name)])


def connect_config(tmp_path: Path, name: str = "z") -> zenoh.Config:
    return make_config(connect=[endpoint(tmp_path, name)])


@contextlib.contextmanager
def sessions(tmp_path: Path, n_connecting: int = 1, name: str = "z"):
    """A listening session and `n_connecting` sessions connected to it; all closed at exit."""
    opened = []
    try:
        opened.append(zenoh.open(listen_config(tmp_path, name)))
        for _ in range(n_connecting):
            opened.append(zenoh.open(connect_config(tmp_path, name)))
        wait_until(lambda: all(s.info.peers_zid() for s in opened), what="sessions to connect")
        yield opened
    finally:
        for s in reversed(opened):
            s.close()


def wait_until(condition, timeout: float = 10.0, what: str = "condition", poll: float = 0.005):
    """Poll `condition()` until true; fail the test after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def learner_process(endpoint_: str, conn) -> None:
    """A learner in its own (spawned) process: an experience receiver whose sink counts
    every (car, seq); answers "count" with {car: (stored, stored more than once)}."""
    from learner.experience_receiver import ExperienceReceiver
    from stored_counter import StoredCounter
    from shared.keys import FleetKeys
    from shared.zenoh_session import session

    counter = StoredCounter()
    with session(make_config(listen=[endpoint_])) as s:
        with ExperienceReceiver(s, FleetKeys("lab"), counter, obs_dim=None, sync_every_s=1.0):
            conn.send("ready")
            while conn.recv() == "count":
                conn.send({car: counter.report(car) for car in {c for c, _, _ in list(counter.counts)}})
