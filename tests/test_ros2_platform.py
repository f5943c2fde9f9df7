"""Ros2Platform against the fake car over Zenoh: the real car's code path on one machine.

The fake car stands in for the F1Tenth stack behind zenoh-bridge-ros2dds (a Python
router session on a unix socket); the platform is a client of it, as the actor is of
the bridge on the car.
"""

import contextlib
import time

import numpy as np
import pytest
import zenoh

from conftest import realtime_bars
from shared.builtin_track import builtin_track
from shared.errors import InputError
from shared.observation import beam_indices, observe
from vehicle.ros2 import Ros2Platform, Ros2Config, bridge_key
from shared.vehicle_model import SPEED, STEER
from vehicle.ros2.cdr import encode_drive, encode_odometry, encode_scan
from vehicle.ros2.check import PursuitLoop
from vehicle.ros2.fake_car import FakeCar, bridge_config
from shared.zenoh_session import make_config


@pytest.fixture(scope="module")
def track():
    return builtin_track()


@pytest.fixture
def sessions(tmp_path):
    endpoint = f"unixsock-stream/{tmp_path}/bridge.sock"
    bridge = zenoh.open(bridge_config([endpoint]))
    try:
        actor = zenoh.open(make_config("client", connect=[endpoint], gossip=False))
        try:
            yield bridge, actor
        finally:
            actor.close()
    finally:
        bridge.close()


@contextlib.contextmanager
def driving(sessions, track, speed: float):
    """(fake car, platform, pure-pursuit loop at `speed`), driving; all closed after."""
    bridge, actor = sessions
    car = FakeCar(bridge, track).start()
    platform = Ros2Platform(actor)
    loop = None
    try:
        assert platform.wait_ready(2.0)
        loop = PursuitLoop(platform, track, speed=speed).start()
        yield car, platform, loop
    finally:
        if loop is not None:
            loop.stop()
        platform.close()
        car.close()


@pytest.fixture
def rig(sessions, track):
    """(fake car, platform, pure-pursuit loop), driving at 2 m/s."""
    with driving(sessions, track, 2.0) as parts:
        yield parts


def wait_for(predicate, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.002)
    return None


def put_until(session, key, payload, predicate, timeout=2.0):
    """Put until `predicate()` holds (a new subscriber takes a moment to reach the router)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        session.put(key, payload)
        if wait_for(predicate, 0.05):
            return True
    return False


def first_drive(car, after, moving):
    """Arrival time of the first /drive after `after` that moves (or stops) the car."""
    for t, _, speed in list(car.drives):
        if t > after and (speed > 0) == moving:
            return t
    return None


def test_bridge_keys():
    assert bridge_key("/scan") == "scan"
    assert bridge_key("/pf/pose/odom", "/car1") == "car1/pf/pose/odom"
    t = Ros2Config(namespace="car1")
    assert (t.scan_key, t.odom_key, t.drive_key) == ("car1/scan", "car1/pf/pose/odom", "car1/drive")
    with pytest.raises(InputError):
        Ros2Config(scan="/sc*n")
    with pytest.raises(InputError):
        Ros2Config.from_dict({"scan": "/scan", "odometry": "/odom"})


@pytest.mark.parametrize("measured", [False, True])
def test_the_odometry_yaw_rate_is_a_measurement_only_when_the_config_says_so(sessions, measured):
    bridge, actor = sessions
    platform = Ros2Platform(actor, Ros2Config(yaw_rate=measured))
    try:
        assert put_until(bridge, "pf/pose/odom", encode_odometry(1.0, 2.0, 0.0, 3.0, stamp=1.0, yaw_rate=0.7),
                         lambda: platform.received["pose"])
        assert platform.sensors().yaw_rate == (pytest.approx(0.7) if measured else None)
    finally:
        platform.close()
    with pytest.raises(InputError, match="yaw_rate"):
        Ros2Config.from_dict({"yaw_rate": "yes"})


def test_the_pose_offset_moves_the_localised_point_along_the_heading(sessions):
    bridge, actor = sessions
    platform = Ros2Platform(actor, Ros2Config(pose_offset=-0.1))
    try:
        assert put_until(bridge, "pf/pose/odom", encode_odometry(1.0, 2.0, np.pi / 2, 0.0, stamp=1.0),
                         lambda: platform.received["pose"])
        assert platform.sensors().pose == pytest.approx((1.0, 1.9, np.pi / 2))
    finally:
        platform.close()


@realtime_bars
@pytest.mark.parametrize("steps", [60, pytest.param(400, marks=pytest.mark.slow)])   # 400: a lap
def test_pure_pursuit_drives_the_fake_car_without_collisions(rig, steps, bars):
    car, platform, loop = rig
    start = time.monotonic()
    time.sleep(steps / 10)
    rate = car.drive_rate(since=start + 0.5)
    assert loop.steps >= 0.9 * steps
    assert car.collisions == 0
    assert car.stats()["progress_m"] > 0.15 * steps
    if steps >= 400:
        assert car.laps >= 1
    assert rate["rate_hz"] >= 5.0 and rate["max_gap_s"] < 1.0, rate       # /drive keeps coming
    if bars:                                            # ackermann_mux drops its input after 0.2 s
        assert rate["rate_hz"] >= 10.0 and rate["max_gap_s"] < 0.2, rate
    assert platform.stop is None and platform.rejected == {}
    s = platform.sensors()
    assert s.speed > 1.5
    if bars:
        assert s.scan_age < 0.1 and s.pose_age < 0.1
    assert s.observation().shape == (20,)


@realtime_bars
@pytest.mark.parametrize("sensor", ["scan", "pose"])
def test_a_stale_sensor_stops_the_car_within_200_ms_and_it_resumes(rig, sensor, bars):
    car, platform, _ = rig
    time.sleep(1.0)
    before = platform.stops.get(f"{sensor}_stale", 0)       # a busy machine may starve a sensor too
    setattr(car, f"publish_{sensor}", False)
    paused = time.monotonic()
    times = car.scan_times if sensor == "scan" else car.pose_times
    stopped = wait_for(lambda: first_drive(car, paused, moving=False), 1.0)
    last = times[-1]
    assert stopped is not None
    assert 0.2 <= stopped - last <= (0.23 if bars else 1.0), stopped - last     # older than 200 ms: stop at once
    assert platform.stop.kind == f"{sensor}_stale"
    assert platform.sensors().info["stop"].startswith(f"{sensor}_stale")
    time.sleep(0.3)                                          # it stays stopped
    assert all(speed == 0 for t, _, speed in list(car.drives) if t > stopped)

    setattr(car, f"publish_{sensor}", True)
    resumed = time.monotonic()
    moving = wait_for(lambda: first_drive(car, resumed, moving=True), 1.0)
    assert moving is not None and moving - resumed < (0.1 if bars else 1.0)
    assert platform.stop is None
    assert platform.stops[f"{sensor}_stale"] >= before + 1
    if bars:
        assert platform.stops[f"{sensor}_stale"] == 1


@realtime_bars
def test_at_8_m_s_a_pose_50_ms_old_stops_the_car_on_its_last_steering(sessions, track, bars):
    with driving(sessions, track, 8.0) as (car, platform, _):     # down the 17 m main straight
        assert wait_for(lambda: platform.sensors().speed >= 7.5, 5.0), platform.sensors().speed
        car.publish_pose = False
        paused = time.monotonic()
        stopped = wait_for(lambda: first_drive(car, paused, moving=False), 1.0)
        assert stopped is not None
        last = car.pose_times[-1]
        # a busy machine may starve the 40 Hz scan past 50 ms too: a scan_stale blip between
        assert wait_for(lambda: platform.stop and platform.stop.kind == "pose_stale", 1.0)
        speed = platform.sensors().speed                             # the newest pose's
        assert speed >= 7.0
        bound = 0.4 / speed                                          # 0.4 m unseen: ~50 ms, not 200 ms
        assert platform.watchdog.stale_after(0.2) == pytest.approx(bound) and bound < 0.06
        detail = platform.sensors().info["stop"]
        assert detail.startswith("pose_stale: last pose ") and " m at " in detail, detail
        if bars:
            assert bound - 0.005 <= stopped - last <= bound + 0.03, (stopped - last, bound)

        assert wait_for(lambda: car.car.state[SPEED] < 0.05, 3.0), car.car.state[SPEED]   # braked to a stop
        assert car.collisions == 0
        assert platform.stop is not None and platform.stops["pose_stale"] >= 1
        if bars:
            assert platform.stop.kind == "pose_stale" and platform.stops["pose_stale"] == 1
        drives = list(car.drives)
        steering = [steer for t, steer, speed in drives if t < stopped and speed > 0][-1]
        after = [(steer, speed) for t, steer, speed in drives if t >= stopped]
        assert len(after) >= 10                                      # repeated while braking
        assert all(speed == 0.0 and steer == steering for steer, speed in after)
        assert car.car.state[STEER] == pytest.approx(steering, abs=1e-3)  # the wheels held it


def test_a_stop_holds_the_last_published_steering_whatever_the_loop_asks(sessions, track):
    bridge, actor = sessions
    with FakeCar(bridge, track) as car:
        platform = Ros2Platform(actor)
        try:
            assert platform.wait_ready(2.0)
            platform.drive(0.1, 0.5)
            assert wait_for(lambda: first_drive(car, 0, moving=True), 1.0)
            car.publish_pose = False
            paused = time.monotonic()
            stopped = wait_for(lambda: first_drive(car, paused, moving=False), 1.0)
            assert stopped is not None and platform.stop.kind == "pose_stale"
            for steering in (-0.3, 0.4, 0.0):           # the loop steers on from the stale pose
                platform.drive(steering, 0.5)
                time.sleep(0.06)
            held = [(steer, speed) for t, steer, speed in list(car.drives) if t >= stopped]
            assert len(held) >= 4
            assert all(steer == pytest.approx(0.1, abs=1e-6) and speed == 0.0 for steer, speed in held), held
        finally:
            platform.close()


@realtime_bars
def test_a_pose_jump_stops_the_car_until_the_pose_settles(rig, bars):
    car, platform, _ = rig
    time.sleep(0.5)
    stale = platform.stops["pose_stale"]
    before = time.monotonic()
    car.pose_offset = (0.0, 1.0)                             # the localiser jumps 1 m sideways
    stopped = wait_for(lambda: first_drive(car, before, moving=False), 1.0)
    if not bars and platform.stops["pose_stale"] > stale and platform.stops["pose_jump"] == 0:
        # (a loaded machine starved the fake car's pose thread for 0.2 s: the stale-pose stop,
        # tested on its own, came first, and this run cannot tell whether the jump would have)
        pytest.skip("the fake car's poses stalled before the jump")
    jumped = next(t for t in list(car.pose_times) if t > before)
    assert stopped is not None and stopped - jumped < (0.02 if bars else 0.5)     # at once, not at the next repeat
    assert platform.stops["pose_jump"] == 1
    moving = wait_for(lambda: first_drive(car, stopped, moving=True), 1.0)
    assert moving is not None                                 # 3 consistent poses later
    assert platform.stop is None


def test_an_overrunning_loop_stops_the_car(rig):
    car, platform, loop = rig
    time.sleep(0.5)
    loop.stall(0.5)
    stalled = wait_for(lambda: first_drive(car, time.monotonic() - 0.01, moving=False), 1.0)
    assert stalled is not None
    assert platform.stops["loop_overrun"] == 1
    moving = wait_for(lambda: first_drive(car, stalled, moving=True), 1.0)
    assert moving is not None and platform.stop is None


def test_bad_messages_are_counted_and_the_car_keeps_driving(rig, sessions):
    car, platform, _ = rig
    bridge, _ = sessions
    time.sleep(0.3)
    for raw in (b"junk", b"\x00\x01\x00\x00" + b"\xff" * 40):
        bridge.put("scan", raw)
        bridge.put("pf/pose/odom", raw)
    time.sleep(0.3)
    assert sum(platform.rejected.values()) == 4
    assert platform.rejected["scan: too short"] == 1
    assert platform.stop is None and car.collisions == 0


@realtime_bars
def test_a_non_finite_command_goes_out_as_speed_0(rig, bars):
    car, platform, loop = rig
    time.sleep(0.3)
    loop.stop()
    before = time.monotonic()
    platform.drive(float("nan"), 2.0)
    stopped = wait_for(lambda: first_drive(car, before, moving=False), 1.0)
    assert stopped is not None and stopped - before < (0.02 if bars else 0.5)
    assert all(np.isfinite(steer) for _, steer, _ in list(car.drives))
    assert platform.rejected["command: not finite"] == 1


def test_the_observation_picks_beams_by_angle_on_another_scanner(sessions):
    bridge, actor = sessions
    platform = Ros2Platform(actor)
    try:
        # a 1440-beam scanner over a full turn, each range = its own angle + 4
        n = 1440
        angle_min, inc = -np.pi, 2 * np.pi / n
        angles = angle_min + inc * np.arange(n)
        assert put_until(bridge, "scan", encode_scan((angles + 4).astype(np.float32), angle_min, inc, stamp=1.0),
                         lambda: platform.received["scan"])
        assert put_until(bridge, "pf/pose/odom", encode_odometry(1.0, 2.0, 0.5, 1.5, stamp=1.0),
                         lambda: platform.received["pose"])
        s = platform.sensors()
        assert s.pose == pytest.approx((1.0, 2.0, 0.5)) and s.speed == 1.5
        wanted = np.linspace(-2.35, 2.35, 20)
        np.testing.assert_allclose(s.observation() * 10 - 4, wanted, atol=inc)
        np.testing.assert_array_equal(s.observation(), observe(s.ranges, beam_indices(angle_min, inc, n)))
    finally:
        platform.close()


def test_the_fake_car_stops_without_drive_like_ackermann_mux(sessions, track):
    bridge, actor = sessions
    with FakeCar(bridge, track) as car:
        time.sleep(0.3)
        for _ in range(10):                          # 1 s of 2 m/s straight ahead
            actor.put("drive", encode_drive(0.0, 2.0, stamp=time.time()))
            time.sleep(0.1)
        assert car.car.state[SPEED] > 1.5
        time.sleep(0.2 + 0.5)                        # the mux's timeout, then braking
        assert car.car.state[SPEED] < 0.1
        assert car.collisions == 0 and car.drive_rate()["messages"] >= 9


def test_close_leaves_the_car_stopped(sessions, track):
    bridge, actor = sessions
    with FakeCar(bridge, track) as car:
        platform = Ros2Platform(actor)
        assert platform.wait_ready(2.0)
        platform.drive(0.0, 2.0)
        assert wait_for(lambda: first_drive(car, 0, moving=True), 1.0)
        platform.close()
        assert wait_for(lambda: car.drives and car.drives[-1][2] == 0.0, 1.0)
