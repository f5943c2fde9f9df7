"""The default racing kernel's speed envelope against each map's raceline profile.

    python benchmarks/speed_envelope.py [--maps DIR] [--figures DIR]

For each paper map (and BrandsHatch) with a raceline: build `KernelParams.race()`, draw
`viable kernel show --png`'s envelope figure into DIR (default docs/figures, as
`kernel_race_envelope_<map>.png`), and report the share of the centerline where the
envelope - the highest level at which the car on the centerline, along it and steering
its curve, is a kernel state - is at or above the raceline's profile there, and the share
of the raceline's own (pose, steering, speed) points inside the kernel.  One JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from kernels import KernelParams, build_kernel
from kernels.show import envelope_png
from tracks import MAPS_DIR, PAPER_MAPS, benchmark_tracks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=str(MAPS_DIR))
    ap.add_argument("--figures", default=str(Path(__file__).resolve().parents[1] / "docs" / "figures"))
    args = ap.parse_args()
    out = {}
    for name, track in benchmark_tracks(args.maps, names=PAPER_MAPS + ("BrandsHatch",), builtin=False).items():
        if track.raceline is None:
            continue
        shown = envelope_png(build_kernel(track, KernelParams.race()),
                             str(Path(args.figures) / f"kernel_race_envelope_{name}.png"))
        out[name] = {k: shown[k] for k in ("envelope_reaches_profile", "raceline_inside", "envelope_mean_speed",
                                           "envelope_at_top_speed")}
    print(json.dumps({"benchmark": "speed_envelope", "python": platform.python_version(),
                      "machine": platform.machine(), "load": [round(v, 2) for v in os.getloadavg()],
                      "kernel": "KernelParams.race()", "maps": out}))


if __name__ == "__main__":
    main()
