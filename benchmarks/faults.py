"""Fault injection on the distributed actor-learner: one JSON object with, for each
fault, what the car did (collisions, control period), whether training resumed, and
every transition's fate (stored exactly once, or lost and counted at both ends).

    python benchmarks/faults.py                       # all six faults, 600 steps at 2x real time
                                                      # (each 4 s long; the learner's pause 15 s)
    python benchmarks/faults.py --faults link_cut --steps 600 --speedup 1 --down-s 10

The scenarios are tests/fault_scenarios.py's (tests/test_faults.py asserts them on short
runs); see there for what each fault does.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.fault_scenarios import FAULTS, FaultPlan, loss_counted, lossless, run_fault   # noqa: E402

SPOOL_FULL_BATCHES = 20         # a spool small enough that the outage overflows it
PAUSE_S = 15.0                  # the learner frozen (SIGSTOP) this long, like a laptop that stalls


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--faults", nargs="+", default=list(FAULTS), choices=FAULTS)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--speedup", type=float, default=2.0)
    p.add_argument("--at-step", type=int, default=80)
    p.add_argument("--down-s", type=float, default=4.0, help=f"how long a fault lasts (a pause: {PAUSE_S} s)")
    args = p.parse_args()
    results = {}
    for fault in args.faults:
        down_s = PAUSE_S if fault == "learner_paused" else args.down_s
        plan = FaultPlan(fault, steps=args.steps, speedup=args.speedup, at_step=args.at_step, down_s=down_s,
                         spool_batches=SPOOL_FULL_BATCHES if fault == "spool_full" else 10_000)
        print(f"fault {fault} ...", file=sys.stderr, flush=True)
        start = time.monotonic()
        with tempfile.TemporaryDirectory() as run_dir:
            f = run_fault(plan, run_dir)
        f["wall_s"] = round(time.monotonic() - start, 1)
        f["lossless"], f["loss_counted"] = lossless(f), loss_counted(f)
        results[fault] = f
    print(json.dumps({"machine": f"{platform.machine()}, {_cores()} cores", "faults": results}, indent=1))


def _cores() -> int:
    import os

    return os.cpu_count() or 0


if __name__ == "__main__":
    main()
