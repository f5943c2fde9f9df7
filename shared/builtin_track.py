"""The project's own track, generated here so that nothing third-party ships with it.

A closed loop 1.8 m wide and 70 m long: a main straight, a hairpin, a chicane
and a few medium corners, like the F1Tenth maps the paper used.  The centerline is a
periodic cubic spline through hand-placed control points; the occupancy grid marks
every cell within half the width of it as free.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import distance_transform_edt

from shared.track import MapFiles, Track

NAME = "builtin"
WIDTH = 1.8          # wall to wall (m)
RESOLUTION = 0.05    # m per cell, as the F1Tenth maps
SPACING = 0.2        # centerline point spacing (m)
BORDER = 1.0         # wall margin around the loop (m)

# Counter-clockwise control points (m), starting on the main straight heading +x.
# Smallest centerline radius ~1.4 m (the left-hander at the back), the hairpin ~2 m,
# the chicane ~1.9 m.
_CONTROL = np.array([
    (0.0, 0.0), (6.0, 0.0), (12.0, 0.0), (17.0, 0.2),            # main straight
    (19.3, 1.6), (19.6, 3.6), (18.0, 5.2), (15.5, 5.4),          # hairpin
    (12.0, 4.4), (8.5, 6.0), (5.5, 5.4),                         # chicane
    (3.8, 6.6), (3.8, 9.5), (2.8, 12.0),                         # climb
    (0.0, 13.2), (-2.8, 12.4), (-3.9, 9.8), (-2.8, 7.2),         # top loop
    (-3.6, 4.6), (-5.6, 2.4), (-4.8, 0.3), (-2.5, -0.2),         # back corners
])


def _centerline() -> np.ndarray:
    """Points every ~SPACING m along the periodic spline through the control points."""
    pts = np.vstack([_CONTROL, _CONTROL[:1]])
    chord = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    spline = CubicSpline(chord, pts, bc_type="periodic")
    dense_t = np.linspace(0.0, chord[-1], 20000, endpoint=False)
    dense = spline(dense_t)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    length = arc[-1] + np.hypot(*(dense[0] - dense[-1]))
    n = int(round(length / SPACING))
    return spline(np.interp(np.arange(n) * length / n, arc, dense_t))


def _occupancy(center: np.ndarray) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Free cells within WIDTH/2 of the (densely resampled) centerline."""
    lo = center.min(axis=0) - WIDTH / 2 - BORDER
    hi = center.max(axis=0) + WIDTH / 2 + BORDER
    cols, rows = np.ceil((hi - lo) / RESOLUTION).astype(int)
    loop = np.vstack([center, center[:1]])
    dense = np.concatenate([np.linspace(a, b, 40, endpoint=False) for a, b in zip(loop[:-1], loop[1:])])
    marks = np.ones((rows, cols), dtype=bool)
    c = np.floor((dense - lo) / RESOLUTION).astype(int)
    marks[c[:, 1], c[:, 0]] = False
    dist = distance_transform_edt(marks) * RESOLUTION
    return dist <= WIDTH / 2 - RESOLUTION / 2, (float(lo[0]), float(lo[1]), 0.0)


@lru_cache(maxsize=1)
def _build() -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    center = _centerline()
    free, origin = _occupancy(center)
    return center, free, origin


def builtin_track() -> Track:
    """A fresh `Track` for the built-in loop (the default wherever no map is given)."""
    center, free, origin = _build()
    digest = hashlib.sha256(np.packbits(free).tobytes() + repr(free.shape).encode()).hexdigest()
    meta = hashlib.sha256(repr((RESOLUTION, origin, WIDTH)).encode()).hexdigest()
    track = Track(name=NAME, free=free.copy(), resolution=RESOLUTION, origin=origin,
                  centerline=center.copy(), widths=np.full((len(center), 2), WIDTH / 2),
                  files=MapFiles(None, None, None, yaml_sha256=meta, image_sha256=digest))
    return track


def export_builtin(directory: str | Path) -> Path:
    """Write the built-in track as map_server files (YAML, PNG, centerline CSV); returns the YAML.

    Every number is written exactly (origin and centerline as round-tripping decimals), so
    the files load as the same track: a kernel built for one is accepted for the other."""
    from PIL import Image

    from shared.atomic import write_atomic

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    center, free, origin = _build()
    image = Image.fromarray(np.flipud(np.where(free, 255, 0).astype(np.uint8)))
    write_atomic(directory / f"{NAME}.png", lambda f: image.save(f, format="PNG"))
    yaml_path = directory / f"{NAME}.yaml"
    write_atomic(yaml_path, (
        f"image: {NAME}.png\nresolution: {RESOLUTION}\norigin: [{origin[0]!r}, {origin[1]!r}, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n").encode())
    write_atomic(directory / f"{NAME}_centerline.csv", lambda f: np.savetxt(
        f, np.column_stack([center, np.full((len(center), 2), WIDTH / 2)]),
        delimiter=",", fmt="%.17g", header="x_m, y_m, w_tr_right_m, w_tr_left_m"))
    return yaml_path
