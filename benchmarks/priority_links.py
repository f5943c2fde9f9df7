"""Does a weight push delay control traffic?  One link versus one link per priority band.

A rate-limited link stands in for the car's WiFi: a veth pair into a network namespace
with a 40 Mbit/s token bucket (tc tbf) each way, so it needs root and iproute2.  The
car (this process) runs a router, as zenoh-bridge-ros2dds does; the laptop (a process
in the namespace) connects to it as deploy/laptop.json5 does, and
- pushes 50 KB policy blobs back to back at DATA_LOW with BLOCK (the worst case:
  a learner that never stops publishing weights), and
- answers each small REAL_TIME `ping` from the car with a REAL_TIME `pong` -- control
  traffic going the same way as the weights.
The car measures the ping-pong round trip: idle, then under the push with one link,
then with two links (`?prio=1-5`, `?prio=6-7`).

  sudo python benchmarks/priority_links.py [--seconds 8]

Prints one JSON object (round trips in ms).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared.zenoh_session import make_config  # noqa: E402

CAR_IP, LAPTOP_IP, PORT = "10.231.7.1", "10.231.7.2", 7447
POLICY = 50_000           # bytes, about the paper's 20-100-100-1 actor in float32 with framing


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True)


class Link:
    """veth car <-> laptop namespace, 40 Mbit/s each way; removed on exit."""

    def __init__(self):
        tag = os.getpid() % 100000
        self.ns, self.car_dev, self.lap_dev = f"vbench{tag}", f"vbc{tag}", f"vbl{tag}"

    def __enter__(self):
        sh("ip", "netns", "add", self.ns)
        sh("ip", "link", "add", self.car_dev, "type", "veth", "peer", "name", self.lap_dev)
        sh("ip", "link", "set", self.lap_dev, "netns", self.ns)
        sh("ip", "addr", "add", f"{CAR_IP}/24", "dev", self.car_dev)
        sh("ip", "link", "set", self.car_dev, "up")
        ns = ("ip", "netns", "exec", self.ns)
        sh(*ns, "ip", "addr", "add", f"{LAPTOP_IP}/24", "dev", self.lap_dev)
        sh(*ns, "ip", "link", "set", self.lap_dev, "up")
        sh(*ns, "ip", "link", "set", "lo", "up")
        for prefix, dev in (((), self.car_dev), (ns, self.lap_dev)):
            sh(*prefix, "tc", "qdisc", "add", "dev", dev, "root", "tbf", "rate", "40mbit",
               "burst", "32kbit", "latency", "50ms")
        return self

    def __exit__(self, *exc):
        subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)
        subprocess.run(["ip", "link", "del", self.car_dev], capture_output=True)


def multi_link(config: zenoh.Config) -> zenoh.Config:
    config.insert_json5("transport/unicast/max_links", "4")
    return config


def laptop(links: int, push: bool, seconds: float) -> None:
    """The learner's side: answer pings, push weights."""
    if links == 1:
        endpoints = [f"tcp/{CAR_IP}:{PORT}"]
    else:
        endpoints = [f"tcp/{CAR_IP}:{PORT}?prio=1-5", f"tcp/{CAR_IP}:{PORT}?prio=6-7"]
    session = zenoh.open(multi_link(make_config("router", connect=endpoints, gossip=False)))
    try:
        pong = session.declare_publisher("bench/pong", priority=zenoh.Priority.REAL_TIME, express=True,
                                         congestion_control=zenoh.CongestionControl.DROP)
        session.declare_subscriber("bench/ping", lambda s: pong.put(s.payload.to_bytes()))
        weights = session.declare_publisher("bench/policy", priority=zenoh.Priority.DATA_LOW,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        blob = os.urandom(POLICY)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if push:
                weights.put(blob)
            else:
                time.sleep(0.05)
    finally:
        session.close()


def car(link: Link, links: int, push: bool, seconds: float) -> dict:
    """The car's side: a router; ping every 20 ms, time the pongs."""
    session = zenoh.open(multi_link(make_config("router", listen=[f"tcp/{CAR_IP}:{PORT}"], gossip=False)))
    rtts, sent, received = [], {}, [0]
    lock = threading.Lock()

    def on_pong(sample):
        seq = int(sample.payload.to_bytes())
        with lock:
            t = sent.pop(seq, None)
        if t is not None:
            rtts.append(time.perf_counter() - t)

    def on_policy(sample):
        received[0] += len(sample.payload)

    try:
        session.declare_subscriber("bench/pong", on_pong)
        session.declare_subscriber("bench/policy", on_policy)
        ping = session.declare_publisher("bench/ping", priority=zenoh.Priority.REAL_TIME, express=True,
                                         congestion_control=zenoh.CongestionControl.DROP)
        child = subprocess.Popen(["ip", "netns", "exec", link.ns, sys.executable, __file__, "--role", "laptop",
                                  "--links", str(links), "--seconds", str(seconds + 2)] + (["--push"] if push else []),
                                 cwd=ROOT)
        try:
            time.sleep(2.0)                        # connect, and let a push fill the queues
            n_links = len(session.info.links())
            received[0] = 0
            start = time.monotonic()
            seq = 0
            while time.monotonic() - start < seconds:
                with lock:
                    sent[seq] = time.perf_counter()
                ping.put(str(seq).encode())
                seq += 1
                time.sleep(0.02)
            elapsed = time.monotonic() - start
        finally:
            child.wait(timeout=30)
    finally:
        session.close()
    ms = np.array(rtts) * 1e3
    return {"links": n_links, "pings": seq, "pongs": len(rtts),
            "rtt_ms": {"median": round(float(np.median(ms)), 2), "p99": round(float(np.percentile(ms, 99)), 2),
                       "max": round(float(ms.max()), 2)} if len(ms) else None,
            "weights_mbit_s": round(received[0] * 8 / elapsed / 1e6, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="measuring time per case (default 8)")
    ap.add_argument("--role", default="car", choices=["car", "laptop"], help=argparse.SUPPRESS)
    ap.add_argument("--links", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--push", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "laptop":
        laptop(args.links, args.push, args.seconds)
        return
    if os.geteuid() != 0 or not shutil.which("tc") or not shutil.which("ip"):
        print(json.dumps({"benchmark": "priority_links", "skipped": "needs root, ip and tc"}))
        return
    results = {}
    with Link() as link:
        for name, links, push in (("idle", 1, False), ("push_one_link", 1, True), ("push_two_links", 2, True)):
            results[name] = car(link, links, push, args.seconds)
    print(json.dumps({"benchmark": "priority_links", "link": "veth, tc tbf 40 Mbit/s each way",
                      "policy_bytes": POLICY, "ping_period_s": 0.02, **results}))


if __name__ == "__main__":
    main()
