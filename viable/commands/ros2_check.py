"""`viable ros2-check`: is the car's ROS 2 path healthy?  Read /scan and the pose, publish /drive.

Connects as the actor would (the same config), then for --seconds reads the scan and
the particle filter's pose through the bridge and keeps /drive at speed 0 -- or, with
--speed, drives pure pursuit on the map's centerline.  Reports what arrived, at what
rate, every stop and why, and every message refused.  Exit 1 if no scan or no pose came.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import time

from viable.commands.common import (Parser, add_map_argument, emit_json, float_arg, load_map, map_name, positive_float,
                                    progress, track_source)

# the check drives the car on a stand ("wheels up"): pure pursuit at a gentle speed at most
WHEELS_UP_SPEED = 5.0


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Check the car's ROS 2 path through zenoh-bridge-ros2dds: scans and poses in, "
                           "/drive out (speed 0 unless --speed).")
    p.add_argument("--config", metavar="CAR.json5", help="the actor's Zenoh config (deploy/car.json5)")
    p.add_argument("--connect", metavar="ENDPOINT", help="connect to this endpoint instead "
                   "(no config; e.g. tcp/127.0.0.1:7447 for `viable fake-car`)")
    p.add_argument("--namespace", default=None, help="the bridge's ROS namespace (default: the config's, or none)")
    add_map_argument(p)
    p.add_argument("--speed", type=float_arg(0, WHEELS_UP_SPEED, unit=" m/s"), default=0.0, metavar="M/S",
                   help=f"drive pure pursuit at this speed, at most {WHEELS_UP_SPEED:g} m/s (default: 0 = only watch; "
                        "wheels up first!)")
    p.add_argument("--seconds", type=positive_float, default=10.0, metavar="S", help="how long (default: 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args) -> int:
    import zenoh

    from shared.errors import InputError
    from vehicle.ros2 import Ros2Platform, Ros2Config
    from vehicle.ros2.check import PursuitLoop
    from shared.zenoh_session import SignalSafeEvent, load_config, make_config

    if bool(args.config) == bool(args.connect):
        raise InputError("--config/--connect", "give exactly one")
    if args.config:
        node = load_config(args.config)
        config, ros = node.zenoh, Ros2Config.from_node_config(node)
    else:
        config = make_config("client", connect=[args.connect], gossip=False)
        ros = Ros2Config()
    if args.namespace is not None:
        ros = dataclasses.replace(ros, namespace=args.namespace)
    source = track_source(args)
    track = load_map(source) if args.speed > 0 else None

    done = SignalSafeEvent()          # (set by the handler while the loop below waits on it)
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        session = zenoh.open(config)
    except zenoh.ZError as e:
        raise InputError(args.config or args.connect, f"cannot open the session: {e}") from None
    try:
        platform = Ros2Platform(session, ros)
        try:
            with PursuitLoop(platform, track, speed=args.speed) as loop, \
                    progress(int(args.seconds), "ros2-check") as bar:
                start = time.monotonic()
                while not done.is_set() and time.monotonic() - start < args.seconds:
                    done.wait(min(1.0, args.seconds - (time.monotonic() - start)))
                    bar.n = int(time.monotonic() - start)
                    bar.set_postfix(stop=platform.stop.kind if platform.stop else "-", refresh=True)
                elapsed = time.monotonic() - start
                sensors = platform.sensors()
                steps, overruns = loop.steps, loop.overruns
        except KeyboardInterrupt:
            elapsed, sensors, steps, overruns = time.monotonic() - start, platform.sensors(), 0, 0
        finally:
            platform.close()
    finally:
        session.close()

    stats = platform.stats()
    received = stats["received"]
    result = {
        "keys": {"scan": ros.scan_key, "odom": ros.odom_key, "drive": ros.drive_key},
        "seconds": round(elapsed, 2), "speed": args.speed,
        "map": map_name(source) if args.speed > 0 else None,
        "scan_hz": round(received.get("scan", 0) / elapsed, 1),
        "pose_hz": round(received.get("pose", 0) / elapsed, 1),
        "drive_hz": round(stats["published"] / elapsed, 1),
        "scan_beams": int(len(sensors.ranges)) if received.get("scan") else 0,
        "scan_fov_rad": round(float(sensors.angle_increment * (len(sensors.ranges) - 1)), 3)
        if received.get("scan") else None,
        "pose": [round(v, 3) for v in sensors.pose] if received.get("pose") else None,
        "loop_steps": steps, "loop_overruns": overruns,
        "stops": stats["stops"], "stop_now": stats["stop"], "rejected": stats["rejected"],
    }
    healthy = bool(received.get("scan")) and bool(received.get("pose"))
    if args.json:
        emit_json({"healthy": healthy, **result})
    else:
        print(f"scan {result['scan_hz']} Hz ({result['scan_beams']} beams), pose {result['pose_hz']} Hz "
              f"at {result['pose']}, /drive {result['drive_hz']} Hz; stops {result['stops'] or 'none'}; "
              f"refused {result['rejected'] or 'none'}")
    return 0 if healthy else 1
