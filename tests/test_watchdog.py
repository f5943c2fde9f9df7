"""The car's stop rules, with explicit times (no threads, no network)."""

import math

import pytest

from vehicle.watchdog import Watchdog, WatchdogConfig


def fresh(w: Watchdog, now=10.0):
    return w.check(now, scan_time=now - 0.01, pose_time=now - 0.01, command_time=now - 0.05)


def test_fresh_inputs_drive():
    assert fresh(Watchdog()) is None


@pytest.mark.parametrize("scan, pose, command, kind", [
    (None, 9.99, 9.95, "no_scan"),
    (9.79, 9.99, 9.95, "scan_stale"),
    (9.99, None, 9.95, "no_pose"),
    (9.99, 9.7, 9.95, "pose_stale"),
    (9.99, 9.99, None, "no_command"),
    (9.99, 9.99, 9.75, "loop_overrun"),
])
def test_each_reason_to_stop(scan, pose, command, kind):
    stop = Watchdog().check(10.0, scan, pose, command)
    assert stop is not None and stop.kind == kind
    assert str(stop).startswith(kind + ": ")


def test_the_limit_is_200_ms():
    w = Watchdog()
    assert w.check(10.0, 10.0 - 0.199, 10.0, 10.0) is None
    assert w.check(10.0, 10.0 - 0.201, 10.0, 10.0).kind == "scan_stale"


def drive_poses(w, n, speed=2.0, hz=40.0, start=0.0, x0=0.0):
    """Poses of a car going straight at `speed`; returns whether any jumped."""
    jumped = False
    for k in range(n):
        t = start + k / hz
        jumped |= w.pose(x0 + speed * k / hz, 0.0, 0.0, speed, stamp=t, arrival=t)
    return jumped


def test_normal_driving_is_no_jump():
    w = Watchdog()
    assert not drive_poses(w, 200, speed=2.0)
    # a tight turn at full lock is no jump either: 2.7 rad/s
    for k in range(40):
        t = 10 + k / 40
        assert not w.pose(0.0, 0.0, 2.7 * k / 40, 2.0, stamp=t, arrival=t)
    assert fresh(w) is None


def test_a_jump_stops_the_car_until_poses_settle():
    c = WatchdogConfig(settle_poses=3)
    w = Watchdog(c)
    drive_poses(w, 10)
    t = 10 / 40
    assert w.pose(1.5, 0.0, 0.0, 2.0, stamp=t, arrival=t)          # 1.5 m in 25 ms
    assert fresh(w).kind == "pose_jump"
    for k in range(1, c.settle_poses):
        w.pose(1.5 + 0.05 * k, 0.0, 0.0, 2.0, stamp=t + k / 40, arrival=t + k / 40)
        assert fresh(w).kind == "pose_jump"
    w.pose(1.5 + 0.05 * c.settle_poses, 0.0, 0.0, 2.0, stamp=t + 0.075, arrival=t + 0.075)
    assert fresh(w) is None


def test_the_jump_threshold_follows_the_speed():
    # 0.6 m in 0.1 s: a jump when standing, not at 5 m/s
    for speed, jumps in ((0.0, True), (5.0, False)):
        w = Watchdog(WatchdogConfig(jump_m=0.3, speed_margin=1.0))
        w.pose(0.0, 0.0, 0.0, speed, stamp=0.0, arrival=0.0)
        assert w.pose(0.6, 0.0, 0.0, speed, stamp=0.1, arrival=0.1) is jumps


def test_a_heading_flip_is_a_jump():
    w = Watchdog()
    w.pose(0.0, 0.0, 0.0, 1.0, stamp=0.0, arrival=0.0)
    assert w.pose(0.0, 0.0, math.pi, 1.0, stamp=0.025, arrival=0.025)


def test_bunched_arrivals_use_the_stamps():
    # two poses 25 ms apart by their stamps that arrive together are no jump
    w = Watchdog(WatchdogConfig(jump_m=0.01))
    w.pose(0.0, 0.0, 0.0, 2.0, stamp=0.0, arrival=1.0)
    assert not w.pose(0.05, 0.0, 0.0, 2.0, stamp=0.025, arrival=1.0)


def test_next_change_is_when_the_first_fresh_input_turns_stale():
    w = Watchdog()
    assert w.next_change(10.0, 9.95, 9.9, 9.98) == pytest.approx(0.1)
    assert w.next_change(10.0, None, None, None) == math.inf
    assert w.next_change(10.0, 9.0, 9.99, 9.0) == pytest.approx(0.19)


def at_speed(speed, t=10.0):
    """A watchdog whose newest pose reports `speed` (m/s), arrived at `t`."""
    w = Watchdog()
    w.pose(0.0, 0.0, 0.0, speed, stamp=t, arrival=t)
    return w


@pytest.mark.parametrize("sensor", ["scan", "pose"])
def test_at_speed_staleness_is_bounded_in_distance(sensor):
    # 0.06 s old: 0.48 m at 8 m/s, past the 0.4 m bound; 0.12 m at 2 m/s
    def check(w):
        old, new = 10.0 - 0.06, 10.0 - 0.01
        scan, pose = (old, new) if sensor == "scan" else (new, old)
        return w.check(10.0, scan, pose, command_time=10.0 - 0.01)

    stop = check(at_speed(8.0))
    assert stop is not None and stop.kind == f"{sensor}_stale"
    assert stop.detail == f"last {sensor} 0.060 s ago, 0.48 m at 8.0 m/s"
    assert check(at_speed(-8.0)).kind == f"{sensor}_stale"          # reversing counts the same
    assert check(at_speed(2.0)) is None


def test_at_2_m_s_the_distance_bound_is_the_200_ms_limit():
    w = at_speed(2.0)
    assert w.stale_after(0.2) == 0.2
    assert w.check(10.0, 10.0 - 0.199, 10.0, 10.0) is None
    assert w.check(10.0, 10.0 - 0.201, 10.0, 10.0).kind == "scan_stale"
    assert at_speed(0.0).stale_after(0.2) == 0.2 and Watchdog().stale_after(0.2) == 0.2


def test_next_change_wakes_at_the_distance_bound():
    w = at_speed(8.0)                               # 0.4 m / 8 m/s = 50 ms
    assert w.next_change(10.0, 9.99, 9.98, 9.99) == pytest.approx(0.03)
    assert w.check(10.0 + 0.03 + 1e-6, 9.99, 9.98, 9.99).kind == "pose_stale"
    assert w.check(10.0 + 0.03 - 1e-6, 9.99, 9.98, 9.99) is None
    assert at_speed(2.0).next_change(10.0, 9.99, 9.98, 9.99) == pytest.approx(0.18)


def test_bad_configs_are_refused():
    with pytest.raises(ValueError):
        WatchdogConfig(max_scan_age=0)
    with pytest.raises(ValueError):
        WatchdogConfig(max_stale_m=0)
    with pytest.raises(ValueError):
        WatchdogConfig(settle_poses=0)
