"""`viable fake-car`: the simulator as a ROS 2 car behind zenoh-bridge-ros2dds.

It listens where the bridge would and speaks the bridge's keys and CDR, so
`viable ros2-check` and `viable actor --platform ros2` run their real-car code path
against it.  With --config it opens the bridge's own config (deploy/bridge.json5, as
make-certs.sh writes it), so TLS, passwords and the access-control list apply too.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

from viable.commands.common import (Parser, add_map_argument, emit_json, load_map, map_name, non_negative_float,
                                    positive_float, progress, track_source)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Run the simulated car behind a stand-in zenoh-bridge-ros2dds: CDR /scan and "
                           "/pf/pose/odom out at 40 Hz, /drive in (stops after 0.2 s without one).")
    add_map_argument(p)
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, repeatable (default: tcp/127.0.0.1:7447, "
                        "or the --config file's)")
    p.add_argument("--config", metavar="BRIDGE.json5",
                   help="open the bridge's Zenoh config instead (TLS, passwords, access control)")
    p.add_argument("--namespace", default=None,
                   help="the bridge's ROS namespace: keys become NS/scan ... (default: none, or --config's)")
    p.add_argument("--seconds", type=non_negative_float, default=0.0, metavar="S",
                   help="stop after this long (default: 0 = until Ctrl-C)")
    p.add_argument("--rate", type=positive_float, default=40.0, metavar="HZ",
                   help="scan and pose rate, Hz (default: 40)")
    p.add_argument("--speedup", type=positive_float, default=1.0, metavar="X",
                   help="run the simulated car X times faster than real time (sensor rates scale with it; "
                        "drive it with `viable actor --speedup X`; default: 1)")
    p.add_argument("--pose-noise", type=non_negative_float, default=0.0, metavar="M",
                   help="σ of the reported position, m (default: 0)")
    p.add_argument("--seed", type=int, default=0, help="seed for the sensor noise (default: 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    return p


def run(args) -> int:
    import zenoh

    from shared.errors import InputError
    from vehicle.ros2.fake_car import FakeCar, FakeCarConfig, bridge_config
    from shared.zenoh_session import SignalSafeEvent, load_config
    from vehicle.ros2.config import Ros2Config

    source = track_source(args)
    track = load_map(source)
    if args.config:
        config = load_config(args.config).zenoh
        if args.listen:
            config.insert_json5("listen/endpoints", json.dumps(args.listen))
        namespace = _bridge_namespace(config)
    else:
        config = bridge_config(args.listen or ["tcp/127.0.0.1:7447"])
        namespace = ""
    ros = Ros2Config(namespace=args.namespace if args.namespace is not None else namespace)
    try:
        fake = FakeCarConfig(rate_hz=args.rate, physics_dt=1.0 / args.rate / 5, pose_noise=args.pose_noise,
                             speedup=args.speedup)
    except ValueError as e:
        raise InputError("--rate", str(e)) from None

    done = SignalSafeEvent()          # (set by the handler while the loop below waits on it)
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        session = zenoh.open(config)
    except zenoh.ZError as e:
        raise InputError(args.config or "--listen", f"cannot open the session: {e}") from None
    try:
        with FakeCar(session, track, ros, fake, seed=args.seed) as car:
            print(f"viable fake-car: {map_name(source)} on keys {ros.scan_key}, {ros.odom_key}, "
                  f"{ros.drive_key}; Ctrl-C to stop", file=sys.stderr)
            start = time.monotonic()
            total = int(args.seconds) if args.seconds else None
            with progress(total, "fake car") as bar:
                while not done.is_set():
                    elapsed = time.monotonic() - start
                    if args.seconds and elapsed >= args.seconds:
                        break
                    done.wait(min(1.0, args.seconds - elapsed) if args.seconds else 1.0)
                    bar.n = int(time.monotonic() - start)
                    bar.set_postfix(collisions=car.collisions, laps=car.laps, refresh=True)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    result = {"map": map_name(source), "namespace": ros.namespace, **car.stats()}
    if args.json:
        emit_json(result)
    else:
        d = result["drive"]
        print(f"{result['map']}: {result['sim_time_s']} s, {result['collisions']} collisions, "
              f"{result['laps']} laps, {result['progress_m']} m; /drive {d['messages']} messages "
              f"at {d['rate_hz']:.1f} Hz")
    return 0


def _bridge_namespace(config) -> str:
    """The namespace in a bridge config's plugins.ros2dds section ("" when unset or "/")."""
    import zenoh

    try:
        return json.loads(config.get_json("plugins/ros2dds/namespace")).strip("/")
    except zenoh.ZError:
        return ""
