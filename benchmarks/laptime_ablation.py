"""Lap-time ablation: which supervised-training choice moves lap time, on the hard cases.

    python benchmarks/laptime_ablation.py [--variants base,fast,no-near-labels,...]
                                          [--cases f1_aut:1,f1_mco:2,...] [--laps 5] [--jobs 2]

Each variant is the `base` -- the `fast` recipe without its lap-time and robustness
settings (margin labels, heading noise, spatial smoothness, lap-time labels, the greedy
pull): supervisor labels, 10-step returns, 4 updates per step, an averaged policy --
with some changes.  `fast` itself is the variant `fast`; `fast-before-pull` is `fast`
as it was before the greedy pull and the lap-time labels joined it (margin labels,
heading noise, spatial smoothness), and the `fast-before-pull+...` variants change that.
Each is trained for 3,000 steps on every (map, seed) case under the real supervisor and
its exported policy (and the current actor) evaluated without the supervisor.  The
default cases are the six (map, seed) pairs where `base` lapped slowest against pure
pursuit in `benchmarks/reproduce.py`.  Prints one JSON object: per variant and case the
laps completed, mean lap time, lap time / pure pursuit's, mean |steering|; and per
variant the means.  Runs are deterministic for their seeds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from shared.recipes import RECIPES

MAPS_DIR = Path(__file__).resolve().parents[2] / "shared" / "maps"
HARD_CASES = "f1_aut:1,f1_mco:2,f1_gbr:2,f1_aut:2,f1_gbr:1,f1_esp:1"

# what fast adds to the base, as the recipe tables have it; BEFORE_PULL: fast before the greedy pull and the
# lap-time labels (margin labels, heading noise, spatial smoothness)
_ACTOR, _TD3 = RECIPES["fast"].actor, RECIPES["fast"].td3
FAST = {**{k: _ACTOR[k] for k in ("label_margin", "label_heading_noise", "progress_labels", "progress_heading_margin")},
        "td3": {k: _TD3[k] for k in ("smooth_spatial", "greedy_weight")}}
BASE = {"label_margin": 0.0, "label_heading_noise": 0.0, "progress_labels": 0.0, "progress_heading_margin": 0.0,
        "td3": {"smooth_spatial": 0.0, "greedy_weight": 0.0}}
BEFORE_PULL = {"label_margin": 0.1, "label_heading_noise": 0.1, "td3": {"smooth_spatial": 3.0}}


def _pull(weight: float, gap: float = 0.05, td3: dict | None = None, **changes) -> dict:
    """BEFORE_PULL with the greedy pull (and other changes)."""
    return {**BEFORE_PULL, **changes,
            "td3": {**BEFORE_PULL["td3"], "greedy_weight": weight, "greedy_gap": gap, **(td3 or {})}}


# name -> changes to the base (ActorConfig fields; TD3Config fields under "td3")
VARIANTS = {
    "base": {},
    "fast": FAST,
    "fast-before-pull": BEFORE_PULL,
    "temporal-smoothness": {"td3": {"smooth_temporal": 1.0}},
    "spatial-smoothness": {"td3": {"smooth_spatial": 1.0}},
    "spatial-smoothness-0.3": {"td3": {"smooth_spatial": 0.3}},
    "spatial-smoothness-0.1": {"td3": {"smooth_spatial": 0.1}},
    "target-noise-0.05": {"td3": {"policy_noise": 0.05}},
    "exploration-0.05": {"exploration_noise": 0.05},
    "near-spread-0.1": {"counterfactual_spread": 0.1},
    "no-near-labels": {"counterfactual_spread": 0.0},
    "no-near-labels+exploration-0.05": {"counterfactual_spread": 0.0, "exploration_noise": 0.05},
    "no-near-labels+exploration-0.02": {"counterfactual_spread": 0.0, "exploration_noise": 0.02},
    "rejected-labels-only": {"counterfactual_spread": 0.0, "safe_labels": False},
    # labels asked with the heading a little off (label_heading_noise, rad): fast-before-pull is margin 0.1 +
    # spatial 3 + heading noise 0.1
    "margin-0.1+spatial-3": {"label_margin": 0.1, "td3": {"smooth_spatial": 3.0}},
    "margin-0.1+spatial-3+heading-noise-0.05": {"label_margin": 0.1, "label_heading_noise": 0.05,
                                                "td3": {"smooth_spatial": 3.0}},
    **{f"fast-before-pull+heading-noise-{h}": {**BEFORE_PULL, "label_heading_noise": h} for h in (0.15, 0.2)},
    **{f"fast-before-pull+average-{a}": {**BEFORE_PULL, "td3": {**BEFORE_PULL["td3"], "policy_average": a}}
       for a in (0.0005, 0.0003)},
    # the greedy pull (greedy_weight, greedy_gap): the actor pulled to where its critic says it should be
    **{f"fast-before-pull+greedy-{w}" + (f"-gap-{g}" if g != 0.05 else ""): _pull(w, g)
       for w, g in ((1.0, 0.05), (3.0, 0.05), (3.0, 0.1))},
    "fast-before-pull+greedy-1.0-no-heading-noise": _pull(1.0, label_heading_noise=0.0),
    "fast-before-pull+greedy-1.0+margin-0.07": _pull(1.0, label_margin=0.07),
    "fast-before-pull+greedy-1.0+spatial-5.0": _pull(1.0, td3={"smooth_spatial": 5.0}),
    **{f"fast-before-pull+greedy-{w}+progress-{p}": _pull(w, progress_labels=p, progress_heading_margin=0.3)
       for w, p in ((3.0, 0.3), (3.0, 1.0), (1.0, 1.0))},
    # lap-time labels (progress_labels): accepted candidates valued by the model's progress over pure pursuit
    **{f"margin-{m}+spatial-3+progress-{w}" + (f"+heading-{h}" if h else ""):
       {"label_margin": m, "progress_labels": w, "progress_heading_margin": h, "td3": {"smooth_spatial": 3.0}}
       for m, w, h in [(0.1, 1.0, 0), (0.1, 3.0, 0), (0.1, 10.0, 0), (0.15, 3.0, 0), (0.15, 10.0, 0),
                       (0.1, 1.0, 0.15), (0.1, 1.0, 0.3), (0.1, 0.3, 0.3), (0.1, 0.2, 0.3)]},
    "margin-0.1+spatial-3+shortfall-1.0+heading-0.3": {"label_margin": 0.1, "progress_labels": 1.0,
                                                       "progress_heading_margin": 0.3, "progress_above_pursuit": False,
                                                       "td3": {"smooth_spatial": 3.0}},
    **{f"fast-before-pull+progress-{w}": {**BEFORE_PULL, "progress_labels": w, "progress_heading_margin": 0.3}
       for w in (0.3, 1.0)},
    # margin labels (label_margin, rad), alone and with spatial smoothness (docs/learning.md)
    "margin-0.1": {"label_margin": 0.1},
    "margin-0.05+spatial": {"label_margin": 0.05, "td3": {"smooth_spatial": 1.0}},
    "margin-0.1+spatial": {"label_margin": 0.1, "td3": {"smooth_spatial": 1.0}},
    "margin-0.1+spatial-0.3": {"label_margin": 0.1, "td3": {"smooth_spatial": 0.3}},
    "margin-0.1+spatial-3-sigma-0.01": {"label_margin": 0.1, "td3": {"smooth_spatial": 3.0, "smooth_sigma": 0.01}},
    "margin-0.1+spatial-3-sigma-0.04": {"label_margin": 0.1, "td3": {"smooth_spatial": 3.0, "smooth_sigma": 0.04}},
    "margin-0.1+spatial-10": {"label_margin": 0.1, "td3": {"smooth_spatial": 10.0}},
    "margin-0.1+spatial-3-sigma-0.08": {"label_margin": 0.1, "td3": {"smooth_spatial": 3.0, "smooth_sigma": 0.08}},
    "margin-0.07+spatial-3-sigma-0.04": {"label_margin": 0.07, "td3": {"smooth_spatial": 3.0, "smooth_sigma": 0.04}},
    "margin-0.1+spatial-3+near-spread-0.1": {"label_margin": 0.1, "counterfactual_spread": 0.1,
                                             "td3": {"smooth_spatial": 3.0}},
    "margin-0.1+spatial-3+near-spread-0.15": {"label_margin": 0.1, "counterfactual_spread": 0.15,
                                              "td3": {"smooth_spatial": 3.0}},
    "margin-0.15+spatial-3+near-spread-0.1": {"label_margin": 0.15, "counterfactual_spread": 0.1,
                                              "td3": {"smooth_spatial": 3.0}},
    "margin-0.15+spatial-3-sigma-0.04+near-spread-0.1": {"label_margin": 0.15, "counterfactual_spread": 0.1,
                                                         "td3": {"smooth_spatial": 3.0, "smooth_sigma": 0.04}},
    "margin-0.12+spatial-3+near-spread-0.1": {"label_margin": 0.12, "counterfactual_spread": 0.1,
                                              "td3": {"smooth_spatial": 3.0}},
    "soft-margin-0.1+spatial-3-sigma-0.04": {"label_margin": 0.1, "margin_reward": -0.5,
                                             "td3": {"smooth_spatial": 3.0, "smooth_sigma": 0.04}},
}


def run_case(variant: str, map_file: str, seed: int, laps: int, out_dir: str) -> dict:
    import torch

    from learner.evaluate import evaluate, policy_driver, pure_pursuit_driver
    from learner.config import TrainConfig
    from learner.inline import train_inline
    from vehicle.supervisor import supervisor_for
    from shared.policy import NumpyPolicy, load_policy
    from shared.track import load_track

    torch.set_num_threads(1)
    track = load_track(map_file)
    changes = json.loads(json.dumps(VARIANTS[variant]))
    td3 = {**BASE["td3"], **changes.pop("td3", {})}
    actor = {**{k: v for k, v in BASE.items() if k != "td3"}, **changes}
    config = TrainConfig.from_recipe("fast", steps=3000, seed=seed, actor=actor, td3=td3)
    run_dir = Path(out_dir) / variant / f"{track.name}-s{seed}"
    t0 = time.perf_counter()
    summary = train_inline(track, config, supervisor_for(track), run_dir)
    pp = evaluate(track, pure_pursuit_driver(track), laps=laps, seed=seed).summary["mean_lap_time_s"]
    record = {"variant": variant, "map": track.name, "seed": seed, "interventions": summary["interventions"],
              "emergencies": summary["emergencies"], "train_wall_s": round(time.perf_counter() - t0, 1)}
    for which in ("policy", "policy_current"):
        path = run_dir / f"{which}.npz"
        if path.is_file():
            ev = evaluate(track, policy_driver(NumpyPolicy(load_policy(path))), laps=laps, seed=seed).summary
            t = ev["mean_lap_time_s"]
            record[which] = {"laps_completed": ev["laps_completed"], "laps": ev["laps"], "mean_lap_time_s": t,
                             "vs_pure_pursuit": round(t / pp, 4) if t else None,
                             "mean_abs_steering_rad": ev["mean_abs_steering_rad"]}
    return record


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, from {','.join(VARIANTS)}")
    ap.add_argument("--cases", default=HARD_CASES, help="comma-separated map:seed pairs")
    ap.add_argument("--laps", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--maps-dir", default=str(MAPS_DIR))
    ap.add_argument("--out", default="runs/laptime")
    args = ap.parse_args()
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        sys.exit(f"laptime_ablation: error: --variants: unknown {unknown}; choose from {list(VARIANTS)}")
    cases = []
    for c in args.cases.split(","):
        name, _, seed = c.partition(":")
        path = Path(args.maps_dir) / name / f"{name}.yaml"
        if not path.is_file() or not seed.isdigit():
            sys.exit(f"laptime_ablation: error: --cases: {c!r} is not map:seed with a map in {args.maps_dir}")
        cases.append((str(path), int(seed)))

    from kernels.cache import kernel_for
    from shared.track import load_track
    for path in sorted({p for p, _ in cases}):          # build (or find) each kernel once, here
        kernel_for(load_track(path))
    records = []
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_case, v, p, s, args.laps, args.out) for v in variants for p, s in cases]
        for f in as_completed(futures):
            r = f.result()
            records.append(r)
            print(f"{r['variant']} {r['map']} seed {r['seed']}: {r['policy']['laps_completed']}/{args.laps}, "
                  f"x{r['policy']['vs_pure_pursuit']} of pure pursuit", file=sys.stderr, flush=True)
    summary = {}
    for v in variants:
        rs = [r for r in records if r["variant"] == v]
        ratios = [r["policy"]["vs_pure_pursuit"] for r in rs if r["policy"]["vs_pure_pursuit"]]
        summary[v] = {"laps_completed": sum(r["policy"]["laps_completed"] for r in rs), "laps": args.laps * len(rs),
                      "lap_time_vs_pure_pursuit_mean": round(statistics.fmean(ratios), 4) if ratios else None,
                      "lap_time_vs_pure_pursuit_max": max(ratios) if ratios else None,
                      "mean_abs_steering_rad": round(statistics.fmean(r["policy"]["mean_abs_steering_rad"]
                                                                      for r in rs), 4),
                      "interventions_mean": round(statistics.fmean(r["interventions"] for r in rs), 1)}
    records.sort(key=lambda r: (r["variant"], r["map"], r["seed"]))
    print(json.dumps({"benchmark": "laptime_ablation", "cases": args.cases, "laps": args.laps,
                      "variants": summary, "runs": records}))


if __name__ == "__main__":
    main()
