"""When the car must stop: stale sensors, a jumping pose, a late control loop.

The real car's actor trusts its scan and its localisation only while they are fresh
and consistent.  `Watchdog.check` says, from when the scan, pose and last command
arrived, whether the car may drive, and if not, why.  It holds no lock and starts no
thread; the ROS 2 platform asks it before every /drive it publishes.

Staleness is bounded in distance as well as in time: at speed, a scan or pose counts as
stale once the car has covered `max_stale_m` since it (at the newest pose's speed), so
the stretch the car drives unseen stays the same however fast it goes (0.4 m: 0.2 s at
2 m/s, 50 ms at 8 m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class WatchdogConfig:
    max_scan_age: float = 0.2      # s; ackermann_mux itself drops /drive after 0.2 s
    max_pose_age: float = 0.2      # s
    max_stale_m: float = 0.4       # m the car drives unseen (at its last speed): 0.05 s at 8 m/s
    max_command_age: float = 0.2   # s; the 10 Hz loop has missed a step: it overran
    jump_m: float = 0.3            # m a pose may move beyond what the speed allows
    speed_margin: float = 1.0      # m/s added to the reported speed for that allowance
    jump_rad: float = 0.5          # rad a pose may turn beyond what max_yaw_rate allows
    max_yaw_rate: float = 4.0      # rad/s (full lock at 2 m/s turns about 2.7 rad/s)
    settle_poses: int = 3          # consistent poses after a jump before driving again

    def __post_init__(self):
        for name in ("max_scan_age", "max_pose_age", "max_stale_m", "max_command_age", "jump_m",
                     "jump_rad"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.settle_poses < 1:
            raise ValueError("settle_poses must be >= 1")


@dataclass(frozen=True)
class Stop:
    """Why the car is held at speed 0: a kind to count and a detail to log."""

    kind: str      # no_scan, scan_stale, no_pose, pose_stale, pose_jump, no_command, loop_overrun
    detail: str

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail}"


def _angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class Watchdog:
    """Feed it every pose with `pose()`; ask `check()` before each command."""

    def __init__(self, config: WatchdogConfig = WatchdogConfig()):
        self.config = config
        self._last = None            # (x, y, yaw, speed, stamp, arrival) of the previous pose
        self._unsettled = 0          # consistent poses still needed after a jump
        self._jump = ""

    # -------------------------------------------------------------- poses
    def pose(self, x: float, y: float, yaw: float, speed: float, stamp: float, arrival: float) -> bool:
        """Record a pose; True when it jumped from the previous one further than the
        car can move in the time between them (the stamps' or the arrivals', the larger)."""
        c, last = self.config, self._last
        self._last = (x, y, yaw, speed, stamp, arrival)
        if last is None:
            return False
        lx, ly, lyaw, lspeed, lstamp, larrival = last
        dt = arrival - larrival
        if 0 < stamp - lstamp < 1.0:
            dt = max(dt, stamp - lstamp)
        dt = max(dt, 0.0)
        moved = math.hypot(x - lx, y - ly)
        turned = abs(_angle(yaw - lyaw))
        may_move = (max(abs(speed), abs(lspeed)) + c.speed_margin) * dt + c.jump_m
        may_turn = c.max_yaw_rate * dt + c.jump_rad
        if moved > may_move or turned > may_turn:
            self._unsettled = c.settle_poses
            self._jump = f"{moved:.2f} m, {turned:.2f} rad in {dt:.3f} s"
            return True
        self._unsettled = max(self._unsettled - 1, 0)
        return False

    # -------------------------------------------------------------- the decision
    @property
    def speed(self) -> float:
        """The newest pose's speed, unsigned (0 before any pose)."""
        return abs(self._last[3]) if self._last else 0.0

    def stale_after(self, max_age: float) -> float:
        """Seconds after which a scan or pose is stale: `max_age`, or sooner at speed, the
        time the car takes to cover `max_stale_m`."""
        speed = self.speed
        return min(max_age, self.config.max_stale_m / speed) if speed > 0 else max_age

    def _stale(self, what: str, age: float) -> Stop:
        detail, speed = f"last {what} {age:.3f} s ago", self.speed
        if speed > 0:
            detail += f", {age * speed:.2f} m at {speed:.1f} m/s"
        return Stop(f"{what}_stale", detail)

    def check(self, now: float, scan_time: float | None, pose_time: float | None,
              command_time: float | None) -> Stop | None:
        """None when the car may drive, else the first reason it may not.  Times are
        arrival times on the same monotonic clock as `now`; None = never arrived."""
        c = self.config
        for what, t, max_age in (("scan", scan_time, c.max_scan_age), ("pose", pose_time, c.max_pose_age)):
            if t is None:
                return Stop(f"no_{what}", f"no {what} received yet")
            if now - t > self.stale_after(max_age):
                return self._stale(what, now - t)
        if self._unsettled:
            return Stop("pose_jump", self._jump)
        if command_time is None:
            return Stop("no_command", "the control loop has sent no command yet")
        if now - command_time > c.max_command_age:
            return Stop("loop_overrun", f"last command {now - command_time:.3f} s ago")
        return None

    def next_change(self, now: float, scan_time: float | None, pose_time: float | None,
                    command_time: float | None) -> float:
        """Seconds until the first fresh input turns stale (inf if none is fresh), so a
        caller can wake exactly then instead of polling."""
        c = self.config
        due = math.inf
        for t, limit in ((scan_time, self.stale_after(c.max_scan_age)),
                         (pose_time, self.stale_after(c.max_pose_age)),
                         (command_time, c.max_command_age)):
            if t is not None and now - t <= limit:
                due = min(due, t + limit - now)
        return max(due, 0.0)
