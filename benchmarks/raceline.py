"""The racing reference: pure pursuit on each map's raceline at its speed profile, no
supervisor, on the nominal car.  What a conventional racing stack laps in this
simulator, and the lap a supervisor at racing speed must not slow.

    python benchmarks/raceline.py [--maps DIR] [--laps N]

Prints one JSON object: per map the profile's own lap time (its distance over its
speeds), the driven laps after the first (which starts from the centerline), their
ratio to the profile, the mean speed and the collisions.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics

import numpy as np

from shared.track import load_track
from tracks import MAPS_DIR, PAPER_MAPS
from vehicle.drivers import make_driver
from vehicle.sim import SimCar
from vehicle.sim.drive import drive

TRACKS = {**{m: f"{m}/{m}.yaml" for m in PAPER_MAPS}, "BrandsHatch": "BrandsHatch/BrandsHatch_map.yaml"}


def profile_lap(track) -> float:
    """The raceline's distance over its speed profile, s."""
    _, arc, speed = track.raceline_path
    return float(np.sum(np.diff(arc) / speed))


def bench(track, laps: int) -> dict:
    profile = profile_lap(track)
    result = drive(SimCar(track), make_driver("raceline", track), int((laps + 1.5) * profile / 0.1), seed=0)
    driven = result["lap_times_s"][1:laps + 1]
    mean = statistics.fmean(driven) if driven else None
    return {"profile_lap_s": round(profile, 2), "laps": len(driven), "lap_times_s": driven,
            "mean_lap_s": round(mean, 2) if mean else None,
            "vs_profile": round(mean / profile, 4) if mean else None,
            "mean_speed_mps": result["mean_speed_mps"], "collisions": result["collisions"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(MAPS_DIR))
    ap.add_argument("--laps", type=int, default=5)
    args = ap.parse_args()
    out = {"machine": f"{platform.machine()}, {platform.python_version()}", "driver": "raceline", "maps": {}}
    for name, rel in TRACKS.items():
        path = f"{args.maps}/{rel}"
        try:
            track = load_track(path)
        except Exception as e:                      # a map not there: say so, go on
            out["maps"][name] = {"error": str(e)}
            continue
        out["maps"][name] = bench(track, args.laps)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
