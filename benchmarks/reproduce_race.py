"""Learning to race under the racing supervisor, against the field's lap times.

    python benchmarks/reproduce_race.py [--maps f1_aut,f1_esp,f1_gbr,f1_mco] [--seeds 0,1,2]
                                        [--steps 10000] [--methods race,baseline] [--baseline-steps 10000]
                                        [--laps 20] [--jobs 2] [--out runs/reproduce_race]

On each map and seed:
- `race`:     TD3 picks steering and speed under the racing supervisor (the `race` recipe,
              docs/racing.md), `--steps` steps; every crash while training is counted;
- `baseline`: the same agent without a supervisor: crash -> reset, the progress reward
              (`--baseline-steps`, also run at 100,000 for the comparison the docs give).
Each policy then drives `--laps` laps without the supervisor on its own map, and on the
other maps and BrandsHatch (held-out tracks).  Writes results.json, fig_race_laps.png
(mean lap per map beside the anchors) and fig_race_lap.png (one fast lap coloured by
speed) into --out, and prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tracks import MAPS_DIR, PAPER_MAPS, track_yaml  # noqa: E402

HELD_OUT = ("BrandsHatch",)
# mean lap (s) on AUT, ESP, GBR, MCO: the anchors (same maps and vehicle model)
ANCHORS = {
    "SafeRaceLearning (safe, <= 6 m/s)": (35.0, 77.0, 70.0, 60.0),
    "end-to-end TD3 (50-60 k steps)": (19.94, 46.37, 40.22, 34.93),
    "TAL (100 k steps)": (20.4, 43.4, 35.0, 32.8),
    "raceline profile (a_y <= 4.45)": (19.95, 44.89, 36.13, 32.82),
    "optimisation + tracking": (16.79, 35.92, 31.24, 28.08),
}
TAL = dict(zip(PAPER_MAPS, ANCHORS["TAL (100 k steps)"]))
OPTIMAL = dict(zip(PAPER_MAPS, ANCHORS["optimisation + tracking"]))


def run_job(method: str, name: str, seed: int, steps: int, laps: int, maps_dir: str, others: list[str],
            out_dir: str) -> dict:
    """One training run, its evaluation on its map and on the others (a worker process)."""
    import torch

    from learner.config import TrainConfig
    from learner.evaluate import evaluate, policy_driver
    from learner.inline import train_inline
    from shared.policy import NumpyPolicy, load_policy
    from shared.track import load_track
    from vehicle.supervisor import supervisor_for

    torch.set_num_threads(1)
    track = load_track(track_yaml(maps_dir, name))
    run_dir = Path(out_dir) / f"{name}-{method}-s{seed}-{steps}"
    baseline = method == "baseline"
    config = TrainConfig.from_recipe("race", steps=steps, seed=seed, baseline=baseline)
    t0 = time.perf_counter()
    summary = train_inline(track, config, None if baseline else supervisor_for(track, race=True), run_dir)
    policy = NumpyPolicy(load_policy(run_dir))
    record = {"method": method, "map": name, "seed": seed, "steps": steps, "run_dir": str(run_dir),
              "train": {k: summary[k] for k in ("wall_s", "laps", "interventions", "emergencies", "crashes",
                                                 "learner_updates")},
              "train_wall_s": round(time.perf_counter() - t0, 1), "eval": {}}
    for other in [name, *others]:
        t = track if other == name else load_track(track_yaml(maps_dir, other))
        ev = evaluate(t, policy_driver(policy), laps=laps, seed=seed)
        record["eval"][other] = ev.summary
        if other == name and ev.summary["laps_completed"]:
            best = min((r for r in ev.laps if r.completed), key=lambda r: r.time_s)
            record["fast_lap"] = {"path": best.path.round(3).tolist(), "speed": best.speed.round(3).tolist(),
                                  "time_s": best.time_s}
    record["wall_s"] = round(time.perf_counter() - t0, 1)
    (run_dir / "record.json").write_text(json.dumps(record) + "\n")
    return record


def _mean(values):
    values = [v for v in values if v is not None]
    return round(statistics.fmean(values), 3) if values else None


def table(records: list[dict], laps: int) -> dict:
    """(method, steps) -> map -> the seeds' figures on their own map, and held-out ones."""
    out: dict = {}
    for r in records:
        row = out.setdefault(f"{r['method']}@{r['steps']}", {}).setdefault(r["map"], {"seeds": []})
        own = r["eval"][r["map"]]
        row["seeds"].append(r["seed"])
        row.setdefault("crashes_training", []).append(r["train"]["crashes"])
        row.setdefault("interventions_training", []).append(r["train"]["interventions"])
        row.setdefault("laps_completed", []).append(own["laps_completed"])
        row.setdefault("mean_lap_s", []).append(own["mean_lap_time_s"])
        row.setdefault("mean_speed_m_s", []).append(own["mean_speed_m_s"])
        for other, ev in r["eval"].items():
            if other != r["map"]:
                held = row.setdefault("held_out", {}).setdefault(other, {"laps_completed": [], "mean_lap_s": []})
                held["laps_completed"].append(ev["laps_completed"])
                held["mean_lap_s"].append(ev["mean_lap_time_s"])
    for rows in out.values():
        for name, row in rows.items():
            row["mean_lap_over_seeds_s"] = _mean(row["mean_lap_s"])
            row["all_laps_every_seed"] = all(n == laps for n in row["laps_completed"])
            if name in TAL and row["mean_lap_over_seeds_s"] is not None:
                row["vs_tal"] = round(row["mean_lap_over_seeds_s"] / TAL[name], 3)
                row["vs_optimisation"] = round(row["mean_lap_over_seeds_s"] / OPTIMAL[name], 3)
    return out


def bars(tab: dict, steps: int, laps: int) -> dict:
    rows = tab.get(f"race@{steps}", {})
    paper = [rows.get(m) for m in PAPER_MAPS]
    if not all(paper):
        return {}
    return {"zero_crashes_training": all(sum(r["crashes_training"]) == 0 for r in paper),
            f"{laps}_of_{laps}_laps_every_seed": all(r["all_laps_every_seed"] for r in paper),
            "no_slower_than_tal": all(max((t for t in r["mean_lap_s"] if t is not None), default=1e9) <= TAL[m]
                                      and r["all_laps_every_seed"] for m, r in zip(PAPER_MAPS, paper))}


def plot(tab: dict, records: list[dict], steps: int, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(9, 4.5))
    names = list(ANCHORS) + [f"ours: {k}" for k in tab]
    width = 0.8 / len(names)
    x = np.arange(len(PAPER_MAPS))
    for i, label in enumerate(names):
        if label in ANCHORS:
            ys = ANCHORS[label]
        else:
            rows = tab[label.removeprefix("ours: ")]
            ys = [rows.get(m, {}).get("mean_lap_over_seeds_s") or np.nan for m in PAPER_MAPS]
        ax.bar(x + (i - len(names) / 2 + 0.5) * width, ys, width, label=label,
               hatch="" if label in ANCHORS else "//")
    ax.set_xticks(x, PAPER_MAPS)
    ax.set_ylabel("mean lap (s), lower is faster")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "fig_race_laps.png", dpi=110)
    plt.close(fig)

    fast = [r for r in records if r["method"] == "race" and r["steps"] == steps and "fast_lap" in r]
    if not fast:
        return
    from shared.track import load_track
    best = min(fast, key=lambda r: r["fast_lap"]["time_s"] / TAL.get(r["map"], 1.0))
    track = load_track(track_yaml(MAPS_DIR, best["map"]))
    path, speed = np.asarray(best["fast_lap"]["path"]), np.asarray(best["fast_lap"]["speed"])
    fig, ax = plt.subplots(figsize=(8, 7))
    rows, cols = track.free.shape
    ox, oy, _ = track.origin
    ax.imshow(~track.free, origin="lower", cmap="Greys", vmin=0, vmax=1.6,
              extent=(ox, ox + cols * track.resolution, oy, oy + rows * track.resolution))
    sc = ax.scatter(path[1:, 0], path[1:, 1], c=speed[:len(path) - 1], cmap="plasma", s=6)
    fig.colorbar(sc, ax=ax, label="speed (m/s)")
    ax.set_title(f"{best['map']}, seed {best['seed']}: {best['fast_lap']['time_s']:.2f} s, without the supervisor")
    ax.set_xlim(path[:, 0].min() - 2, path[:, 0].max() + 2)
    ax.set_ylim(path[:, 1].min() - 2, path[:, 1].max() + 2)
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(out / "fig_race_lap.png", dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=",".join(PAPER_MAPS))
    ap.add_argument("--maps-dir", default=str(MAPS_DIR))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--methods", default="race,baseline")
    ap.add_argument("--baseline-steps", default="10000", help="comma-separated step counts for the baseline")
    ap.add_argument("--laps", type=int, default=20)
    ap.add_argument("--held-out", default=",".join(HELD_OUT), help="tracks only driven, never trained on")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default="runs/reproduce_race")
    args = ap.parse_args()
    maps, seeds = args.maps.split(","), [int(s) for s in args.seeds.split(",")]
    held = [h for h in args.held_out.split(",") if h and track_yaml(args.maps_dir, h) is not None]
    missing = [m for m in maps if track_yaml(args.maps_dir, m) is None]
    if missing:
        sys.exit(f"reproduce_race: error: --maps: not in {args.maps_dir}: {missing}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for method in args.methods.split(","):
        for steps in ([args.steps] if method == "race" else [int(s) for s in args.baseline_steps.split(",")]):
            for m in maps:
                for seed in seeds:
                    others = [o for o in maps if o != m] + held
                    jobs.append((method, m, seed, steps, args.laps, args.maps_dir, others, str(out)))
    jobs.sort(key=lambda j: -j[3])
    from kernels.cache import kernel_for
    from shared.track import load_track
    for m in maps:                                   # each racing kernel built (or found) once, here
        kernel_for(load_track(track_yaml(args.maps_dir, m)), race=True)
    start = time.perf_counter()
    records = []
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        for i, f in enumerate(as_completed([pool.submit(run_job, *j) for j in jobs]), 1):
            r = f.result()
            records.append(r)
            own = r["eval"][r["map"]]
            print(f"[{i}/{len(jobs)}] {r['map']} {r['method']}@{r['steps']} seed {r['seed']}: "
                  f"{r['train']['crashes']} crashes training, {own['laps_completed']}/{own['laps']} laps, "
                  f"mean {own['mean_lap_time_s']} s ({r['wall_s']} s)", file=sys.stderr, flush=True)
    records.sort(key=lambda r: (r["map"], r["method"], r["steps"], r["seed"]))
    tab = table(records, args.laps)
    result = {"benchmark": "reproduce_race", "machine": platform.machine(), "cpus": os.cpu_count(),
              "load_average": os.getloadavg(), "maps": maps, "held_out": held, "seeds": seeds, "steps": args.steps,
              "eval_laps": args.laps, "wall_s": round(time.perf_counter() - start, 1), "anchors": ANCHORS,
              "table": tab, "bars": bars(tab, args.steps, args.laps)}
    (out / "results.json").write_text(json.dumps({**result, "runs": records}, indent=1) + "\n")
    plot(tab, records, args.steps, out)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
