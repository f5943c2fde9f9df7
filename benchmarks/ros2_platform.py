"""The ROS 2 platform against the fake car: /drive rate, how fast it stops, CDR cost.

Two Zenoh sessions in one process over TCP loopback (shared memory off): a router
standing in for zenoh-bridge-ros2dds with the fake car on it (40 Hz CDR scans and
poses), and the actor's client with Ros2Platform and a 10 Hz pure-pursuit loop.

  python benchmarks/ros2_platform.py [--steps 300] [--trials 10] [--map M.yaml]

Prints one JSON object:
- drive: /drive as the fake car received it while driving (rate, largest gap), the
  collisions, the laps, and the sensor ages the loop saw;
- stop_s: for each fault, seconds from its cause to the first speed-0 /drive at the
  car (scan or pose stale: from the last one sent; jump: from the jumped pose; loop
  overrun: from the last command), and resume_s: from the fault's end (the sensor or the
  true pose back, the loop's next command) to moving again;
- cdr_us: median encode/decode times of the three messages.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from shared.builtin_track import builtin_track  # noqa: E402
from shared.track import load_track  # noqa: E402
from vehicle.ros2 import Ros2Platform  # noqa: E402
from vehicle.ros2 import cdr  # noqa: E402
from vehicle.ros2.check import PursuitLoop  # noqa: E402
from vehicle.ros2.fake_car import FakeCar, bridge_config  # noqa: E402
from shared.zenoh_session import make_config  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def summary(values: list[float], digits: int = 4) -> dict:
    v = np.asarray(values, dtype=float)
    return {"n": int(len(v)), "min": round(float(v.min()), digits), "median": round(float(np.median(v)), digits),
            "p99": round(float(np.percentile(v, 99)), digits), "max": round(float(v.max()), digits)}


def wait_drive(car: FakeCar, after: float, moving: bool, timeout: float = 2.0) -> float | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for t, _, speed in list(car.drives):
            if t > after and (speed > 0) == moving:
                return t
        time.sleep(0.001)
    return None


def cdr_timings(n: int = 2000) -> dict:
    scan = cdr.encode_scan(np.full(1080, 5.0, np.float32), -2.35, 4.7 / 1079, 1.0)
    odom = cdr.encode_odometry(1.0, 2.0, 0.3, 2.0, 1.0)
    cases = {"decode_scan_1080": lambda: cdr.decode_scan(scan),
             "decode_odometry": lambda: cdr.decode_odometry(odom),
             "encode_drive": lambda: cdr.encode_drive(0.1, 2.0, 1.0),
             "encode_scan_1080": lambda: cdr.encode_scan(np.full(1080, 5.0, np.float32), -2.35, 4.7 / 1079, 1.0)}
    out = {}
    for name, f in cases.items():
        times = []
        for _ in range(n):
            t = time.perf_counter()
            f()
            times.append(time.perf_counter() - t)
        out[name] = round(statistics.median(times) * 1e6, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=300, help="10 Hz steps of pure pursuit (default 300)")
    ap.add_argument("--trials", type=int, default=10, help="repetitions of each fault (default 10)")
    ap.add_argument("--map", default=None, help="map_server YAML (default: the built-in track)")
    args = ap.parse_args()
    track = builtin_track() if args.map is None else load_track(args.map)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge = zenoh.open(bridge_config([endpoint]))
    actor = zenoh.open(make_config("client", connect=[endpoint], gossip=False))
    stop = {"scan_stale": [], "pose_stale": [], "pose_jump": [], "loop_overrun": []}
    resume = {k: [] for k in stop}
    try:
        car = FakeCar(bridge, track).start()
        platform = Ros2Platform(actor)
        platform.wait_ready(5.0)
        loop = PursuitLoop(platform, track, speed=2.0).start()
        ages = {"scan": [], "pose": []}
        try:
            # ---- drive
            time.sleep(1.0)
            start, steps0 = time.monotonic(), loop.steps
            while loop.steps - steps0 < args.steps:
                s = loop.sensors
                ages["scan"].append(s.scan_age)
                ages["pose"].append(s.pose_age)
                time.sleep(0.1)
            driving = car.drive_rate(since=start)
            drive = {"steps": loop.steps - steps0, "seconds": round(time.monotonic() - start, 2),
                     "rate_hz": round(driving["rate_hz"], 2), "max_gap_s": round(driving["max_gap_s"], 4),
                     "collisions": car.collisions, "laps": car.laps,
                     "progress_m": car.stats()["progress_m"], "loop_overruns": loop.overruns,
                     "scan_age_s": summary(ages["scan"]), "pose_age_s": summary(ages["pose"])}

            # ---- faults
            for _ in range(args.trials):
                for sensor in ("scan", "pose"):
                    setattr(car, f"publish_{sensor}", False)
                    paused = time.monotonic()
                    t0 = wait_drive(car, paused, moving=False)
                    last = (car.scan_times if sensor == "scan" else car.pose_times)[-1]
                    stop[f"{sensor}_stale"].append(t0 - last)
                    time.sleep(0.2)
                    setattr(car, f"publish_{sensor}", True)
                    back = time.monotonic()
                    resume[f"{sensor}_stale"].append(wait_drive(car, back, moving=True) - back)
                    time.sleep(0.5)
                # the localiser jumps 1 m sideways for 0.1 s, then comes back
                before = time.monotonic()
                car.pose_offset = (0.0, 1.0)
                jumped = wait_drive(car, before, moving=False)
                jump_sent = next(t for t in list(car.pose_times) if t > before)
                stop["pose_jump"].append(jumped - jump_sent)
                time.sleep(0.1)
                car.pose_offset = (0.0, 0.0)
                back = time.monotonic()
                resume["pose_jump"].append(wait_drive(car, back, moving=True) - back)
                time.sleep(0.5)
                loop.stall(0.5)
                stalled = wait_drive(car, time.monotonic(), moving=False)
                last_command = platform.last_command[2]
                stop["loop_overrun"].append(stalled - last_command)
                moving = wait_drive(car, stalled, moving=True)
                resume["loop_overrun"].append(moving - platform.last_command[2])   # from its next command
                time.sleep(0.5)
            faults_collisions = car.collisions - drive["collisions"]
        finally:
            loop.stop()
            platform.close()
            car.close()
    finally:
        actor.close()
        bridge.close()

    print(json.dumps({
        "benchmark": "ros2_platform", "map": args.map or "builtin", "transport": "tcp loopback, shm off",
        "drive": drive,
        "stop_s": {k: summary(v) for k, v in stop.items()},
        "resume_s": {k: summary(v) for k, v in resume.items()},
        "collisions_during_faults": faults_collisions,
        "platform_stops": dict(platform.stops),
        "cdr_us": cdr_timings(),
    }))


if __name__ == "__main__":
    main()
