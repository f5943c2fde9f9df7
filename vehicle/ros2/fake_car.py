"""A fake F1Tenth car behind a fake zenoh-bridge-ros2dds: the simulator on the bridge's keys.

`FakeCar` runs `vehicle.sim.SimCar` in real time and, like the real car seen through
the bridge, publishes CDR sensor_msgs/LaserScan on `scan` and the particle filter's
nav_msgs/Odometry on `pf/pose/odom` at the scanner's rate (40 Hz, a Hokuyo UST-10LX),
and drives from the CDR AckermannDriveStamped it receives on `drive`: it holds the
last command and, like ackermann_mux, stops when none has come for 0.2 s.  So
`Ros2Platform` runs its real code path end to end over Zenoh on one machine.

With `speedup` the simulated clock runs faster than the wall clock (a tick still
simulates 1/rate_hz s, ticks come `speedup` times as often), so a test drives more
steps per second with the car's timing unchanged in its own time.

Collisions are counted, logged, and end the episode (the car is put back at the
start, standing).  Tests can pause either sensor (`publish_scan`, `publish_pose`) or
shift the reported pose (`pose_offset`) to fake a localisation jump.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from shared.track import Track
from vehicle.ros2.cdr import CdrError, decode_drive, encode_odometry, encode_scan
from vehicle.ros2.config import Ros2Config
from shared.zenoh_session import make_config
from vehicle.sim.car import SimCar, SimConfig

log = logging.getLogger(__name__)


def bridge_config(listen: list[str]) -> zenoh.Config:
    """The Zenoh side of a stand-in bridge: a router on explicit endpoints (what
    zenoh-bridge-ros2dds is, minus ROS)."""
    return make_config("router", listen=listen, gossip=False)


@dataclass(frozen=True)
class FakeCarConfig:
    rate_hz: float = 40.0          # scan and pose rate
    physics_dt: float = 0.005      # s; a whole fraction of 1/rate_hz
    drive_timeout: float = 0.2     # s without /drive before the car stops (ackermann_mux)
    start_speed: float = 0.0       # m/s at the start and after a collision
    pose_noise: float = 0.0        # m, on the reported (localised) position
    heading_noise: float = 0.0     # rad
    lidar_noise: float = 0.01      # m
    friction_scale: float = 1.0
    speedup: float = 1.0           # simulated seconds per wall second: a faster car with the same
                                   # sensor rates and latencies in its own time (tests); 1 = real time

    def __post_init__(self):
        if not self.speedup > 0:
            raise ValueError("speedup must be > 0")

    def sim_config(self) -> SimConfig:
        return SimConfig(physics_dt=self.physics_dt, agent_dt=1.0 / self.rate_hz,
                         pose_noise=self.pose_noise, heading_noise=self.heading_noise,
                         lidar_noise=self.lidar_noise, friction_scale=self.friction_scale)


class FakeCar:
    """The simulated car on a Zenoh session (the caller's; it stays open on close)."""

    def __init__(self, session: zenoh.Session, track: Track, ros: Ros2Config = Ros2Config(),
                 config: FakeCarConfig = FakeCarConfig(), seed: int = 0):
        self.track, self.ros, self.config = track, ros, config
        self.car = SimCar(track, config.sim_config())
        self._seed = seed
        self.publish_scan = True
        self.publish_pose = True
        self.pose_offset = (0.0, 0.0)
        self.collisions = self.laps = self.ticks = 0
        self.late_ticks = 0                 # ticks that started more than one period late
        self.drives = deque(maxlen=100_000)  # (arrival, steering, speed) of each /drive
        self.rejected = 0
        self.scan_times = deque(maxlen=100_000)   # when each scan went out
        self.pose_times = deque(maxlen=100_000)
        self._drive = None                   # (steering, speed, arrival)
        self._progress = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        sensor = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True)
        self._scan_pub = session.declare_publisher(ros.scan_key, **sensor)
        self._pose_pub = session.declare_publisher(ros.odom_key, **sensor)
        self._drive_sub = session.declare_subscriber(ros.drive_key, self._on_drive)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "FakeCar":
        self.car.reset(seed=self._seed, options={"speed": self.config.start_speed})
        self._thread = threading.Thread(target=self._run, name="fake-car", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._drive_sub.undeclare()
        self._scan_pub.undeclare()
        self._pose_pub.undeclare()

    def __enter__(self) -> "FakeCar":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ what tests read
    def drive_rate(self, since: float = -math.inf) -> dict:
        """/drive messages received after `since` (monotonic s): count, mean rate, largest gap."""
        t = np.array([d[0] for d in self.drives if d[0] >= since])
        if len(t) < 2:
            return {"messages": int(len(t)), "rate_hz": 0.0, "max_gap_s": None}
        return {"messages": int(len(t)), "rate_hz": float((len(t) - 1) / (t[-1] - t[0])),
                "max_gap_s": float(np.diff(t).max())}

    def stats(self) -> dict:
        return {"ticks": self.ticks, "late_ticks": self.late_ticks,
                "sim_time_s": round(self.ticks / self.config.rate_hz, 3),
                "collisions": self.collisions, "laps": self.laps,
                "progress_m": round(self._progress + self.car.laps.total, 3),
                "drive": self.drive_rate(), "drive_rejected": self.rejected}

    # ------------------------------------------------------------------ network side
    def _on_drive(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic()
        try:
            d = decode_drive(sample.payload.to_bytes())
        except CdrError as e:
            self.rejected += 1
            log.warning("fake car: bad /drive (%s)", e.reason)
            return
        self._drive = (d.steering, d.speed, arrival)
        self.drives.append((arrival, d.steering, d.speed))

    # ------------------------------------------------------------------ the car
    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz                  # simulated time per tick
        wall_period = period / self.config.speedup
        lidar = self.car.lidar
        steering = 0.0
        due = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            drive = self._drive
            if drive is not None and now - drive[2] <= self.config.drive_timeout:
                steering, speed = drive[0], drive[1]
            else:
                speed = 0.0          # ackermann_mux has dropped the input: the car stops
            _, _, crashed, _, info = self.car.step(steering, speed=speed)
            self.ticks += 1
            self.laps += info["lap_completed"]
            stamp = time.time()
            # (each send's time is noted before the put: a receiver may act on it before
            # this thread runs again)
            if self.publish_scan:
                self.scan_times.append(time.monotonic())
                self._scan_pub.put(encode_scan(self.car.scan, lidar.angle_min, lidar.angle_increment,
                                               stamp, range_max=lidar.max_range, scan_time=period))
            if self.publish_pose:
                x, y, yaw = info["pose"]
                dx, dy = self.pose_offset
                self.pose_times.append(time.monotonic())
                self._pose_pub.put(encode_odometry(x + dx, y + dy, yaw, info["speed"], stamp,
                                                   yaw_rate=info["yaw_rate"]))
            if crashed:
                self.collisions += 1
                log.warning("fake car: collision at %s after %.1f m", info["true_pose"],
                            info["progress_m"])
                self._progress += self.car.laps.total
                self.car.reset(options={"speed": self.config.start_speed})
            due += wall_period
            wait = due - time.monotonic()
            if wait < -wall_period:       # fell behind (a loaded machine): count it, don't race to catch up
                self.late_ticks += 1
                due = time.monotonic()
            elif wait > 0:
                self._stop.wait(wait)
