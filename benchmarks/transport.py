"""Transport figures: codec cost, what the control loop pays to hand over experience,
and how fast new weights reach the car, over Zenoh between two processes.

    python benchmarks/transport.py [--baseline-s 10] [--healthy-s 30] [--stalled-s 15]
                                   [--absent-s 10] [--burst 20000]

Prints one JSON object.  The learner runs in a spawned process (experience receiver +
policy publisher) listening on TCP loopback with shared memory off; this process is the
actor: a 10 Hz loop that takes new weights, puts one transition and publishes
telemetry with a full scan each step, while the learner publishes a new version every
100 ms (+-30 ms jitter, so publish times are not locked to the loop's phase).

Phases:
  baseline          the same loop with do-nothing stand-ins and no Zenoh: the machine's
                    own timing noise, to read the other phases against;
  healthy           the link works;
  learner stalled   SIGSTOP, like a frozen laptop or a WiFi blackout, while a second car
                    on the same session streams full-scan observations, so the transmit
                    queue fills and the sender threads' blocking puts really wait (the
                    loop must not); after SIGCONT every transition of both cars must be
                    stored exactly once;
  burst             a third car puts transitions as fast as it can: the link's ingest
                    rate (bounded by the spool's fsync per batch);
  learner absent    the learner process has exited.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import multiprocessing as mp
import os
import platform
import signal
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.keys import FleetKeys                                   # noqa: E402
from shared.messages import (ExperienceBatch, Telemetry, Transition, decode_experience,   # noqa: E402
                             decode_policy, encode_experience, encode_policy)
from shared.policy import PolicyWeights, layer_names, mlp_architecture                 # noqa: E402

FLEET = FleetKeys("bench")
CAR = "car1"


def percentiles(samples_ms: list[float]) -> dict:
    a = np.asarray(samples_ms, dtype=float)
    if len(a) == 0:
        return {"n": 0}
    return {"n": int(len(a)), "p50": round(float(np.percentile(a, 50)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3)}


def transitions(n: int, seed: int = 0, obs_dim: int = 20) -> list[Transition]:
    rng = np.random.default_rng(seed)
    return [Transition(rng.random(obs_dim, dtype=np.float32), float(rng.uniform(-0.4, 0.4)), 0.0,
                       rng.random(obs_dim, dtype=np.float32), False, False, False, i // 10) for i in range(n)]


def weights(version: int) -> PolicyWeights:
    rng = np.random.default_rng(version)
    arch = mlp_architecture()
    return PolicyWeights(version, arch, {k: rng.normal(0, 0.1, s).astype(np.float32) for k, s in layer_names(arch)})


# ---------------------------------------------------------------------------------------
# Codec cost (in this process)


def best_us(fn, repeats: int = 7, number: int = 200) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - start) / number)
    return round(best * 1e6, 2)


def codec_figures() -> dict:
    out = {}
    for n in (20, 50):
        batch = ExperienceBatch.from_transitions(CAR, "0123456789abcdef", 0, transitions(n), time.time())
        payload = encode_experience(batch)
        out[f"experience_{n}"] = {"bytes": len(payload), "encode_us": best_us(lambda: encode_experience(batch)),
                                  "decode_us": best_us(lambda: decode_experience(payload))}
    w = weights(1)
    blob = encode_policy(w)
    out["policy_20_100_100_1"] = {"bytes": len(blob), "encode_us": best_us(lambda: encode_policy(w), number=50),
                                  "decode_validate_us": best_us(lambda: decode_policy(blob), number=50)}
    return out


# ---------------------------------------------------------------------------------------
# The learner process


def learner_main(endpoint: str, conn) -> None:
    """Receive experience (counting every seq), publish a new version every ~100 ms."""
    from learner.experience_receiver import ExperienceReceiver
    from tests.stored_counter import StoredCounter
    from learner.policy_publisher import PolicyPublisher
    from shared.zenoh_session import make_config, session

    counter = StoredCounter()

    with session(make_config(listen=[endpoint])) as s:
        with ExperienceReceiver(s, FLEET, counter, obs_dim=None, sync_every_s=1.0) as rx, PolicyPublisher(s, FLEET) as pub:
            stop = threading.Event()

            def publish_loop():
                rng, version = np.random.default_rng(1), 0
                while not stop.wait(0.1 + rng.uniform(-0.03, 0.03)):
                    version += 1
                    pub.publish(weights(version))

            t = threading.Thread(target=publish_loop, daemon=True)
            t.start()
            conn.send("ready")
            while True:
                cmd = conn.recv()
                if cmd[0] == "stats":
                    stored, twice = counter.report(cmd[1])
                    conn.send({"stored": stored, "stored_twice": twice,
                               "receiver": rx.stats()["cars"].get(cmd[1], {}), "published": pub.published})
                elif cmd[0] == "stop":
                    break
            stop.set()
            t.join()
    conn.send("closed")


# ---------------------------------------------------------------------------------------
# The actor (this process)


def control_loop(seconds: float, sender, policies, telemetry, source, stats: dict) -> None:
    """10 Hz: take new weights, put one transition, publish telemetry; record the cost of
    each call and the loop period."""
    scan = np.linspace(0.2, 10.0, 1080).astype(np.float32)
    period = 0.1
    next_t = time.perf_counter() + period
    last = None
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        time.sleep(max(0.0, next_t - time.perf_counter()))
        now = time.perf_counter()
        if last is not None:
            stats["period_ms"].append((now - last) * 1e3)
        last = now
        next_t += period
        t0 = time.perf_counter()
        policies.take()
        t1 = time.perf_counter()
        sender.put(next(source))
        t2 = time.perf_counter()
        telemetry.publish(Telemetry(CAR, stats["steps"], time.time(), (0.0, 0.0, 0.0), 2.0, 0.1, 0.1, False,
                                    policies.version, scan=scan, scan_angle_min=-2.35,
                                    scan_angle_increment=4.7 / 1080))
        t3 = time.perf_counter()
        stats["take_us"].append((t1 - t0) * 1e6)
        stats["put_us"].append((t2 - t1) * 1e6)
        stats["telemetry_us"].append((t3 - t2) * 1e6)
        stats["queued"].append(sender.queued)
        stats["steps"] += 1


class NoTransport:
    """Stands in for the sender, the subscriber and the telemetry publisher with the
    cheapest possible calls: the loop's cost and jitter without any network piece."""

    version = -1
    queued = 0

    def __init__(self):
        self.items = collections.deque(maxlen=1000)

    def put(self, item) -> None:
        self.items.append(item)

    def take(self):
        return None

    def publish(self, record) -> None:
        self.last = record


def new_phase() -> dict:
    return {"period_ms": [], "take_us": [], "put_us": [], "telemetry_us": [], "queued": [], "steps": 0}


def summarise(phase: dict) -> dict:
    return {"steps": phase["steps"], "control_period_ms": percentiles(phase["period_ms"]),
            "put_us": percentiles(phase["put_us"]), "take_us": percentiles(phase["take_us"]),
            "telemetry_record_and_publish_us": percentiles(phase["telemetry_us"])}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--healthy-s", type=float, default=30.0)
    ap.add_argument("--stalled-s", type=float, default=15.0)
    ap.add_argument("--absent-s", type=float, default=10.0)
    ap.add_argument("--baseline-s", type=float, default=10.0, help="the same loop with no Zenoh at all")
    ap.add_argument("--burst", type=int, default=20_000, help="transitions in the ingest burst (0: skip)")
    args = ap.parse_args()

    from shared.zenoh_session import make_config, session
    from vehicle.experience_sender import ExperienceSender
    from vehicle.policy_subscriber import PolicySubscriber
    from vehicle.spool import Spool
    from vehicle.telemetry import TelemetryPublisher

    baseline = new_phase()                                  # the machine's own jitter, no Zenoh yet
    control_loop(args.baseline_s, NoTransport(), NoTransport(), NoTransport(),
                 itertools.cycle(transitions(10)), baseline)

    result = {"benchmark": "transport", "python": platform.python_version(), "machine": platform.machine(),
              "cpus": os.cpu_count(), "link": "tcp loopback, two processes, shared memory off",
              "codec": codec_figures()}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    learner = ctx.Process(target=learner_main, args=(endpoint, child), daemon=True)
    learner.start()
    assert parent.recv() == "ready"
    source = itertools.cycle(transitions(1000))
    with tempfile.TemporaryDirectory() as spool_dir, session(make_config(connect=[endpoint])) as s:
        keys = FLEET.car(CAR)
        sender = ExperienceSender(s, keys, Spool(spool_dir), batch_size=10).start()
        policies = PolicySubscriber(s, keys)
        telemetry = TelemetryPublisher(s, keys).start()
        deadline = time.monotonic() + 10
        while not sender.listening and time.monotonic() < deadline:
            time.sleep(0.01)
        policies.fetch_latest(timeout=2.0)
        phases = {"baseline_no_zenoh": summarise(baseline)}

        healthy = new_phase()
        control_loop(args.healthy_s, sender, policies, telemetry, source, healthy)
        phases["healthy"] = summarise(healthy)
        phases["healthy"]["weights_receive_latency_ms"] = percentiles(list(policies.receive_latency_ms))
        phases["healthy"]["weights_in_use_latency_ms"] = percentiles(list(policies.in_use_latency_ms))
        phases["healthy"]["policy_versions_taken"] = len(policies.in_use_latency_ms)

        # The stall.  A second car on this session streams full-scan observations, so the
        # session's transmit queue fills and the sender threads' blocking puts really wait
        # (and, past Zenoh's 5 s block limit, the link is dropped and later re-established).
        bulk_dir = tempfile.TemporaryDirectory()
        bulk = ExperienceSender(s, FLEET.car("bulk"), Spool(bulk_dir.name), batch_size=20).start()
        bulk_stop = threading.Event()

        def stream_bulk():
            big = transitions(200, obs_dim=1080)
            i = 0
            while not bulk_stop.wait(0.005):
                bulk.put(big[i % 200])
                i += 1

        bulk_thread = threading.Thread(target=stream_bulk, daemon=True)
        bulk_thread.start()
        time.sleep(1.0)
        os.kill(learner.pid, signal.SIGSTOP)
        stalled = new_phase()
        control_loop(args.stalled_s, sender, policies, telemetry, source, stalled)
        phases["learner_stalled"] = summarise(stalled)
        os.kill(learner.pid, signal.SIGCONT)
        bulk_stop.set()
        bulk_thread.join()
        bulk_produced = bulk.stats()["transitions_put"]

        produced = healthy["steps"] + stalled["steps"]
        deadline = time.monotonic() + 60
        def learner_stats(car: str, until: int, timeout: float, poll: float) -> dict:
            deadline = time.monotonic() + timeout
            while True:
                parent.send(("stats", car))
                got = parent.recv()
                if got["stored"] >= until or time.monotonic() > deadline:
                    return got
                time.sleep(poll)

        start = time.monotonic()
        got = learner_stats(CAR, produced, 60, 0.1)         # recovery: until everything is stored
        got_bulk = learner_stats("bulk", bulk_produced, 60, 0.1)
        result["after_stall"] = {
            "stall_s": args.stalled_s, "all_stored_within_s": round(time.monotonic() - start, 2),
            "car": {"produced": produced, "stored": got["stored"], "stored_twice": got["stored_twice"],
                    "dropped_at_put": sender.dropped, "most_queued": max(stalled["queued"]),
                    "receiver_pulls": got["receiver"].get("pulls"),
                    "duplicates_cut": got["receiver"].get("duplicates")},
            "bulk_car": {"produced": bulk_produced, "stored": got_bulk["stored"],
                         "stored_twice": got_bulk["stored_twice"], "dropped_at_put": bulk.dropped,
                         "receiver_pulls": got_bulk["receiver"].get("pulls"),
                         "duplicates_cut": got_bulk["receiver"].get("duplicates")}}
        bulk.close()
        bulk_dir.cleanup()

        if args.burst:                                      # a second car, putting as fast as it can
            with tempfile.TemporaryDirectory() as burst_dir:
                fast = ExperienceSender(s, FLEET.car("burst"), Spool(burst_dir), batch_size=50,
                                        queue_size=args.burst).start()
                batch = transitions(args.burst, seed=9)
                while not fast.listening:
                    time.sleep(0.01)
                start = time.perf_counter()
                for t in batch:
                    fast.put(t)
                put_s = time.perf_counter() - start
                got = learner_stats("burst", args.burst, 120, 0.05)
                wall = time.perf_counter() - start
                fast.close()
            result["burst"] = {"transitions": args.burst, "batch_size": 50, "put_all_s": round(put_s, 4),
                               "stored": got["stored"], "stored_twice": got["stored_twice"], "wall_s": round(wall, 2),
                               "ingest_transitions_per_s": round(got["stored"] / wall)}

        parent.send(("stop",))
        assert parent.recv() == "closed"
        learner.join(10)
        absent = new_phase()
        control_loop(args.absent_s, sender, policies, telemetry, source, absent)
        phases["learner_absent"] = summarise(absent)
        result["phases"] = phases
        result["sender"] = sender.stats()
        telemetry.close()
        policies.close()
        sender.close()
    if learner.is_alive():
        learner.kill()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
