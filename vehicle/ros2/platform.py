"""The real car as a `vehicle.platform.Platform`: ROS 2 through zenoh-bridge-ros2dds.

No rclpy: the car runs its usual F1Tenth stack plus the bridge, and this platform reads
the bridge's keys for /scan (sensor_msgs/LaserScan) and the particle filter's
/pf/pose/odom (nav_msgs/Odometry), and publishes /drive (AckermannDriveStamped), all as
raw CDR.

Never blocks the control loop:
- the Zenoh callbacks decode, validate and store the newest message with its arrival
  time (one attribute assignment, no lock);
- `drive()` stores the command and wakes a publisher thread; that thread owns the
  network: it publishes each new command at once, repeats the last one so /drive never
  falls below `REPEAT_HZ` (ackermann_mux drops navigation input after 0.2 s), and sends
  speed 0 whenever the watchdog says the scan or pose is stale, the pose jumped or the
  loop overran -- waking exactly when an input turns stale, and at once on a jump or
  when fresh data returns.  A stop holds the steering last published, at every repeat,
  whatever the loop asks meanwhile: the car brakes along the arc it was driving, the one
  the supervisor checked.  Why it stopped is in `sensors().info["stop"]`, counted in `stats()`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter

import numpy as np
import zenoh

from vehicle.platform import Sensors
from vehicle.ros2.cdr import CdrError, decode_odometry, decode_scan, encode_drive
from vehicle.ros2.config import Ros2Config
from vehicle.watchdog import Stop, Watchdog, WatchdogConfig

log = logging.getLogger(__name__)

_NO_SCAN = np.zeros(1, dtype=np.float32)
REPEAT_HZ = 20.0                # the lowest rate /drive goes out at


class Ros2Platform:
    """sensors() -> Sensors, drive(steering, speed), close(), over an open Zenoh session.

    The session is the caller's (opened from deploy/car.json5 or a test's config); the
    platform declares its subscribers and publisher on it and undeclares them on close,
    leaving the session open.
    """

    def __init__(self, session: zenoh.Session, ros: Ros2Config = Ros2Config(),
                 watchdog: WatchdogConfig = WatchdogConfig(), clock=time.monotonic):
        self.ros = ros
        self.watchdog = Watchdog(watchdog)
        self._period = 1.0 / REPEAT_HZ
        self._clock = clock
        # newest (message, arrival time); replaced whole, so readers need no lock
        self._scan = self._pose = None
        self._command = None                 # (steering, speed, time)
        self._stop: Stop | None = None
        self._published = (0.0, 0.0)         # what went out last: steering, speed
        self.received = Counter()            # scan, pose
        self.rejected = Counter()            # "scan: <reason>" -> count
        self.stops = Counter()               # stop kind -> times the car was stopped for it
        self.published = 0
        self._wake = threading.Event()
        self._closed = False

        self._publisher = session.declare_publisher(
            ros.drive_key, encoding=zenoh.Encoding.APPLICATION_CDR,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME, express=True)
        self._subscribers = [
            session.declare_subscriber(ros.scan_key, self._on_scan),
            session.declare_subscriber(ros.odom_key, self._on_pose),
        ]
        self._thread = threading.Thread(target=self._publish_loop, name="ros2-drive", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ Platform
    def sensors(self) -> Sensors:
        now = self._clock()
        scan, pose = self._scan, self._pose
        info = {"stop": str(self._stop) if self._stop else None,
                "scan_stamp": scan[0].stamp if scan else None,
                "pose_stamp": pose[0].stamp if pose else None}
        if scan is None:
            ranges, angle_min, increment, scan_age = _NO_SCAN, 0.0, 1.0, float("inf")
        else:
            s = scan[0]
            ranges, angle_min, increment, scan_age = s.ranges, s.angle_min, s.angle_increment, now - scan[1]
        if pose is None:
            xyyaw, speed, pose_age, yaw_rate = (0.0, 0.0, 0.0), 0.0, float("inf"), None
        else:
            p, d = pose[0], self.ros.pose_offset
            xyyaw = (p.x + d * math.cos(p.yaw), p.y + d * math.sin(p.yaw), p.yaw)
            speed, pose_age = p.speed, now - pose[1]
            yaw_rate = p.yaw_rate if self.ros.yaw_rate else None
        # the car reports no steering angle: the last one commanded stands in
        return Sensors(ranges, angle_min, increment, xyyaw, speed, self._published[0],
                       scan_age=scan_age, pose_age=pose_age, yaw_rate=yaw_rate, info=info)

    def drive(self, steering: float, speed: float) -> None:
        steering, speed = float(steering), float(speed)
        if not (math.isfinite(steering) and math.isfinite(speed)):
            self._reject("command", CdrError("not finite"))     # never put NaN on /drive
            steering, speed = self._published[0], 0.0
        self._command = (steering, speed, self._clock())
        self._wake.set()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        self._thread.join(timeout=1.0)
        for sub in self._subscribers:
            sub.undeclare()
        try:   # leave the car stopped rather than holding the last command for 0.2 s
            self._publisher.put(encode_drive(self._published[0], 0.0, time.time()))
        finally:
            self._publisher.undeclare()

    # ------------------------------------------------------------------ extras
    @property
    def stop(self) -> Stop | None:
        """Why the car is held at speed 0 now, or None while it drives."""
        return self._stop

    @property
    def last_command(self) -> tuple[float, float, float] | None:
        """(steering, speed, monotonic time) of the last drive() call, None before any."""
        return self._command

    def wait_ready(self, timeout: float) -> bool:
        """Block until a scan and a pose have arrived (for start-up, not the loop)."""
        end = self._clock() + timeout
        while self._scan is None or self._pose is None:
            if self._clock() > end:
                return False
            time.sleep(0.01)
        return True

    def stats(self) -> dict:
        return {"received": dict(self.received), "rejected": dict(self.rejected),
                "stops": dict(self.stops), "published": self.published,
                "stop": str(self._stop) if self._stop else None}

    # ------------------------------------------------------------------ network side
    def _reject(self, what: str, error: CdrError) -> None:
        key = f"{what}: {error.reason}"
        if not self.rejected[key]:
            log.warning("dropping a bad %s message (%s); later ones are only counted", what, error.reason)
        self.rejected[key] += 1

    def _on_scan(self, sample: zenoh.Sample) -> None:
        arrival = self._clock()
        try:
            scan = decode_scan(sample.payload.to_bytes())
        except CdrError as e:
            self._reject("scan", e)
            return
        self._scan = (scan, arrival)
        self.received["scan"] += 1
        if self._stop is not None:      # stopped: let the publisher see whether it may drive again
            self._wake.set()

    def _on_pose(self, sample: zenoh.Sample) -> None:
        arrival = self._clock()
        try:
            odom = decode_odometry(sample.payload.to_bytes())
        except CdrError as e:
            self._reject("pose", e)
            return
        jumped = self.watchdog.pose(odom.x, odom.y, odom.yaw, odom.speed, odom.stamp, arrival)
        self._pose = (odom, arrival)
        self.received["pose"] += 1
        if jumped or self._stop is not None:     # stop at once, or see whether it may drive again
            self._wake.set()

    def _publish_loop(self) -> None:
        while not self._closed:
            now = self._clock()
            scan_t = self._scan[1] if self._scan else None
            pose_t = self._pose[1] if self._pose else None
            command = self._command
            stop = self.watchdog.check(now, scan_t, pose_t, command[2] if command else None)
            self._note(stop)
            if stop is None:
                steering, speed = command[0], command[1]
            else:
                # brake along the arc last driven; a command sent meanwhile was steered from stale inputs
                steering, speed = self._published[0], 0.0
            try:
                self._publisher.put(encode_drive(steering, speed, time.time()))
                self._published = (steering, speed)
                self.published += 1
            except zenoh.ZError:   # the session closed under us
                return
            # sleep until the repeat is due, an input turns stale, or a command arrives
            stale_in = self.watchdog.next_change(now, scan_t, pose_t, command[2] if command else None)
            timeout = min(now + self._period - self._clock(), stale_in + 5e-4)
            if self._wake.wait(max(timeout, 0.0)):
                self._wake.clear()

    def _note(self, stop: Stop | None) -> None:
        was, self._stop = self._stop, stop      # (kept whole: a stop of the same kind has its freshest detail)
        if (stop and stop.kind) == (was and was.kind):
            return
        if stop is not None:
            self.stops[stop.kind] += 1
            log.warning("speed 0: %s", stop)
        else:
            log.info("driving again (was %s)", was)
