"""Load: N simulated cars (spawned processes, each a full actor node: sim, supervisor,
spool, sender) feed one learner over Zenoh on this machine, for a fixed time, in two
modes:

    paced   each car drives at 10 Hz, as on the track
    burst   each car steps as fast as the learner takes its experience: no control
            period, flow-controlled: a car pauses while more than its window of
            transitions is not yet stored at the learner (`shared.flow.flow_window`:
            8 cars x (479 + one step's 33) <= the receiver's queue of 4096 batches)

The learner trains flat out (the heaviest case for ingest).  Printed as one JSON
object, per mode: transitions produced at the cars and stored at the learner (and any
loss, counted), ingest rate (transitions/s), the learner's update rate, the learner's
resident memory over time (flat once the replay buffer is full), and the queue lengths
sampled once a second (the receiver's queue and the learner's inbox; each car's sender
queue, transitions in flight and spool backlog) -- flat, not growing.

    python benchmarks/load.py                       # 8 cars, 10 minutes per mode
    python benchmarks/load.py --minutes 1 --modes paced
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learner.distributed import DistributedConfig, LocalRun      # noqa: E402

BURST_SPEEDUP = 1e6             # a control period of 0.1 us: every step is late, none waits


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def trend(samples: list[tuple[float, float]], after_s: float) -> dict:
    """Where a sampled series stands after `after_s`: first, last, max, and the slope of a
    least-squares line (per minute) -- ~0 for a flat series."""
    pts = [(t, v) for t, v in samples if t >= after_s and v is not None]
    if len(pts) < 2:
        return {"n": len(pts)}
    t, v = np.asarray(pts, dtype=float).T
    slope = float(np.polyfit(t, v, 1)[0]) * 60.0
    return {"n": len(pts), "from_s": round(float(t[0]), 1), "first": round(float(v[0]), 1),
            "last": round(float(v[-1]), 1), "max": round(float(v.max()), 1), "slope_per_min": round(slope, 2)}


def run_mode(mode: str, cars: int, minutes: float, run_dir: Path) -> dict:
    cfg = DistributedConfig.from_recipe(steps=0, clean_laps=0, eval_laps=0, record=False, actors=cars, flat_out=True,
                                        speedup=1.0 if mode == "paced" else BURST_SPEEDUP, checkpoint_every_s=30.0,
                                        flow_window=0 if mode == "paced" else None)     # None: sized for the cars
    run = LocalRun(cfg, run_dir)
    samples: dict[str, list] = {"rss_mb": [], "receiver_queued": [], "inbox": [], "sender_queued": [],
                                "in_flight": [], "spool_batches": [], "stored": [], "updates": []}
    last: dict[str, dict] = {}
    buffer_full_at = None
    try:
        run.start_learner()
        for i in range(cars):
            run.start_actor(i)
        t0 = time.monotonic()
        next_sample = t0
        while (now := time.monotonic()) - t0 < minutes * 60:
            for who, row in run.poll(0.2):
                last[who] = row
            if now >= next_sample:
                next_sample += 1.0
                t = now - t0
                samples["rss_mb"].append((t, rss_mb(run.process("learner").pid)))
                if "learner" in last:
                    lr = last["learner"]
                    for k in ("receiver_queued", "inbox", "stored", "updates"):
                        samples[k].append((t, lr[k]))
                    if buffer_full_at is None and lr["buffer_size"] >= cfg_buffer(cfg):
                        buffer_full_at = t
                car_rows = [last[c] for c in run.cars if c in last]
                if car_rows:
                    samples["sender_queued"].append((t, max(r["queued"] for r in car_rows)))
                    samples["in_flight"].append((t, max(r["in_flight"] for r in car_rows)))
                    samples["spool_batches"].append((t, max(r["spool_batches"] for r in car_rows)))
            if not run.process("learner").is_alive():
                raise RuntimeError("the learner died")
        drove_s = time.monotonic() - t0
        for car in run.cars:                          # SIGTERM: each car stops, drains its acks, reports
            run.process(car).terminate()
        for car in run.cars:
            run.stop(car)
        run.stop("learner")
    finally:
        run.close()
    actors = {c: json.loads((run.run_dir / "actors" / f"{c}.json").read_text()) for c in run.cars}
    learner = json.loads((run.run_dir / "learner.json").read_text())
    produced = sum(a["transitions_produced"] for a in actors.values())
    settle = buffer_full_at if buffer_full_at is not None else drove_s / 2
    stored_series = samples["stored"]
    steady = [(t, v) for t, v in stored_series if t >= settle]
    ups = [(t, v) for t, v in samples["updates"] if t >= settle]
    return {
        "mode": mode, "cars": cars, "drove_s": round(drove_s, 1), "flow_window": run.cfg.flow_window,
        "steps": sum(a["steps"] for a in actors.values()),
        "collisions": sum(a["crashes"] for a in actors.values()),
        "control_period_ms_p99_worst": max(a["control_period_ms"]["p99"] for a in actors.values()),
        "overruns": sum(a["control_period_ms"]["overruns"] for a in actors.values()),
        "flow_waits": sum(a["flow_waits"] for a in actors.values()),
        "flow_wait_s_per_car": round(sum(a["flow_wait_s"] for a in actors.values()) / cars, 1),
        "transitions_produced": produced,
        "transitions_stored": learner["transitions_stored"],
        "all_ingested": learner["transitions_stored"] == produced
        and all(learner["by_car"].get(c, 0) == a["transitions_produced"] for c, a in actors.items()),
        "lost": {"queue_full": sum(a["experience"]["dropped_queue_full"] for a in actors.values()),
                 "spool_full": sum(a["experience"]["spool_lost_transitions"] for a in actors.values()),
                 "learner_skipped": learner["transitions_skipped"]},
        "duplicates_received": sum(c["duplicates"] for c in learner["receiver"]["cars"].values()),
        "receiver_queue_drops": learner["receiver"]["queue_drops"],
        "unacked_at_exit": sum(a["unacked_at_exit"] for a in actors.values()),
        "ingest_per_s": round(learner["transitions_stored"] / drove_s, 1),
        "ingest_per_s_steady": _rate(steady),
        "learner_updates": learner["learner_updates"],
        "updates_per_s_steady": _rate(ups),
        "buffer_full_at_s": buffer_full_at,
        "learner_rss_mb": trend(samples["rss_mb"], settle),
        "receiver_queued": trend(samples["receiver_queued"], settle),
        "learner_inbox": trend(samples["inbox"], settle),
        "sender_queued_max_over_cars": trend(samples["sender_queued"], settle),
        "in_flight_max_over_cars": trend(samples["in_flight"], settle),
        "spool_batches_max_over_cars": trend(samples["spool_batches"], settle),
    }


def cfg_buffer(cfg: DistributedConfig) -> int:
    return cfg.train.td3.buffer_size


def _rate(pts: list[tuple[float, float]]) -> float | None:
    if len(pts) < 2:
        return None
    (t0, v0), (t1, v1) = pts[0], pts[-1]
    return round((v1 - v0) / (t1 - t0), 1) if t1 > t0 else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cars", type=int, default=8)
    p.add_argument("--minutes", type=float, default=10.0, help="per mode")
    p.add_argument("--modes", nargs="+", default=["paced", "burst"], choices=["paced", "burst"])
    args = p.parse_args()
    out = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "niceness": os.nice(0), "modes": {}}
    for mode in args.modes:
        print(f"load: {mode}, {args.cars} cars, {args.minutes} min ...", file=sys.stderr, flush=True)
        with tempfile.TemporaryDirectory() as d:
            out["modes"][mode] = run_mode(mode, args.cars, args.minutes, Path(d))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
