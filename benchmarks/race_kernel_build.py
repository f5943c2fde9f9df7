"""Racing kernel build: time, peak memory, size and safe fraction for 1..N speed levels on
the paper's maps at the paper's resolution (40 cells/m, 41 headings), with the fixed-
speed default kernel as the baseline in the same run, and how much of each map's
raceline (pose, speed) profile the default racing kernel holds safe.

    python benchmarks/race_kernel_build.py [--maps DIR] [--repeats N] [--levels 1,2,3,4,5] [--extra-map NAME]

Prints one JSON object. Every configuration runs in a fresh process (so its peak memory,
`resource.getrusage` maxrss, is its own), numba's cache warm: one build to warm up, then
N timed builds end to end (load the map, cells, transitions, K0, fixed point, save the
file); best and median wall seconds, least CPU seconds. `levels` n takes the first n of
the default racing levels (n = 1: one level, the racing kernel's other parameters); the
extra map also gets six levels (2, 3, 4, 5, 6.5, 8) and seven (2, 3, ..., 8 m/s).
`max_rss_mb` is the peak resident memory of the process through its first build
(interpreter, imports and map included). The load average before and after is recorded:
other work on a shared machine slows a build, the barrier-synchronised fixed point more
than its share.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MAPS = ("f1_aut", "f1_esp", "f1_gbr", "f1_mco")
EXTRA = {"race_6_levels_fine_low": [2.0, 3.0, 4.0, 5.0, 6.5, 8.0],       # finer where the corners are
         "race_7_levels_1ms": [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]}


def one(yaml_path: str, params: dict, repeats: int, coverage: bool) -> dict:
    """Build in this process `repeats` + 1 times (the first warms up); the figures."""
    from kernels import KernelParams, build_kernel, save_kernel
    from kernels.envelope import raceline_coverage
    from shared.track import load_track

    kparams = KernelParams.race(**params) if params.pop("race", False) else KernelParams(**params)
    runs, stages = [], None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "k.kernel"
        for i in range(repeats + 1):
            marks = []
            t0, c0 = time.perf_counter(), time.process_time()
            track = load_track(yaml_path)
            kernel = build_kernel(track, kparams, on_stage=lambda name: marks.append((name, time.perf_counter())))
            marks.append(("save", time.perf_counter()))
            size = save_kernel(kernel, out)
            t1, c1 = time.perf_counter(), time.process_time()
            if i == 0:                  # one build's peak (later builds overlap the last kernel in memory)
                peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            if i < repeats:
                del kernel
            if i:
                runs.append((t1 - t0, c1 - c0))
                if stages is None or t1 - t0 <= min(r[0] for r in runs):
                    ends = [t for _, t in marks[1:]] + [t1]
                    stages = {name: round(end - t, 3) for (name, t), end in zip(marks, ends)}
    result = {"speeds": [float(v) for v in kparams.speed_levels()], "params": kparams.to_dict(),
              "states": kernel.n_states, "safe_states": kernel.safe_states,
              "safe_fraction": round(kernel.safe_states / kernel.n_states, 4), "file_bytes": size,
              "seconds_best": round(min(r[0] for r in runs), 3),
              "seconds_median": round(statistics.median(r[0] for r in runs), 3),
              "cpu_s_best": round(min(r[1] for r in runs), 3), "stages_best": stages,
              "max_rss_mb": round(peak, 1),
              "transient_margin_m": kernel.build.get("transient_margin_m")}
    if coverage:
        result["raceline"] = raceline_coverage(kernel, track)
    return result


def run_one(yaml_path: Path, params: dict, repeats: int, coverage: bool = False) -> dict:
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); from benchmarks.race_kernel_build import one; "
            "print(json.dumps(one(sys.argv[2], json.loads(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == '1')))")
    root = str(Path(__file__).resolve().parents[1])
    run = subprocess.run([sys.executable, "-c", code, root, str(yaml_path), json.dumps(params), str(repeats),
                          "1" if coverage else "0"], capture_output=True, text=True, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    from kernels.params import RACE_SPEEDS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(Path(__file__).resolve().parents[2] / "shared" / "maps"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--levels", default=",".join(str(n) for n in range(1, len(RACE_SPEEDS) + 1)),
                    help="how many of the default levels, comma separated (default: 1 to all)")
    ap.add_argument("--extra-map", default="f1_aut", help="the map that also gets finer levels (none: '')")
    args = ap.parse_args()
    maps = {name: Path(args.maps) / name / f"{name}.yaml" for name in MAPS}
    maps = {name: p for name, p in maps.items() if p.is_file()}
    load_before = os.getloadavg()
    started = time.time()
    results = {}
    for name, path in maps.items():
        rows = {"fixed_speed_default": run_one(path, {}, args.repeats)}
        for n in (int(v) for v in args.levels.split(",")):
            rows[f"race_{n}_levels"] = run_one(path, {"race": True, "speeds": list(RACE_SPEEDS[:n])}, args.repeats,
                                               coverage=n == len(RACE_SPEEDS))
        if name == args.extra_map:
            for label, speeds in EXTRA.items():
                rows[label] = run_one(path, {"race": True, "speeds": speeds}, args.repeats, coverage=True)
        results[name] = rows
    default = f"race_{len(RACE_SPEEDS)}_levels"
    print(json.dumps({
        "benchmark": "race_kernel_build", "machine": platform.machine(), "cpus": os.cpu_count(),
        "python": platform.python_version(), "repeats": args.repeats, "wall_s": round(time.time() - started, 1),
        "load_average": {"before": [round(v, 2) for v in load_before],
                         "after": [round(v, 2) for v in os.getloadavg()]},
        "bar": {"seconds_max": 10.0, "memory_mb_max": 2048},
        "default_speeds": list(RACE_SPEEDS), "maps": results,
        "default_race": {name: {k: rows[default][k] for k in ("seconds_best", "seconds_median", "max_rss_mb",
                                                               "file_bytes", "safe_fraction")}
                         | {"raceline_inside": rows[default]["raceline"].get("inside")}
                         for name, rows in results.items() if default in rows},
    }))


if __name__ == "__main__":
    main()
