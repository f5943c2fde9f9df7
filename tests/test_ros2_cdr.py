"""CDR bytes of the three ROS 2 messages the car exchanges, pinned against layouts
written out by hand, and the decoders' refusals."""

import math
import struct

import numpy as np
import pytest

from vehicle.ros2 import cdr
from vehicle.ros2.cdr import CdrError

LE = b"\x00\x01\x00\x00"   # encapsulation: plain CDR, little-endian


def test_drive_golden_bytes():
    # the 48 bytes zenoh-bridge-ros2dds hands ackermann_mux for this command
    golden = bytes.fromhex(
        "00010000"                               # encapsulation: CDR little-endian
        "01000000" "02000000"                    # stamp: sec 1, nanosec 2
        "0a000000" + b"base_link".hex() +        # frame_id: length 10 with its NUL,
        "00" "0000"                              #   the NUL, 2 bytes to align to 4
        "cdcccc3d" "00000000" "00002040"         # steering 0.1, its velocity 0, speed 2.5
        "00000000" "00000000")                   # acceleration 0, jerk 0
    raw = cdr.encode_drive(0.1, 2.5, stamp=1 + 2e-9, frame_id="base_link")
    assert len(raw) == 48
    assert raw == golden
    d = cdr.decode_drive(golden)
    assert d.frame_id == "base_link" and d.stamp == pytest.approx(1 + 2e-9)
    assert d.steering == pytest.approx(0.1) and d.speed == 2.5


def _string(s: str) -> bytes:
    b = s.encode() + b"\0"
    return struct.pack("<I", len(b)) + b


def test_scan_golden_bytes():
    ranges = np.array([1.0, 2.5, np.inf], dtype=np.float32)
    raw = cdr.encode_scan(ranges, angle_min=-0.5, angle_increment=0.5, stamp=7.25,
                          frame_id="laser", range_min=0.02, range_max=30.0, scan_time=0.025)
    body = (struct.pack("<iI", 7, 250_000_000) + _string("laser")          # header: 4+4+4+6 = 18
            + b"\0\0"                                                       # align float32 to 4
            + struct.pack("<7f", -0.5, 0.5, 0.5, 0.0, 0.025, 0.02, 30.0)    # angles, times, limits
            + struct.pack("<I3f", 3, 1.0, 2.5, math.inf)                    # ranges
            + struct.pack("<I", 0))                                         # no intensities
    assert raw == LE + body
    s = cdr.decode_scan(raw)
    assert (s.stamp, s.frame_id, s.angle_min, s.angle_increment) == (7.25, "laser", -0.5, 0.5)
    assert s.ranges.dtype == np.float32 and list(s.ranges) == [1.0, 2.5, math.inf]


def test_scan_of_a_real_scanner_is_4380_bytes():
    raw = cdr.encode_scan(np.ones(1080, np.float32), -2.35, 4.7 / 1079, stamp=0.0)
    assert len(raw) == 4380


def test_odometry_golden_bytes():
    yaw = 0.5
    raw = cdr.encode_odometry(1.5, -2.0, yaw, speed=1.75, stamp=3.5, yaw_rate=0.25,
                              frame_id="map", child_frame_id="base_link")
    body = (struct.pack("<iI", 3, 500_000_000) + _string("map")             # 0..16
            + _string("base_link")                                          # 16..30
            + b"\0\0"                                                       # align float64 to 8
            + struct.pack("<3d", 1.5, -2.0, 0.0)                            # position
            + struct.pack("<4d", 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
            + struct.pack("<36d", *[0.0] * 36)                              # pose covariance
            + struct.pack("<3d", 1.75, 0.0, 0.0) + struct.pack("<3d", 0.0, 0.0, 0.25)
            + struct.pack("<36d", *[0.0] * 36))                             # twist covariance
    assert raw == LE + body
    assert len(cdr.encode_odometry(0, 0, 0, 0, 0.0, frame_id="map", child_frame_id="laser")) == 716
    o = cdr.decode_odometry(raw)
    assert (o.x, o.y, o.speed, o.yaw_rate, o.frame_id) == (1.5, -2.0, 1.75, 0.25, "map")
    assert o.yaw == pytest.approx(yaw)


@pytest.mark.parametrize("yaw", [-3.1, -1.0, 0.0, 2.0, 3.1])
def test_yaw_from_the_quaternion(yaw):
    assert cdr.decode_odometry(cdr.encode_odometry(0, 0, yaw, 0, 0.0)).yaw == pytest.approx(yaw)


def test_big_endian_samples_decode_too():
    raw = cdr._STORE.serialize_cdr(
        cdr._STORE.deserialize_cdr(cdr.encode_drive(0.2, 1.0, 5.0), cdr.DRIVE), cdr.DRIVE,
        little_endian=False)
    assert bytes(raw[:2]) == b"\x00\x00"
    assert cdr.decode_drive(bytes(raw)).speed == 1.0


def _scan(**changes):
    """A LaserScan re-serialised with some fields changed (to build bad ones)."""
    m = cdr._STORE.deserialize_cdr(cdr.encode_scan(np.ones(5, np.float32), -1.0, 0.5, 0.0), cdr.SCAN)
    for k, v in changes.items():
        setattr(m, k, v)
    return bytes(cdr._STORE.serialize_cdr(m, cdr.SCAN))


def _odometry(**changes):
    m = cdr._STORE.deserialize_cdr(cdr.encode_odometry(1, 2, 0.3, 1.0, 0.0), cdr.ODOMETRY)
    for path, v in changes.items():
        obj = m
        *parents, leaf = path.split("__")
        for p in parents:
            obj = getattr(obj, p)
        setattr(obj, leaf, v)
    return bytes(cdr._STORE.serialize_cdr(m, cdr.ODOMETRY))


@pytest.mark.parametrize("raw, reason", [
    (b"\x00\x01\x00\x00" + b"\0" * cdr.MAX_BYTES[cdr.SCAN], "too large"),
    (b"\x00\x01\x00", "too short"),
    (b"\x00\x07\x00\x00" + cdr.encode_scan(np.ones(3, np.float32), 0, 0.1, 0)[4:], "not plain CDR"),
    (cdr.encode_scan(np.ones(3, np.float32), 0, 0.1, 0)[:-6], "malformed CDR"),
    (cdr.encode_scan(np.ones(3, np.float32), 0, 0.1, 0) + b"\0" * 8, "malformed CDR"),
    (_scan(ranges=np.zeros(0, np.float32), angle_max=-1.0), "beam count"),
    (_scan(angle_increment=0.0), "scan angles or limits not finite"),
    (_scan(angle_min=math.nan), "scan angles or limits not finite"),
    (_scan(angle_max=3.0), "scan angles inconsistent with beam count"),
    (_scan(range_min=5.0, range_max=1.0), "scan range limits"),
    (_scan(intensities=np.ones(2, np.float32)), "intensities length"),
])
def test_bad_scans_are_refused_with_a_reason(raw, reason):
    with pytest.raises(CdrError) as e:
        cdr.decode_scan(raw)
    assert e.value.reason == reason


def test_a_scan_with_no_returns_is_still_a_scan():
    s = cdr.decode_scan(_scan(ranges=np.array([np.nan, np.inf, 0, 1, 2], np.float32)))
    assert len(s.ranges) == 5


@pytest.mark.parametrize("changes, reason", [
    ({"pose__pose__position__x": math.nan}, "odometry not finite"),
    ({"twist__twist__linear__x": math.inf}, "odometry not finite"),
    ({"pose__pose__orientation__w": 0.0, "pose__pose__orientation__z": 0.0}, "orientation not a unit quaternion"),
    ({"pose__pose__orientation__w": 2.0}, "orientation not a unit quaternion"),
])
def test_bad_odometry_is_refused_with_a_reason(changes, reason):
    with pytest.raises(CdrError) as e:
        cdr.decode_odometry(_odometry(**changes))
    assert e.value.reason == reason


def test_a_scan_is_not_an_odometry():
    with pytest.raises(CdrError):
        cdr.decode_odometry(cdr.encode_scan(np.ones(1080, np.float32), -2.35, 4.7 / 1079, 0.0))


def test_bad_drive_is_refused():
    with pytest.raises(CdrError) as e:
        cdr.decode_drive(cdr.encode_drive(math.nan, 1.0, 0.0))
    assert e.value.reason == "drive not finite"


def test_the_ackermann_definitions_ship_with_the_package():
    from importlib import resources
    files = resources.files("vehicle.ros2").joinpath("msg")
    text = files.joinpath("AckermannDrive.msg").read_text()
    fields = [line.split()[1] for line in text.splitlines() if line and not line.startswith("#")]
    assert fields == ["steering_angle", "steering_angle_velocity", "speed", "acceleration", "jerk"]
