"""Drive pure pursuit through a Platform at 10 Hz: checks the car's path before training.

`PursuitLoop` runs the simplest driver that closes the loop -- sensors, pure pursuit on
the centerline from the localised pose, drive -- in its own thread at a fixed rate,
so whoever starts it (a test, `viable ros2-check`) can watch the car meanwhile.  With
speed 0 it only reads the sensors and keeps /drive at zero: the first check on a real
car with its wheels off the ground.
"""

from __future__ import annotations

import threading
import time

from shared.track import Track
from vehicle.platform import Platform, Sensors
from vehicle.pure_pursuit import PurePursuit


class PursuitLoop:
    def __init__(self, platform: Platform, track: Track | None, speed: float = 2.0,
                 hz: float = 10.0, lookahead: float = 1.5):
        if speed and track is None:
            raise ValueError("driving needs a track to follow")
        self.platform, self.speed, self.period = platform, speed, 1.0 / hz
        self.pursuit = None
        if track is not None:
            self.pursuit = PurePursuit(track, lookahead=lookahead)
            self.pursuit.steer(*track.start_pose())     # load the compiled code now, not in step 1
            self.pursuit.reset()
        self.steps = 0
        self.overruns = 0                  # steps that started more than a period late
        self.sensors: Sensors | None = None
        self._stall = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pursuit-loop", daemon=True)

    def start(self) -> "PursuitLoop":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def stall(self, seconds: float) -> None:
        """Make the next step take `seconds` longer (an overrunning loop, for tests)."""
        self._stall = seconds

    def __enter__(self) -> "PursuitLoop":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        due = time.monotonic()
        while not self._stop.is_set():
            s = self.sensors = self.platform.sensors()
            steer = self.pursuit.steer(*s.pose) if self.pursuit is not None and s.pose_age < 1.0 else 0.0
            if self._stall:
                self._stop.wait(self._stall)
                self._stall = 0.0
            self.platform.drive(steer, self.speed)
            self.steps += 1
            due += self.period
            wait = due - time.monotonic()
            if wait < 0:
                self.overruns += 1
                due = time.monotonic()
            else:
                self._stop.wait(wait)
