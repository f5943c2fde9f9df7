"""Reproduce the paper's simulation study, then train in half the steps.

    python benchmarks/reproduce.py [--quick] [--maps f1_aut,f1_esp,f1_gbr,f1_mco] [--seeds 0,1,2]
                                   [--methods ...] [--jobs 2] [--out runs/reproduce]

On each map and seed (docs/design.md §1, §4):
- `paper`:        supervised TD3 with the paper's settings (2 updates per step), 6,000 steps,
                  evaluated at 3,000 and 6,000 steps;
- `ours`:         supervised TD3, the `fast` recipe: 4 updates per step, 10-step returns,
                  32 supervisor labels per step (with margin labels, heading noise and
                  lap-time values), an averaged actor, spatial smoothness and the greedy
                  pull, 3,000 steps;
- `utd`, `nstep`, `labels`: each of those three changes alone, 3,000 steps (the ablation);
- `baseline`:     conventional crash-and-reset TD3, 40,000 steps;
- `pure-pursuit`: the scripted driver on the centerline.
Every policy is evaluated for 20 laps without the supervisor.  Writes results.json (every
run), fig5_training.png (training curves), fig6_results.png (success rate and normalised
lap time) into --out, and prints one JSON object with the table and the bars.
`--quick`: seed 0, 3,000 / 10,000 steps, 5 laps, no ablation: a few minutes.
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

from shared.recipes import RECIPES

MAPS = ("f1_aut", "f1_esp", "f1_gbr", "f1_mco")
MAPS_DIR = Path(__file__).resolve().parents[2] / "shared" / "maps"

# name -> (mode, steps, steps to evaluate at, recipe, changes to it)
# the labels as the ablation measured them: fast's, without what it adds for lap time and margin
FAST = {"actor": {k: RECIPES["fast"].actor[k] for k in ("counterfactuals", "counterfactual_spread", "safe_labels")}}
METHODS = {
    # the paper's training; the averaged actor is kept too (it does not change training) so
    # that `paper+average` shows what averaging alone buys
    "paper": ("supervised", 6000, (3000, 6000), "paper", {"td3": {"policy_average": 0.001}}),
    "ours": ("supervised", 3000, (3000,), "fast", {}),
    # the ablation: each of the fast recipe's three changes alone, on top of the paper's settings
    "utd": ("supervised", 3000, (3000,), "paper", {"td3": {"updates_per_step": 4.0}}),
    "nstep": ("supervised", 3000, (3000,), "paper", {"td3": {"n_step": 10}}),
    "labels": ("supervised", 3000, (3000,), "paper", FAST),
    "baseline": ("baseline", 40000, (40000,), "paper", {}),
    "pure-pursuit": ("scripted", 0, (0,), None, {}),
}
QUICK_STEPS = {"paper": 3000, "ours": 3000, "utd": 3000, "nstep": 3000, "labels": 3000, "baseline": 10000}


def map_path(name: str, maps_dir: Path) -> Path:
    p = Path(name)
    return p if p.suffix == ".yaml" else maps_dir / name / f"{name}.yaml"


def job_config(method: str, steps: int, seed: int, eval_at: tuple[int, ...]):
    """The TrainConfig a (method, steps, seed) run trains with (None: the scripted driver)."""
    from learner.config import TrainConfig

    mode, _, _, recipe, changes = METHODS[method]
    if mode == "scripted":
        return None
    return TrainConfig.from_recipe(recipe, steps=steps, seed=seed, baseline=mode == "baseline",
                                   snapshot_every=min(eval_at), actor=changes.get("actor"), td3=changes.get("td3"))


def run_job(method: str, map_file: str, seed: int, steps: int, eval_at: tuple[int, ...], laps: int,
            out_dir: str) -> dict:
    """One training run and its evaluations (in a worker process)."""
    import torch

    from learner.evaluate import evaluate, policy_driver, pure_pursuit_driver
    from learner.inline import train_inline
    from vehicle.supervisor import supervisor_for
    from shared.policy import NumpyPolicy, load_policy
    from shared.track import load_track

    torch.set_num_threads(1)
    mode, _, _, recipe, changes = METHODS[method]
    track = load_track(map_file)
    run_dir = Path(out_dir) / f"{track.name}-{method}-s{seed}"
    record = {"method": method, "map": track.name, "seed": seed, "run_dir": str(run_dir)}
    t0 = time.perf_counter()
    if mode == "scripted":
        record["evals"] = {"0": evaluate(track, pure_pursuit_driver(track), laps=laps, seed=seed).summary}
        record["wall_s"] = round(time.perf_counter() - t0, 1)
        return _keep(record, steps, laps)
    supervisor = None if mode == "baseline" else supervisor_for(track)
    config = job_config(method, steps, seed, eval_at)
    summary = train_inline(track, config, supervisor, run_dir)
    record["train"] = {k: v for k, v in summary.items() if k != "config"}
    record["evals"], record["evals_other"] = {}, {}
    for at in eval_at:
        stem = run_dir / "policy" if at == steps else run_dir / "policies" / f"step_{at:06d}"
        files = {"averaged": Path(f"{stem}.npz"), "current": Path(f"{stem}_current.npz")}
        if not files["current"].is_file():
            files = {"current": files["averaged"]}
        # the paper's method deploys the current actor; the fast recipe the averaged one
        main = "current" if method == "paper" else "averaged" if "averaged" in files else "current"
        for which, path in files.items():
            ev = evaluate(track, policy_driver(NumpyPolicy(load_policy(path))), laps=laps, seed=seed).summary
            (record["evals"] if which == main else record["evals_other"])[str(at)] = ev
    record["wall_s"] = round(time.perf_counter() - t0, 1)
    return _keep(record, steps, laps)


def _keep(record: dict, steps: int, laps: int) -> dict:
    """Write the record beside its run, so --resume can reuse it."""
    record["steps"], record["laps"] = steps, laps
    path = Path(record["run_dir"])
    path.mkdir(parents=True, exist_ok=True)
    (path / "record.json").write_text(json.dumps(record) + "\n")
    return record


def _with_defaults(config: dict) -> dict:
    """A stored config in today's fields: options added since it was written at their
    defaults, options dropped since (unset then) left out."""
    from learner.config import TrainConfig

    def fill(default: dict, stored: dict) -> dict:
        return {k: fill(v, stored.get(k) or {}) if isinstance(v, dict) else stored.get(k, v)
                for k, v in default.items()}

    return fill(TrainConfig().to_dict(), config)


def _reusable(method: str, map_file: str, seed: int, steps: int, eval_at: tuple[int, ...], laps: int,
              out_dir: str) -> dict | None:
    """The run's earlier record, if it trained with the same config and was evaluated alike."""
    run_dir = Path(out_dir) / f"{Path(map_file).stem}-{method}-s{seed}"
    if not (run_dir / "record.json").is_file():
        return None
    record = json.loads((run_dir / "record.json").read_text())
    config = job_config(method, steps, seed, eval_at)
    same = config is None or _with_defaults(json.loads((run_dir / "summary.json").read_text())["config"]) \
        == config.to_dict()
    return record if same and (record.get("steps"), record.get("laps")) == (steps, laps) else None


# ------------------------------------------------------------------ tables
def _mean(values):
    values = [v for v in values if v is not None]
    return round(statistics.fmean(values), 4) if values else None


def table(records: list[dict]) -> dict:
    """map -> "method@steps" -> success, lap time and smoothness over seeds."""
    out: dict = {}
    other_name = {"paper": "paper+average", "ours": "ours-no-average"}
    for r in records:
        for at, ev in r["evals"].items():
            key = r["method"] if r["method"] == "pure-pursuit" else f"{r['method']}@{at}"
            out.setdefault(r["map"], {}).setdefault(key, []).append(ev)
        for at, ev in r.get("evals_other", {}).items():
            out.setdefault(r["map"], {}).setdefault(f"{other_name.get(r['method'], r['method'] + '-other')}@{at}",
                                                     []).append(ev)
    result = {}
    for m, by in out.items():
        result[m] = {}
        for key, evs in by.items():
            result[m][key] = {
                "seeds": len(evs),
                "success_rate_mean": _mean([e["success_rate"] for e in evs]),
                "success_rate_min": min(e["success_rate"] for e in evs),
                "mean_lap_time_s": _mean([e["mean_lap_time_s"] for e in evs]),
                "normalised_lap_time": _mean([e["normalised_lap_time"] for e in evs]),
                "mean_abs_steering_rad": _mean([e["mean_abs_steering_rad"] for e in evs]),
                "total_curvature": _mean([e["total_curvature"] for e in evs]),
            }
    return result


def training_stats(records: list[dict]) -> dict:
    out: dict = {}
    for r in records:
        if "train" in r:
            out.setdefault(r["map"], {}).setdefault(r["method"], []).append(r["train"])
    return {m: {k: {"interventions_mean": _mean([t["interventions"] for t in ts]),
                    "crashes_mean": _mean([t["crashes"] for t in ts]),
                    "intervention_free_from_step_max": max((t["intervention_free_from_step"] or 0) for t in ts),
                    "wall_s_mean": _mean([t["wall_s"] for t in ts])}
                for k, ts in by.items()} for m, by in out.items()}


def bars(tab: dict) -> dict:
    """The issue's bars for `ours@3000`: 100 % success everywhere, lap times <= pure pursuit's."""
    ok_success, ok_time, detail = True, True, {}
    for m, by in tab.items():
        ours, pp = by.get("ours@3000"), by.get("pure-pursuit")
        if ours is None:
            continue
        s = ours["success_rate_min"] == 1.0
        t = (pp is not None and ours["mean_lap_time_s"] is not None and pp["mean_lap_time_s"] is not None
             and ours["mean_lap_time_s"] <= pp["mean_lap_time_s"])
        detail[m] = {"all_seeds_100pct": s, "lap_time_le_pure_pursuit": t,
                     "ours_lap_s": ours["mean_lap_time_s"], "pure_pursuit_lap_s": pp and pp["mean_lap_time_s"]}
        ok_success &= s
        ok_time &= t
    return {"success_100pct_all_maps_all_seeds_in_3000_steps": ok_success and bool(detail),
            "lap_time_no_worse_than_pure_pursuit": ok_time and bool(detail), "per_map": detail}


# ----------------------------------------------------------------- figures
def _log_curve(run_dir: Path, column: str):
    import csv

    with open(run_dir / "log.csv") as f:
        rows = list(csv.DictReader(f))
    return [int(r["step"]) for r in rows], [float(r[column]) for r in rows]


def plot_training(records: list[dict], path: Path, out: Path) -> None:
    """Fig. 5: failures per 100 steps while training (interventions under the supervisor,
    crashes for the baseline), mean over seeds, one panel per map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    maps = sorted({r["map"] for r in records if "train" in r})
    if not maps:
        return
    fig, axes = plt.subplots(1, len(maps), figsize=(4.2 * len(maps), 3.4), squeeze=False)
    styles = {"paper": ("tab:blue", "interventions"), "ours": ("tab:green", "interventions"),
              "baseline": ("tab:red", "crashes")}
    for ax, m in zip(axes[0], maps):
        for method, (color, column) in styles.items():
            runs = [r for r in records if r["map"] == m and r["method"] == method and "train" in r]
            if not runs:
                continue
            curves = [_log_curve(out / Path(r["run_dir"]).name, column) for r in runs]
            n = min(len(c[0]) for c in curves)
            steps = np.array(curves[0][0][:n])
            y = np.mean([c[1][:n] for c in curves], axis=0) * 5          # per 20 steps -> per 100
            k = 10 if method != "baseline" else 25                         # moving average window
            smooth = np.convolve(y, np.ones(k) / k, mode="same")
            ax.plot(steps, smooth, color=color, lw=1.3, label=f"{method} ({column})")
        ax.set_xscale("log")
        ax.set_title(m)
        ax.set_xlabel("training steps")
        ax.set_ylabel("per 100 steps")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_results(tab: dict, path: Path) -> None:
    """Fig. 6: success rate and normalised lap time per map and method (mean over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    maps = sorted(tab)
    keys = [k for k in ("paper@6000", "ours@3000", "baseline@40000", "baseline@10000", "paper@3000",
                        "pure-pursuit") if any(k in tab[m] for m in maps)]
    if not maps or not keys:
        return
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(2.2 * len(maps) + 3, 6), sharex=True)
    width = 0.8 / len(keys)
    x = np.arange(len(maps))
    for i, k in enumerate(keys):
        sr = [tab[m].get(k, {}).get("success_rate_mean") or 0.0 for m in maps]
        lt = [tab[m].get(k, {}).get("normalised_lap_time") or np.nan for m in maps]
        a1.bar(x + i * width, np.array(sr) * 100, width, label=k)
        a2.bar(x + i * width, lt, width, label=k)
    a1.set_ylabel("success rate (%)")
    a1.set_ylim(0, 105)
    a2.set_ylabel("lap time / (length / speed)")
    a2.set_ylim(0.9, 1.05)
    a2.set_xticks(x + 0.4 - width / 2, maps)
    a1.legend(fontsize=8, ncol=3, loc="lower right")
    for a in (a1, a2):
        a.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(result: dict) -> str:
    """The README / docs tables from a results.json."""
    tab, train = result["table"], result.get("training", {})
    maps = sorted(tab)
    order = ["ours@3000", "ours-no-average@3000", "labels@3000", "nstep@3000", "utd@3000", "paper+average@3000",
             "paper@3000", "paper@6000", "baseline@40000", "baseline@10000", "pure-pursuit"]
    keys = [k for k in order if any(k in tab[m] for m in maps)]

    def cell(m, k, field, fmt):
        v = tab[m].get(k, {}).get(field)
        return "–" if v is None else fmt.format(v)

    lines = ["| method | " + " | ".join(maps) + " |", "|---|" + "---|" * len(maps)]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join(
            f"{cell(m, k, 'success_rate_mean', '{:.0%}')} (min {cell(m, k, 'success_rate_min', '{:.0%}')}), "
            f"{cell(m, k, 'mean_lap_time_s', '{:.1f}')} s" for m in maps) + " |")
    out = ["Success rate over seeds (mean, min) and mean lap time:", "", *lines, ""]
    lines = ["| method | " + " | ".join(maps) + " |", "|---|" + "---|" * len(maps)]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join(
            f"{cell(m, k, 'normalised_lap_time', '{:.3f}')} / {cell(m, k, 'mean_abs_steering_rad', '{:.3f}')} / "
            f"{cell(m, k, 'total_curvature', '{:.0f}')}" for m in maps) + " |")
    out += ["Normalised lap time / mean |steering| (rad) / total curvature (1/m):", "", *lines, ""]
    methods = sorted({k for m in train for k in train[m]})
    if methods:
        lines = ["| method | " + " | ".join(maps) + " |", "|---|" + "---|" * len(maps)]
        for k in methods:
            lines.append(f"| {k} | " + " | ".join(
                "–" if k not in train.get(m, {}) else
                f"{train[m][k]['interventions_mean']:.0f} int., {train[m][k]['crashes_mean']:.0f} crashes, "
                f"{train[m][k]['wall_s_mean']:.0f} s" for m in maps) + " |")
        out += ["Training (mean over seeds): interventions, crashes, wall time:", "", *lines, ""]
    return "\n".join(out)


# -------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="seed 0, shorter runs, 5 laps, no ablation")
    ap.add_argument("--maps", default=",".join(MAPS), help="comma-separated map names (or YAML paths)")
    ap.add_argument("--maps-dir", default=str(MAPS_DIR))
    ap.add_argument("--seeds", default=None, help="comma-separated seeds (default 0,1,2; --quick: 0)")
    ap.add_argument("--methods", default=None, help=f"comma-separated, from {','.join(METHODS)}")
    ap.add_argument("--laps", type=int, default=None, help="evaluation laps (default 20; --quick: 5)")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    ap.add_argument("--out", default="runs/reproduce")
    ap.add_argument("--resume", action="store_true",
                    help="reuse the runs already in --out (same config, steps and laps) instead of repeating them")
    ap.add_argument("--report", metavar="results.json", default=None,
                    help="print the markdown tables of an earlier run and exit")
    args = ap.parse_args()
    if args.report:
        print(markdown(json.loads(Path(args.report).read_text())))
        return

    seeds = [int(s) for s in (args.seeds or ("0" if args.quick else "0,1,2")).split(",")]
    default_methods = "paper,ours,baseline,pure-pursuit" if args.quick else ",".join(METHODS)
    methods = (args.methods or default_methods).split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        sys.exit(f"reproduce: error: --methods: unknown {unknown}; choose from {list(METHODS)}")
    laps = args.laps or (5 if args.quick else 20)
    maps = [map_path(m, Path(args.maps_dir)) for m in args.maps.split(",")]
    missing = [str(m) for m in maps if not m.is_file()]
    if missing:
        sys.exit(f"reproduce: error: --maps: missing {missing}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()

    jobs = []
    for method in methods:
        _, steps, eval_at, _, _ = METHODS[method]
        if args.quick and method in QUICK_STEPS:
            steps = QUICK_STEPS[method]
            eval_at = tuple(sorted({min(a, steps) for a in eval_at}))
        for m in maps:
            for seed in seeds:
                jobs.append((method, str(m), seed, steps, eval_at, laps, str(out)))
    jobs.sort(key=lambda j: -j[3])                 # longest first keeps the workers busy
    records = []
    if args.resume:
        kept = [(j, _reusable(*j)) for j in jobs]
        records = [r for _, r in kept if r is not None]
        jobs = [j for j, r in kept if r is None]
    if any(METHODS[j[0]][0] == "supervised" for j in jobs):      # build (or find) each kernel once, here
        from kernels.cache import kernel_for
        from shared.track import load_track
        for m in sorted({j[1] for j in jobs if METHODS[j[0]][0] == "supervised"}):
            kernel_for(load_track(m))
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_job, *j) for j in jobs]
        for i, f in enumerate(as_completed(futures), 1):
            r = f.result()
            records.append(r)
            evs = ", ".join(f"@{k}: {v['laps_completed']}/{v['laps']}" for k, v in r["evals"].items())
            print(f"[{i}/{len(jobs)}] {r['map']} {r['method']} seed {r['seed']}: {evs} ({r['wall_s']} s)",
                  file=sys.stderr, flush=True)
    # every run already in --out on these maps joins the table (other methods and seeds too)
    seen = {(r["method"], r["map"], r["seed"]) for r in records}
    for path in sorted(out.glob("*/record.json")):
        r = json.loads(path.read_text())
        if (r["method"], r["map"], r["seed"]) not in seen and r["map"] in {m.stem for m in maps} \
                and r.get("laps") == laps:
            records.append(r)
    records.sort(key=lambda r: (r["map"], r["method"], r["seed"]))
    tab = table(records)
    result = {
        "benchmark": "reproduce", "quick": args.quick, "machine": platform.machine(), "cpus": os.cpu_count(),
        "maps": [m.stem for m in maps], "seeds": seeds, "methods": methods, "eval_laps": laps,
        "method_settings": {m: {"mode": METHODS[m][0], "steps": METHODS[m][1], "recipe": METHODS[m][3],
                                "changes": METHODS[m][4]} for m in methods},
        "wall_s": round(time.perf_counter() - start, 1),
        "run_wall_s_total": round(sum(r.get("wall_s", 0.0) for r in records), 1),
        "table": tab, "training": training_stats(records), "bars": bars(tab),
    }
    (out / "results.json").write_text(json.dumps({**result, "runs": records}, indent=1) + "\n")
    plot_training(records, out / "fig5_training.png", out)
    plot_results(tab, out / "fig6_results.png")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
