"""Recording cost: does rerun logging slow the learner, and does its memory stay bounded?

    python benchmarks/recording.py [--seconds S] [--trials N] [--rate HZ]
                                   [--minutes M] [--cars C] [--speedup X] [--viewer] [--real-steps N]

1. Learner slow-down.  TD3 updates (the `fast` recipe's networks, batch 100, replay
   of 20,000 transitions) for S seconds in this process, which also decodes the
   telemetry a car process sends at HZ frames/s over Zenoh, as the learner node does.
   Recorded two ways: `viable view` records that telemetry from Zenoh in its own
   process (`view`, as in `viable train --sim`), or this process hands each decoded
   record to a `RecorderProcess` (`handoff`, as `viable learner` does).  Trials
   interleave (without, view, handoff), N of each; updates/s are reported best-of-N
   (other work on the machine only slows a trial down) and median.
2. Memory of a recording process (what `viable view` is): C cars' telemetry at 10 Hz
   per car, X times faster than real time, for M simulated minutes, logged to an .rrd
   in a fresh process without torch; its RSS and the file size are sampled every
   simulated minute.  The recorder's own clocks are sped up alike, so its chunks are
   as they would be in real time (--batch-s: its batch_s, in real-time seconds;
   --viewer: it also streams to a stand-in viewer, a local rerun gRPC server).
3. With --real-steps N: a real `viable train --sim` (LocalRun: learner, recorder, one
   car at speed-up X) driving N steps; the learner's and the recorder's RSS and the
   recording's size are sampled every 5 s.  The learner's RSS also holds the replay
   buffer filling.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def frames(track, car: str, n: int, start: int = 0, t0: float = 0.0, period: float = 0.1):
    """Telemetry as a car sends it (270 beams: the actor's 4x decimated 1080), driving the centerline."""
    from shared.messages import Telemetry

    line = track.centerline
    scan = np.random.default_rng(0).uniform(0.5, 8.0, 270).astype(np.float32)
    for i in range(start, start + n):
        a, b = line[i % len(line)], line[(i + 1) % len(line)]
        yaw = float(np.arctan2(b[1] - a[1], b[0] - a[0]))
        yield Telemetry(car, i, t0 + i * period, (float(a[0]), float(a[1]), yaw), 2.0, 0.1, 0.1 if i % 9 else -0.2,
                        i % 9 == 0, i // 50, reward=-1.0 if i % 9 == 0 else 0.0, scan=scan, scan_angle_min=-2.35,
                        scan_angle_increment=4.7 / 269)


def feeder_process(endpoint: str, rate: float, seconds: float) -> None:
    """A car's side: telemetry at `rate` frames/s over Zenoh for `seconds`."""
    import zenoh

    from shared.builtin_track import builtin_track
    from shared.keys import CarKeys
    from shared.messages import encode_telemetry
    from shared.zenoh_session import make_config

    with zenoh.open(make_config(connect=[endpoint])) as s:
        pub = s.declare_publisher(CarKeys(FLEET, "car0").telemetry, congestion_control=zenoh.CongestionControl.DROP)
        period, nxt, end = 1.0 / rate, time.monotonic(), time.monotonic() + seconds
        for t in frames(builtin_track(), "car0", 10**9, t0=time.time()):
            if time.monotonic() >= end:
                return
            pub.put(encode_telemetry(t))
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))


FLEET = "bench"


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of a process, its threads included."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def slowdown_trial(agent, replay, handoff: list, recorder: str | None, seconds: float, rate: float, endpoint: str,
                   out_dir: str) -> dict:
    """TD3 updates for `seconds` while a car process sends telemetry that this process
    decodes (as the learner node does).  `recorder`: None (no recording); "view":
    `viable view` records the telemetry from Zenoh in its own process, as in `viable
    train --sim`; "handoff": this process hands each decoded record to a
    `RecorderProcess`, as `viable learner` does (`handoff[0]` is what the telemetry
    callback hands to)."""
    import signal
    import subprocess
    import sys

    from shared.builtin_track import builtin_track

    view, recorder_pid = None, None
    if recorder == "handoff":
        from learner.recorder_process import RecorderProcess

        handoff[0] = RecorderProcess(builtin_track(),
                                     rrd_path=os.path.join(out_dir, f"trial-{time.monotonic_ns()}.rrd"))
        recorder_pid = handoff[0]._proc.pid
    elif recorder == "view":
        view = subprocess.Popen([sys.executable, "-m", "viable", "view", "--connect", endpoint, "--fleet", FLEET,
                                 "--rrd", os.path.join(out_dir, f"trial-{time.monotonic_ns()}.rrd"), "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while "recording" not in view.stderr.readline():    # started and subscribed
            if view.poll() is not None:
                raise RuntimeError("viable view did not start")
        time.sleep(1.0)
        recorder_pid = view.pid
    feeder = mp.get_context("spawn").Process(target=feeder_process, args=(endpoint, rate, seconds + 3.0))
    feeder.start()
    time.sleep(2.0)
    cpu0, view_cpu0 = time.process_time(), process_cpu_s(recorder_pid) if recorder_pid else 0.0
    updates, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        agent.update_from(replay, 8)
        updates += 8
    elapsed = time.perf_counter() - start
    cpu = time.process_time() - cpu0
    view_cpu = process_cpu_s(recorder_pid) - view_cpu0 if recorder_pid else 0.0
    feeder.join()
    result = {"updates_per_s": updates / elapsed, "learner_cpu_cores": cpu / elapsed,
              "recorder_cpu_cores": view_cpu / elapsed}
    if recorder == "handoff":
        rec, handoff[0] = handoff[0], None
        rec.close()
        counts = rec.stats.as_dict()
        result.update(frames=counts["frames"], dropped=counts["dropped"] + counts["handover_dropped"],
                      errors=counts["errors"])
    elif view is not None:
        view.send_signal(signal.SIGTERM)
        out, _ = view.communicate(timeout=60)
        summary = json.loads(out)
        result.update(frames=summary["frames"], dropped=summary["dropped"], errors=summary["log_errors"])
    return result


def slowdown(seconds: float, trials: int, rate: float, recorders: list[str]) -> dict:
    import torch
    import zenoh

    from learner.td3 import TD3Config
    from learner.replay import ReplayBuffer
    from learner.td3 import TD3
    from shared.keys import FleetKeys
    from shared.messages import decode_telemetry
    from shared.zenoh_session import make_config

    cfg = TD3Config.from_recipe("fast")
    agent = TD3(cfg)
    replay = ReplayBuffer(20_000, cfg.obs_size)
    rng = np.random.default_rng(0)
    n = 20_000
    replay.add_batch(rng.random((n, cfg.obs_size), np.float32), rng.uniform(-1, 1, (n, 1)).astype(np.float32),
                     -(rng.random(n) < 0.05).astype(np.float32), rng.random((n, cfg.obs_size), np.float32),
                     (rng.random(n) < 0.05).astype(np.float32))
    agent.update_from(replay, 500)                      # warm-up
    kinds = [None, *recorders]
    rows: dict = {k: [] for k in kinds}
    received = [0]
    handoff = [None]
    with tempfile.TemporaryDirectory() as d:
        endpoint = f"unixsock-stream/{d}/z.sock"
        with zenoh.open(make_config(listen=[endpoint])) as s:
            def on_telemetry(sample):
                t = decode_telemetry(sample.payload.to_bytes())
                received[0] += 1
                rec = handoff[0]
                if rec is not None:
                    rec.log_telemetry(t, learner_version=1)

            sub = s.declare_subscriber(FleetKeys(FLEET).all_telemetry, on_telemetry)
            for _ in range(trials):                     # interleaved: without, then each recorder
                for kind in kinds:
                    rows[kind].append(slowdown_trial(agent, replay, handoff, kind, seconds, rate, endpoint, d))
            sub.undeclare()
    ups = {k: [r["updates_per_s"] for r in v] for k, v in rows.items()}
    med = lambda rs, key: statistics.median(r[key] for r in rs)  # noqa: E731
    out = {"telemetry_hz": rate, "seconds_per_trial": seconds, "trials_each": trials,
           "torch_threads": torch.get_num_threads(),
           "without": {"updates_per_s_best": round(max(ups[None]), 1),
                       "updates_per_s_median": round(statistics.median(ups[None]), 1),
                       "updates_per_s_all": [round(v, 1) for v in ups[None]],
                       "learner_cpu_cores_median": round(med(rows[None], "learner_cpu_cores"), 3)},
           "frames_decoded_by_learner": received[0]}
    for kind in recorders:
        logged = rows[kind]
        out[kind] = {
            "recorder": {"view": "viable view, its own process, from Zenoh (viable train --sim)",
                         "handoff": "RecorderProcess fed by the learner process (viable learner)"}[kind],
            "updates_per_s_best": round(max(ups[kind]), 1),
            "updates_per_s_median": round(statistics.median(ups[kind]), 1),
            "updates_per_s_all": [round(v, 1) for v in ups[kind]],
            "slowdown_best_pct": round(100 * (1 - max(ups[kind]) / max(ups[None])), 2),
            "slowdown_median_pct": round(100 * (1 - statistics.median(ups[kind]) / statistics.median(ups[None])), 2),
            "learner_cpu_cores_median": round(med(logged, "learner_cpu_cores"), 3),
            "recorder_process_cpu_cores_median": round(med(logged, "recorder_cpu_cores"), 4),
            "frames_recorded_per_trial": [r["frames"] for r in logged],
            "dropped": sum(r["dropped"] for r in logged), "errors": sum(r["errors"] for r in logged)}
    return out


# ------------------------------------------------------------------ 2. memory
def viewer_process(port: int) -> None:
    """A stand-in for a rerun viewer on another machine: a gRPC server that takes the stream."""
    import rerun as rr

    rr.init("viewer")
    rr.serve_grpc(grpc_port=port, server_memory_limit="64MiB")
    time.sleep(24 * 3600)


def memory_process(minutes: float, cars: int, speedup: float, batch_s: float, path: str, conn,
                   connect_url: str | None = None) -> None:
    """A recording process (no torch): feed, sample RSS and file size every simulated
    minute.  The recorder's clocks run `speedup` times faster too, so its chunks hold
    the rows they would in real time (what the file and the memory grow with)."""
    import sys

    from learner.recorder import Recorder
    from shared.builtin_track import builtin_track

    track = builtin_track()
    recorder = Recorder(track, rrd_path=path, connect_url=connect_url, tick_s=0.1 / speedup, batch_s=batch_s / speedup,
                        learner_batch_s=5 * batch_s / speedup, trail_every_s=0.5 / speedup)
    per_minute = 600                                    # steps of one car at 10 Hz
    samples = [{"minute": 0, "rss_mb": round(rss_mb(), 1), "rrd_bytes": 0}]
    start = time.monotonic()
    t0 = time.time()
    streams = [frames(track, f"car{c}", int(minutes * per_minute), t0=t0) for c in range(cars)]
    step_wall = 0.1 / speedup
    for step in range(int(minutes * per_minute)):
        for s in streams:
            recorder.log_telemetry(next(s), learner_version=step // 50 + 1)
        if step % 10 == 0:
            recorder.log_learner(step, {"updates": step * 8, "critic_loss": 0.1, "actor_loss": -0.1, "q": -0.5,
                                        "updates_per_s": 1500.0, "buffer_size": step, "policy_version": step // 50})
        wait = start + (step + 1) * step_wall - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if (step + 1) % per_minute == 0:
            samples.append({"minute": (step + 1) // per_minute, "rss_mb": round(rss_mb(), 1),
                            "rrd_bytes": os.path.getsize(path) if os.path.exists(path) else 0})
    wall = time.monotonic() - start
    recorder.close()
    conn.send({"samples": samples, "wall_s": round(wall, 1), "final_rrd_bytes": os.path.getsize(path),
               "frames": recorder.stats.frames, "dropped": recorder.stats.dropped, "viewer": recorder.stats.viewer})
    conn.close()
    sys.exit(0)


def memory(minutes: float, cars: int, speedup: float, batch_s: float, viewer: bool) -> dict:
    """With `viewer`, the recorder also streams to a local stand-in viewer (--rerun-connect)."""
    import socket

    ctx = mp.get_context("spawn")
    server, url = None, None
    if viewer:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        server = ctx.Process(target=viewer_process, args=(port,), daemon=True)
        server.start()
        time.sleep(3.0)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
    try:
        with tempfile.TemporaryDirectory() as d:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=memory_process,
                               args=(minutes, cars, speedup, batch_s, os.path.join(d, "m.rrd"), child, url))
            proc.start()
            r = parent.recv()
            proc.join(60)
    finally:
        if server is not None:
            server.kill()
    s = r["samples"]
    warm = [x for x in s if x["minute"] >= 2]
    sim_s = minutes * 60
    return {"cars": cars, "simulated_minutes": minutes, "speedup": speedup, "batch_s": batch_s, "wall_s": r["wall_s"],
            "sinks": "file + viewer" if viewer else "file", "viewer": r["viewer"],
            "frames": r["frames"], "dropped": r["dropped"],
            "rss_mb_by_minute": [x["rss_mb"] for x in s],
            "rss_growth_after_minute_2_mb": round(warm[-1]["rss_mb"] - warm[0]["rss_mb"], 1) if len(warm) > 1 else None,
            "rss_peak_mb": max(x["rss_mb"] for x in s),
            "rrd_bytes": r["final_rrd_bytes"],
            "rrd_kb_per_car_per_simulated_s": round(r["final_rrd_bytes"] / 1024 / cars / sim_s, 2)}


# ------------------------------------------------------------------ 3. real run
def real_run(steps: int, speedup: float) -> dict:
    from learner.distributed import DistributedConfig, LocalRun

    with tempfile.TemporaryDirectory() as d:
        run = LocalRun(DistributedConfig.from_recipe(steps=steps, speedup=speedup, clean_laps=0, eval_laps=0), d)
        samples = []
        try:
            learner, recorder = run.start_learner(), run.start_recorder()
            up: set = set()
            while up != {"learner", "recorder"}:
                up |= {who for who, _ in run.poll(0.2)}
                if not (learner.is_alive() and recorder.is_alive()):
                    raise RuntimeError("the learner or the recorder did not start")
            time.sleep(0.5)
            run.start_actor(0)
            start = last = time.monotonic()
            rrd = Path(d) / "recording.rrd"
            while run.cars_running():
                run.poll(0.2)
                if time.monotonic() - last >= 5.0:
                    last = time.monotonic()
                    samples.append({"t_s": round(last - start, 1), "learner_rss_mb": round(rss_mb(learner.pid), 1),
                                    "recorder_rss_mb": round(rss_mb(recorder.pid), 1),
                                    "rrd_bytes": rrd.stat().st_size if rrd.exists() else 0})
            run.stop("learner")
            run.stop("recorder")
        finally:
            run.close()
        learner_json = json.loads((Path(d) / "learner.json").read_text())
        recording = json.loads((Path(d) / "recording.json").read_text())
        final = (Path(d) / "recording.rrd").stat().st_size
    driven_s = steps * 0.1
    return {"steps": steps, "speedup": speedup, "simulated_minutes": round(driven_s / 60, 1),
            "samples": samples, "rrd_bytes": final,
            "rrd_kb_per_car_per_simulated_s": round(final / 1024 / driven_s, 2),
            "recorder": recording,
            "transitions_stored": learner_json.get("transitions_stored")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--rate", type=float, default=100.0, help="telemetry frames/s (10 cars, or 1 car at 10x)")
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--cars", type=int, default=2)
    p.add_argument("--speedup", type=float, default=20.0)
    p.add_argument("--batch-s", type=float, default=1.0, help="the recorder's batch_s (real-time seconds)")
    p.add_argument("--viewer", action="store_true", help="memory: also stream to a local stand-in viewer")
    p.add_argument("--real-steps", type=int, default=0)
    p.add_argument("--recorders", default="view,handoff",
                   help="comma-separated, from view (viable train --sim's) and handoff (viable learner's)")
    p.add_argument("--skip", choices=("slowdown", "memory"), action="append", default=[])
    args = p.parse_args()
    out = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"}
    if "slowdown" not in args.skip:
        out["slowdown"] = slowdown(args.seconds, args.trials, args.rate, args.recorders.split(","))
    if "memory" not in args.skip:
        out["memory"] = memory(args.minutes, args.cars, args.speedup, args.batch_s, args.viewer)
    if args.real_steps:
        out["real_run"] = real_run(args.real_steps, args.speedup)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
