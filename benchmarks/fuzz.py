"""Fuzz every decoder of outside input for a while (tests/fuzz_targets.py; the CI run is
tests/test_fuzz.py): random mutations of good inputs, and random bytes, round-robin over
the targets.  One JSON object: per target, inputs tried, decoded, refused (counted by
reason), crashes (any other exception, with the first few inputs kept) and hangs, and
the slowest input.

    python benchmarks/fuzz.py --minutes 5
    python benchmarks/fuzz.py --minutes 1 --targets map_png checkpoint_contents
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import random
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from tests.fuzz_targets import Hang, make_targets, mutate      # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=5.0, help="in total, shared by the targets")
    p.add_argument("--targets", nargs="+", help="only these (default: all)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as workdir:
        targets = make_targets(workdir)
        names = args.targets or list(targets)
        unknown = set(names) - set(targets)
        if unknown:
            p.error(f"unknown targets {sorted(unknown)}; known: {', '.join(targets)}")
        stats = {n: {"inputs": 0, "decoded": 0, "refused": collections.Counter(), "crashes": 0, "hangs": 0,
                     "crash_examples": [], "slowest_ms": 0.0, "seconds": 0.0} for n in names}
        end = time.monotonic() + args.minutes * 60
        next_note = time.monotonic() + 30
        while time.monotonic() < end:
            for name in names:
                _one(targets[name], stats[name], rng)
            if time.monotonic() >= next_note:
                next_note += 30
                print(f"fuzz: {sum(s['inputs'] for s in stats.values())} inputs, "
                      f"{sum(s['crashes'] + s['hangs'] for s in stats.values())} crashes/hangs",
                      file=sys.stderr, flush=True)
    for s in stats.values():
        s["refused_total"] = sum(s["refused"].values())
        s["refused"] = dict(s["refused"].most_common())
        s["reasons"] = len(s["refused"])
        s["slowest_ms"] = round(s["slowest_ms"], 2)
        s["seconds"] = round(s["seconds"], 1)
    print(json.dumps({"machine": f"{platform.machine()}, {os.cpu_count()} cores", "minutes": args.minutes,
                      "seed": args.seed, "inputs": sum(s["inputs"] for s in stats.values()),
                      "crashes": sum(s["crashes"] for s in stats.values()),
                      "hangs": sum(s["hangs"] for s in stats.values()), "targets": stats}, indent=1))


def _one(target, s: dict, rng: random.Random) -> None:
    if target.seeds_decode and rng.random() < 0.1:
        data = rng.randbytes(rng.randrange(512))
    else:
        data = mutate(rng.choice(target.seeds), rng, target.seeds)
    start = time.perf_counter()
    try:
        reason = target.check(data)
    except Hang:
        s["hangs"] += 1
        reason = "hang"
    except Exception as e:          # noqa: BLE001 -- a crash: what this benchmark counts
        s["crashes"] += 1
        if len(s["crash_examples"]) < 3:
            s["crash_examples"].append({"input_hex": data[:256].hex(), "length": len(data),
                                        "error": "".join(traceback.format_exception_only(e)).strip()[:300]})
        reason = "crash"
    took = time.perf_counter() - start
    s["inputs"] += 1
    s["seconds"] += took
    s["slowest_ms"] = max(s["slowest_ms"], took * 1000)
    if reason is None:
        s["decoded"] += 1
    elif reason not in ("hang", "crash"):
        s["refused"][reason] += 1


if __name__ == "__main__":
    main()
