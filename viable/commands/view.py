"""`viable view`: the rerun recorder on its own, fed by the cars' telemetry over Zenoh.

Subscribes to `<root>/<fleet>/*/telemetry` (or the `--car`s named) and to the
learner's statistics (`<root>/<fleet>/learner/stats`, where a learner runs), logs every frame
with `learner.recorder.Recorder`, and saves it (`--rrd`), streams it to a viewer on
another machine (`--rerun-connect`), and/or serves it for viewers that connect later
(`--serve`).  Runs until Ctrl-C / SIGTERM, or for `--seconds`.  The Zenoh callback only
decodes and hands the frame over, so an unreachable viewer stalls nothing.
"""

from __future__ import annotations

import argparse
import sys
import time

from viable.commands.common import (Parser, Status, add_map_argument, emit_json, load_map, map_name, positive_float,
                                    tcp_port, track_source, writable_file)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(description="Record or view the cars' telemetry in rerun (the track, poses, scans, steering, "
                           "interventions), without the learner.")
    where = p.add_argument_group("Zenoh (exactly one)")
    where.add_argument("--config", metavar="FILE.json5", help="a Zenoh config (its metadata.viable gives the fleet)")
    where.add_argument("--connect", metavar="ENDPOINT", help="connect to this endpoint, e.g. tcp/car.local:7447")
    where.add_argument("--listen", metavar="ENDPOINT", help="listen on this endpoint for the cars to connect")
    p.add_argument("--fleet", default=None, help="the fleet (default: the config's, or 'local')")
    p.add_argument("--car", action="append", default=None, metavar="CAR",
                   help="only this car (repeat for several; default: every car of the fleet)")
    add_map_argument(p)
    sinks = p.add_argument_group("sinks (at least one)")
    sinks.add_argument("--rrd", metavar="PATH", help="save the recording to this .rrd file")
    sinks.add_argument("--rerun-connect", metavar="URL",
                       help="stream to a rerun viewer on another machine, e.g. rerun+http://laptop:9876/proxy")
    sinks.add_argument("--serve", action="store_true", help="serve the recording for viewers that connect later "
                       "(prints the URL to open with `rerun URL`)")
    p.add_argument("--port", type=tcp_port, default=None, help="the --serve port (default: 9876)")
    p.add_argument("--seconds", type=positive_float, default=None, metavar="S",
                   help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    return p


def run(args) -> int:
    from learner.recorder import FleetSubscription, Recorder
    from shared.errors import InputError
    from shared.keys import DEFAULT_FLEET, FleetKeys, check_name
    from shared.zenoh_session import load_config, make_config, session, shutdown_on_signals

    if sum(bool(v) for v in (args.config, args.connect, args.listen)) != 1:
        raise InputError("--config/--connect/--listen", "give exactly one")
    if not (args.rrd or args.rerun_connect or args.serve):
        raise InputError("--rrd/--rerun-connect/--serve", "give at least one sink")
    if args.config:
        node = load_config(args.config)
        config, fleet = node, node.fleet_keys
        if args.fleet:
            fleet = FleetKeys(args.fleet, node.root)
    else:
        config = make_config("peer", connect=[args.connect] if args.connect else (),
                             listen=[args.listen] if args.listen else ())
        fleet = FleetKeys(args.fleet or DEFAULT_FLEET)
    for car in args.car or ():
        check_name(car, "--car")
    source = track_source(args)
    track = load_map(source)
    if args.rrd:
        writable_file(args.rrd, "--rrd")

    stop = shutdown_on_signals()
    recorder = Recorder(track, rrd_path=args.rrd, connect_url=args.rerun_connect, serve=args.serve,
                        serve_port=args.port)
    start = time.monotonic()
    rejected: dict = {}
    try:
        with session(config) as s:
            feed = FleetSubscription(s, fleet, recorder, args.car)
            keys = feed.keys
            if recorder.url:
                print(f"serving the recording: open it with  rerun {recorder.url}", file=sys.stderr, flush=True)
            print(f"recording {', '.join(keys)} (Ctrl-C to stop)", file=sys.stderr, flush=True)
            with Status("view", unit="frame") as status:       # the bar shows the time recording
                while not stop.wait(0.5):
                    if args.seconds is not None and time.monotonic() - start >= args.seconds:
                        break
                    st = recorder.stats
                    status.update(st.frames, cars=len(st.by_car), interventions=st.interventions,
                                  viewer=st.viewer or "-")
            feed.close()
            rejected = feed.rejected()
    finally:
        recorder.close()
    st = recorder.stats
    result = {"seconds": round(time.monotonic() - start, 2), "map": map_name(source), "keys": keys,
              "rrd": args.rrd, "served_at": recorder.url, "rerun_connect": args.rerun_connect,
              "frames": st.frames, "cars": st.by_car, "interventions": st.interventions,
              "emergencies": st.emergencies, "missed_steps": st.missed, "dropped": st.dropped,
              "learner_rows": st.learner_rows, "log_errors": st.errors, "viewer": st.viewer or None,
              "rejected": rejected}
    if args.json:
        emit_json(result)
    else:
        print(f"{st.frames} frames from {len(st.by_car)} car(s), {st.interventions} interventions"
              + (f", saved to {args.rrd}" if args.rrd else ""), file=sys.stderr)
    return 0
