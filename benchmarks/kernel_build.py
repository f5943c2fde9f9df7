"""Kernel build time, end to end (load the map, transitions, K0, fixed point, save), on
the paper's maps at the paper's resolution (40 cells/m, 41 headings, 9 modes, 2 m/s) --
for the default kernel (steering in the state, 0.2 s transitions) and for the paper's
(`KernelParams.paper()`) -- and how it grows with cells/m and modes.

    python benchmarks/kernel_build.py [--maps DIR] [--repeats N] [--scaling-map NAME]

Prints one JSON object.  Times are in-process wall seconds with numba's cache warm (best
and median of N; the load average before and after is recorded, since other work on a
shared machine slows the build); `cpu_s_best` is the least CPU time of a build, all
threads together (the work itself, less sensitive to other load than wall time);
`cold_s` is the first build in a fresh process with an empty numba cache (compilation
included); `cli_s` is `viable kernel build` as a user runs it (interpreter start and
imports included, warm cache).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from kernels import KernelParams, build_kernel, load_kernel, save_kernel
from kernels.build import STAGES
from kernels.transitions import transition_table
from shared.track import load_track

MAPS = ("f1_aut", "f1_esp", "f1_gbr", "f1_mco")


def timed_build(yaml_path: Path, params: KernelParams, out: Path) -> dict:
    def mark(name):                                         # (stage, when it began: wall, CPU of all threads)
        marks.append((name, time.perf_counter(), time.process_time()))

    marks: list = []
    mark("load")
    track = load_track(yaml_path)
    kernel = build_kernel(track, params, on_stage=mark)
    mark("save")
    size = save_kernel(kernel, out)
    mark("end")
    stages = {name: round(marks[i + 1][1] - t, 4) for i, (name, t, _) in enumerate(marks[:-1])}
    stages_cpu = {name: round(marks[i + 1][2] - c, 4) for i, (name, _, c) in enumerate(marks[:-1])}
    return {"seconds": marks[-1][1] - marks[0][1], "cpu_s": round(marks[-1][2] - marks[0][2], 4),
            "stages": stages, "stages_cpu": stages_cpu, "states": kernel.n_states,
            "safe_states": kernel.safe_states, "k0_states": kernel.build["k0_states"],
            "sweeps": kernel.build["sweeps"], "file_bytes": size, "memory_bytes": kernel.memory_bytes}


def repeat(yaml_path: Path, params: KernelParams, out: Path, n: int) -> dict:
    timed_build(yaml_path, params, out)                      # warm the cache and the page cache
    runs = [timed_build(yaml_path, params, out) for _ in range(n)]
    best = min(runs, key=lambda r: r["seconds"])
    best = {k: v for k, v in best.items() if k not in ("seconds", "cpu_s")}
    track = load_track(yaml_path)
    loads = []
    for _ in range(max(3, n)):                               # the car's side: load and verify the file
        start = time.perf_counter()
        load_kernel(out, track=track)
        loads.append(time.perf_counter() - start)
    return {**best, "seconds_best": round(min(r["seconds"] for r in runs), 4),
            "seconds_median": round(statistics.median(r["seconds"] for r in runs), 4),
            "cpu_s_best": min(r["cpu_s"] for r in runs),
            "load_ms_best": round(1000 * min(loads), 1)}


def cold_build(yaml_path: Path) -> float:
    """First build in a fresh interpreter with an empty numba cache."""
    code = ("import time, sys; t = time.perf_counter(); "
            "from kernels import build_kernel, save_kernel; from shared.track import load_track; "
            "save_kernel(build_kernel(load_track(sys.argv[1])), sys.argv[2]); print(time.perf_counter() - t)")
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        run = subprocess.run([sys.executable, "-c", code, str(yaml_path), str(Path(out) / "k.kernel")],
                             capture_output=True, text=True, env=env, check=True)
    return float(run.stdout.strip().splitlines()[-1])


def cli_build(yaml_path: Path, n: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        best = float("inf")
        for _ in range(n):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "viable", "kernel", "build", "--map", str(yaml_path),
                            "-o", str(Path(out) / "k.kernel"), "--json"], capture_output=True, check=True)
            best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(Path(__file__).resolve().parents[2] / "shared" / "maps"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scaling-map", default="f1_aut")
    args = ap.parse_args()
    maps = {name: Path(args.maps) / name / f"{name}.yaml" for name in MAPS}
    maps = {name: p for name, p in maps.items() if p.is_file()}
    kinds = {"default": KernelParams(), "paper": KernelParams.paper()}
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "k.kernel"
        results = {kind: {name: repeat(p, params, out, args.repeats) for name, p in maps.items()}
                   for kind, params in kinds.items()}
        scaling = []
        base = maps.get(args.scaling_map)
        if base is not None:
            for cells, modes in ((20, 9), (40, 9), (80, 9), (40, 5), (40, 17)):
                params = KernelParams(cells_per_m=cells, modes=modes)
                r = repeat(base, params, out, max(1, args.repeats // 2))
                transitions = r["states"] * float(np.mean(transition_table(params).valid))
                scaling.append({"cells_per_m": cells, "modes": modes, "states": r["states"],
                                "state_modes": round(transitions * modes), "seconds_best": r["seconds_best"],
                                "fixed_point_s": r["stages"]["fixed point"],
                                "ns_per_state_mode": round(1e9 * r["seconds_best"] / (transitions * modes), 2)})
    first = next(iter(maps.values()))
    print(json.dumps({
        "benchmark": "kernel_build",
        "machine": platform.machine(), "cpus": os.cpu_count(), "numba_threads": numba.config.NUMBA_NUM_THREADS,
        "python": platform.python_version(), "numba": numba.__version__,
        "load_average": {"before": [round(v, 2) for v in load_before],
                         "after": [round(v, 2) for v in os.getloadavg()]},
        "params": {kind: p.to_dict() for kind, p in kinds.items()}, "repeats": args.repeats,
        "stages": ["load", *STAGES, "save"], "bar": {"seconds_max": 1.0},
        "maps": results,
        "max_seconds_best": {kind: max(r["seconds_best"] for r in rs.values()) for kind, rs in results.items()},
        "cold_s": {first.stem: round(cold_build(first), 3)},
        "cli_s": {first.stem: round(cli_build(first, 3), 3)},
        "scaling": {"map": args.scaling_map, "params": "default", "runs": scaling},
    }))


if __name__ == "__main__":
    main()
