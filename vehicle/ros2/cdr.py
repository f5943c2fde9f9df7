"""ROS 2 messages as raw CDR bytes, the way zenoh-bridge-ros2dds carries them.

The bridge forwards each DDS sample unchanged: a 4-byte encapsulation header
(`00 01 00 00` = CDR little-endian) and the CDR body.  rosbags does the (de)serialising;
sensor_msgs and nav_msgs come with its ROS 2 Humble type store, the ackermann_msgs
definitions are the .msg files beside this module.

Decoders check the size before decoding and the fields after, and raise `CdrError`
with a short reason the platform counts (a bad message never stops the car).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources

import numpy as np
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
DRIVE = "ackermann_msgs/msg/AckermannDriveStamped"

MAX_BEAMS = 8192                                # more than any 2-D scanner on an F1Tenth car
MAX_FRAME_ID = 256                              # bytes
MAX_BYTES = {SCAN: 64 + MAX_FRAME_ID + 8 * MAX_BEAMS,   # ranges + intensities
             ODOMETRY: 720 + 2 * MAX_FRAME_ID,
             DRIVE: 48 + MAX_FRAME_ID}
ENCAPSULATIONS = (b"\x00\x01", b"\x00\x00")     # CDR little-, big-endian (plain CDR, as ROS 2 uses)


class CdrError(ValueError):
    """A message that must not be used; `reason` is a short, countable phrase."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name in ("AckermannDrive", "AckermannDriveStamped"):
        text = resources.files(__package__).joinpath("msg", f"{name}.msg").read_text()
        types.update(get_types_from_msg(text, f"ackermann_msgs/msg/{name}"))
    store.register(types)
    return store


_STORE = _typestore()
_T = _STORE.types


# ---------------------------------------------------------------- what the car uses
@dataclass(frozen=True)
class Scan:
    stamp: float                 # s, header stamp
    frame_id: str
    angle_min: float             # rad
    angle_increment: float       # rad
    range_min: float             # m
    range_max: float             # m
    ranges: np.ndarray           # float32 (read-only view); NaN/inf mean "no return"


@dataclass(frozen=True)
class Odometry:
    stamp: float
    frame_id: str
    x: float
    y: float
    yaw: float                   # rad, from the orientation quaternion
    speed: float                 # m/s, twist.linear.x
    yaw_rate: float              # rad/s, twist.angular.z


@dataclass(frozen=True)
class Drive:
    stamp: float
    frame_id: str
    steering: float              # rad
    speed: float                 # m/s


# ---------------------------------------------------------------- helpers
def _stamp(seconds: float):
    sec = math.floor(seconds)
    nanosec = min(int(round((seconds - sec) * 1e9)), 999_999_999)
    return _T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nanosec)


def _header(seconds: float, frame_id: str):
    return _T["std_msgs/msg/Header"](stamp=_stamp(seconds), frame_id=frame_id)


def _seconds(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _serialize(message, typename: str) -> bytes:
    return bytes(_STORE.serialize_cdr(message, typename))   # rosbags gives a memoryview


def _deserialize(raw: bytes, typename: str):
    if len(raw) > MAX_BYTES[typename]:
        raise CdrError("too large")
    if len(raw) < 8:
        raise CdrError("too short")
    if raw[:2] not in ENCAPSULATIONS:
        raise CdrError("not plain CDR")
    try:
        return _STORE.deserialize_cdr(raw, typename)
    except Exception:   # rosbags raises several kinds on truncated or garbled bodies
        raise CdrError("malformed CDR") from None


def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ---------------------------------------------------------------- LaserScan
def encode_scan(ranges: np.ndarray, angle_min: float, angle_increment: float, stamp: float,
                frame_id: str = "laser", range_min: float = 0.02, range_max: float = 30.0,
                scan_time: float = 0.025) -> bytes:
    ranges = np.ascontiguousarray(ranges, dtype=np.float32)
    msg = _T[SCAN](
        header=_header(stamp, frame_id), angle_min=angle_min,
        angle_max=angle_min + (len(ranges) - 1) * angle_increment,
        angle_increment=angle_increment, time_increment=0.0, scan_time=scan_time,
        range_min=range_min, range_max=range_max, ranges=ranges,
        intensities=np.zeros(0, dtype=np.float32))
    return _serialize(msg, SCAN)


def decode_scan(raw: bytes) -> Scan:
    m = _deserialize(raw, SCAN)
    n = len(m.ranges)
    if not 1 <= n <= MAX_BEAMS:
        raise CdrError("beam count")
    inc = m.angle_increment
    if not _finite(m.angle_min, m.angle_max, inc, m.range_min, m.range_max) or inc == 0:
        raise CdrError("scan angles or limits not finite")
    # drivers disagree on whether angle_max is the last beam's angle or one past it
    if abs(m.angle_min + (n - 1) * inc - m.angle_max) > 1.5 * abs(inc) + 1e-4:
        raise CdrError("scan angles inconsistent with beam count")
    if not 0 <= m.range_min < m.range_max:
        raise CdrError("scan range limits")
    if len(m.intensities) not in (0, n):
        raise CdrError("intensities length")
    return Scan(_seconds(m.header), m.header.frame_id, float(m.angle_min), float(inc),
                float(m.range_min), float(m.range_max), m.ranges)


# ---------------------------------------------------------------- Odometry
def encode_odometry(x: float, y: float, yaw: float, speed: float, stamp: float, yaw_rate: float = 0.0,
                    frame_id: str = "map", child_frame_id: str = "base_link") -> bytes:
    t = _T
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                       w=math.cos(yaw / 2)))
    twist = t["geometry_msgs/msg/Twist"](
        linear=t["geometry_msgs/msg/Vector3"](x=speed, y=0.0, z=0.0),
        angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=yaw_rate))
    msg = t[ODOMETRY](
        header=_header(stamp, frame_id), child_frame_id=child_frame_id,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))
    return _serialize(msg, ODOMETRY)


def decode_odometry(raw: bytes) -> Odometry:
    m = _deserialize(raw, ODOMETRY)
    p, q = m.pose.pose.position, m.pose.pose.orientation
    v, w = m.twist.twist.linear, m.twist.twist.angular
    if not _finite(p.x, p.y, q.x, q.y, q.z, q.w, v.x, w.z):
        raise CdrError("odometry not finite")
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if not 0.9 < norm < 1.1:
        raise CdrError("orientation not a unit quaternion")
    return Odometry(_seconds(m.header), m.header.frame_id, float(p.x), float(p.y),
                    yaw_from_quaternion(q.x, q.y, q.z, q.w), float(v.x), float(w.z))


# ---------------------------------------------------------------- AckermannDriveStamped
def encode_drive(steering: float, speed: float, stamp: float, frame_id: str = "base_link") -> bytes:
    msg = _T[DRIVE](
        header=_header(stamp, frame_id),
        drive=_T["ackermann_msgs/msg/AckermannDrive"](
            steering_angle=steering, steering_angle_velocity=0.0, speed=speed,
            acceleration=0.0, jerk=0.0))
    return _serialize(msg, DRIVE)


def decode_drive(raw: bytes) -> Drive:
    m = _deserialize(raw, DRIVE)
    if not _finite(m.drive.steering_angle, m.drive.speed):
        raise CdrError("drive not finite")
    return Drive(_seconds(m.header), m.header.frame_id, float(m.drive.steering_angle), float(m.drive.speed))
