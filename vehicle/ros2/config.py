"""The car's ROS side: its topics, the bridge's namespace, where the localiser's point is.

zenoh-bridge-ros2dds strips a topic's leading '/' and puts its namespace (if set) in
front: `/scan` is the key `scan`, or `car1/scan` with namespace `/car1`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, fields

from shared.errors import InputError

_NAME = re.compile(r"^/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*/?$")


def bridge_key(topic: str, namespace: str = "") -> str:
    """The bridge's key for a ROS topic name."""
    key, namespace = topic.strip("/"), namespace.strip("/")
    return f"{namespace}/{key}" if namespace else key


@dataclass(frozen=True)
class Ros2Config:
    """The ROS topics the car's stack uses (F1Tenth names by default), the bridge's
    namespace, and `pose_offset`: metres along the heading from the point the localiser
    reports to the car's reference point (the footprint's centre, where the simulator,
    the kernel and the supervisor put the car).  The F1Tenth particle filter reports the
    laser's pose, ahead of that centre on most cars: measure yours and set it negative."""

    namespace: str = ""
    scan: str = "/scan"               # sensor_msgs/LaserScan from the LiDAR driver
    odom: str = "/pf/pose/odom"       # nav_msgs/Odometry from the particle filter
    drive: str = "/drive"             # ackermann_msgs/AckermannDriveStamped into ackermann_mux
    pose_offset: float = 0.0          # m
    yaw_rate: bool = False            # the odometry's twist.angular.z is a measured yaw rate (a gyro, or an
                                      # EKF fusing one): the racing supervisor starts its predictions from it

    def __post_init__(self):
        if not isinstance(self.pose_offset, (int, float)) or not abs(self.pose_offset) <= 1.0:
            raise InputError("ros2.pose_offset", f"must be a number of metres in [-1, 1], got {self.pose_offset!r}")
        if not isinstance(self.yaw_rate, bool):
            raise InputError("ros2.yaw_rate", f"must be true or false, got {self.yaw_rate!r}")
        for f in fields(self):
            if f.name in ("pose_offset", "yaw_rate"):
                continue
            value = getattr(self, f.name)
            if not isinstance(value, str):
                raise InputError(f"ros2.{f.name}", f"must be a string, got {value!r}")
            if (value.strip("/") or f.name != "namespace") and not _NAME.match(value):
                raise InputError(f"ros2.{f.name}", f"not a ROS name: {value!r}")

    @classmethod
    def from_dict(cls, d: dict, where: str = "ros2") -> "Ros2Config":
        if not isinstance(d, dict):
            raise InputError(where, "must be an object")
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise InputError(where, f"unknown field {sorted(unknown)[0]!r}")
        try:
            return cls(**d)
        except InputError as e:
            raise InputError(where, f"{e.where.rsplit('.', 1)[-1]}: {e.problem}") from None

    @classmethod
    def from_node_config(cls, config) -> "Ros2Config":
        """The `metadata.viable.ros2` section of a loaded node config (F1Tenth defaults
        when absent)."""
        if config.ros2 is None:
            return cls()
        return cls.from_dict(config.ros2, where=f"{config.path}: metadata.viable.ros2")

    @property
    def scan_key(self) -> str:
        return bridge_key(self.scan, self.namespace)

    @property
    def odom_key(self) -> str:
        return bridge_key(self.odom, self.namespace)

    @property
    def drive_key(self) -> str:
        return bridge_key(self.drive, self.namespace)
