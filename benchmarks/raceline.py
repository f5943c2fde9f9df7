"""The racing reference: pure pursuit on each map's raceline at its speed profile, no
supervisor, on the nominal car.  What a conventional racing stack laps in this
simulator, and the lap a supervisor at racing speed must not slow.

    python benchmarks/raceline.py [--maps DIR] [--laps N]
    python benchmarks/raceline.py --faster 1.1,1.2,1.4 [--supervisor]

Prints one JSON object: per map the profile's own lap time (its distance over its
speeds), the driven laps after the first (which starts from the centerline), their
ratio to the profile, the mean speed and the collisions.  `--faster` drives the
profile times each factor as well (at most the profile's top speed), `--supervisor`
under the map's racing kernel (then with its interventions): how much faster than the
profile the car can go alone, and how much faster the supervisor lets it go.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics

import numpy as np

from shared.track import load_track
from tracks import MAPS_DIR, PAPER_MAPS
from vehicle.drivers import RacelineDriver
from vehicle.sim import SimCar
from vehicle.sim.drive import drive
from vehicle.supervisor import supervisor_for

TRACKS = {**{m: f"{m}/{m}.yaml" for m in PAPER_MAPS}, "BrandsHatch": "BrandsHatch/BrandsHatch_map.yaml"}


def bench(track, laps: int, faster: float = 1.0, supervisor=None) -> dict:
    driver = RacelineDriver(track, faster=faster)
    profile = float(np.sum(np.diff(driver.pp.arc) / driver.profile))
    result = drive(SimCar(track), driver, int((laps + 1.5) * profile / 0.1), seed=0, supervisor=supervisor)
    driven = result["lap_times_s"][1:laps + 1]
    mean = statistics.fmean(driven) if driven else None
    out = {"profile_lap_s": round(profile, 2), "laps": len(driven), "lap_times_s": driven,
           "mean_lap_s": round(mean, 2) if mean else None,
           "vs_profile": round(mean / profile, 4) if mean else None,
           "mean_speed_mps": result["mean_speed_mps"], "collisions": result["collisions"]}
    if supervisor is not None:
        out["interventions"] = result["interventions"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(MAPS_DIR))
    ap.add_argument("--laps", type=int, default=5)
    ap.add_argument("--faster", default="", help="comma-separated factors on the profile's speed, beside 1")
    ap.add_argument("--supervisor", action="store_true", help="under the map's racing kernel (built and cached)")
    args = ap.parse_args()
    factors = [1.0] + [float(f) for f in args.faster.split(",") if f]
    out = {"machine": f"{platform.machine()}, {platform.python_version()}", "driver": "raceline", "maps": {}}
    for name, rel in TRACKS.items():
        path = f"{args.maps}/{rel}"
        try:
            track = load_track(path)
        except Exception as e:                      # a map not there: say so, go on
            out["maps"][name] = {"error": str(e)}
            continue
        supervisor = supervisor_for(track, race=True) if args.supervisor else None
        runs = {f: bench(track, args.laps, f, supervisor) for f in factors}
        out["maps"][name] = runs[1.0] if len(runs) == 1 else {f"x{f:g}": r for f, r in runs.items()}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
