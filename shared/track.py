"""Race tracks: a ROS map_server occupancy grid plus a reference path (the centerline).

Conventions follow the F1Tenth gym so that scans match: the image is flipped top to
bottom (row 0 is the smallest y), a pixel is free when its value is > 128 (after
`negate`), and `origin` is the world pose of the bottom-left pixel.  Progress is the
arc length of the nearest point on the closed centerline; laps are counted on the
unwrapped progress, so reversing across the line cannot fake a lap.
"""

from __future__ import annotations

import hashlib
import math
import os
import struct
import zlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError
from scipy.ndimage import distance_transform_edt

from shared.errors import InputError
from shared.jit import jit

FREE_ABOVE = 128  # the F1Tenth gym's rule: pixel > 128 is free


@dataclass(frozen=True)
class MapFiles:
    """Where a track came from (paths as given, symlinks kept), and the file digests that
    older kernel files pin it to."""

    yaml_path: Path | None
    image_path: Path | None
    path_csv: Path | None           # the reference path: the centerline, or the raceline standing in
    yaml_sha256: str
    image_sha256: str
    raceline_csv: Path | None = None


@dataclass
class Track:
    """An occupancy grid with a closed reference path.

    `free[row, col]` has row 0 at the bottom (smallest y).  `centerline` is (N, 2) in
    metres, the loop closed implicitly; `widths` is (N, 2): distance to the right and
    left edge.  `raceline` (M, 2) and its speed profile `raceline_speed` (M,) in m/s are
    there when the map has a raceline file.
    """

    name: str
    free: np.ndarray
    resolution: float
    origin: tuple[float, float, float]
    centerline: np.ndarray
    widths: np.ndarray
    raceline: np.ndarray | None = None
    files: MapFiles | None = None
    raceline_speed: np.ndarray | None = None

    def __post_init__(self):
        self.free = np.ascontiguousarray(self.free, dtype=bool)
        self.centerline = np.ascontiguousarray(self.centerline, dtype=np.float64)
        self.widths = np.ascontiguousarray(self.widths, dtype=np.float64)
        if self.centerline.ndim != 2 or self.centerline.shape[0] < 3 or self.centerline.shape[1] != 2:
            raise InputError(self.name, "the reference path needs at least 3 (x, y) points")
        keep, self.arc = closed_polyline(self.centerline)
        self.centerline = np.ascontiguousarray(self.centerline[keep])
        self.widths = np.ascontiguousarray(self.widths[keep])
        self.length = float(self.arc[-1])
        if not math.isfinite(self.length):
            raise InputError(self.name, "the reference path's length is not finite")
        yaw = self.origin[2]
        self._cos, self._sin = math.cos(yaw), math.sin(yaw)

    @cached_property
    def raceline_path(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The raceline as a closed path: (points (M, 2), arc lengths (M + 1,), speed
        profile (M,) m/s), repeated points dropped; None without a raceline."""
        if self.raceline is None or self.raceline_speed is None:
            return None
        keep, arc = closed_polyline(self.raceline)
        return (np.ascontiguousarray(self.raceline[keep], dtype=np.float64), arc,
                np.ascontiguousarray(self.raceline_speed[keep], dtype=np.float64))

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    @cached_property
    def distance(self) -> np.ndarray:
        """Euclidean distance (m) from each cell centre to the nearest occupied cell centre
        (off the map counts as occupied); 0 on occupied cells."""
        d = distance_transform_edt(np.pad(self.free, 1))[1:-1, 1:-1]
        return (d * self.resolution).astype(np.float32)

    def world_to_map(self, x, y):
        """World metres to the map frame (origin at the bottom-left corner, axes along the grid)."""
        dx, dy = np.asarray(x) - self.origin[0], np.asarray(y) - self.origin[1]
        return self._cos * dx + self._sin * dy, -self._sin * dx + self._cos * dy

    def map_to_world(self, mx, my):
        mx, my = np.asarray(mx), np.asarray(my)
        return (self.origin[0] + self._cos * mx - self._sin * my,
                self.origin[1] + self._sin * mx + self._cos * my)

    def world_to_cell(self, x, y):
        """(row, col) integer cells; may lie outside the grid (check with `in_grid`)."""
        mx, my = self.world_to_map(x, y)
        return (np.floor(my / self.resolution).astype(np.int64),
                np.floor(mx / self.resolution).astype(np.int64))

    def cell_to_world(self, row, col):
        """The world position of a cell's centre."""
        return self.map_to_world((np.asarray(col) + 0.5) * self.resolution,
                                 (np.asarray(row) + 0.5) * self.resolution)

    def in_grid(self, row, col):
        row, col = np.asarray(row), np.asarray(col)
        return (row >= 0) & (row < self.free.shape[0]) & (col >= 0) & (col < self.free.shape[1])

    def is_free(self, x, y):
        """True where the point lies in a free cell; off the map is not free."""
        row, col = self.world_to_cell(x, y)
        inside = self.in_grid(row, col)
        out = inside & self.free[np.where(inside, row, 0), np.where(inside, col, 0)]
        return bool(out) if out.ndim == 0 else out

    def free_distance_at(self, points: np.ndarray) -> np.ndarray:
        """Distance to the nearest wall (m) at world points (N, 2); 0 off the map."""
        row, col = self.world_to_cell(points[:, 0], points[:, 1])
        inside = self.in_grid(row, col)
        return np.where(inside, self.distance[np.where(inside, row, 0), np.where(inside, col, 0)], 0.0)

    # ----------------------------------------------------------------- progress
    def progress(self, x: float, y: float, hint: int = -1) -> tuple[float, int]:
        """Arc length (m, in [0, length)) of the nearest centerline point, and its segment.

        With `hint` (the previous segment) only nearby segments are searched, which is
        what a car moving 0.2 m per step needs; -1 searches the whole loop.
        """
        s, i, _ = project(x, y, self.centerline, self.arc, hint, PROJECT_WINDOW)
        return s, i

    def start_pose(self) -> tuple[float, float, float]:
        """First centerline point, facing the second."""
        (x0, y0), (x1, y1) = self.centerline[0], self.centerline[1]
        return float(x0), float(y0), math.atan2(y1 - y0, x1 - x0)

    def heading_at(self, s: float) -> float:
        """Direction of travel of the centerline segment at arc length s."""
        i = int(np.searchsorted(self.arc, s % self.length, side="right") - 1) % len(self.centerline)
        a, b = self.centerline[i], self.centerline[(i + 1) % len(self.centerline)]
        return math.atan2(b[1] - a[1], b[0] - a[0])


def closed_polyline(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the points to keep, arc lengths) of a closed polyline: a
    point repeating the next one (e.g. a closing point equal to the first) carries no
    direction and is dropped; arc[i] is the length up to kept point i, arc[-1] the loop's."""
    with np.errstate(over="ignore", invalid="ignore"):     # absurd coordinates: a length the caller refuses
        seg = np.diff(np.vstack([points, points[:1]]), axis=0)
        keep = np.hypot(seg[:, 0], seg[:, 1]) > 1e-9
        kept = points[keep]
        seg = np.diff(np.vstack([kept, kept[:1]]), axis=0)
        return keep, np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])


PROJECT_WINDOW = 25  # segments either side of the hint (5 m at 0.2 m spacing)


@jit
def project(x, y, path, arc, hint, window):
    """Nearest point of the closed polyline `path` to (x, y).

    Returns (arc length, segment index, squared distance).  Searches `window` segments
    either side of `hint`, or all of them when hint < 0.
    """
    n = path.shape[0]
    if hint < 0 or 2 * window + 1 >= n:
        lo, count = 0, n
    else:
        lo, count = (hint - window) % n, 2 * window + 1
    best_d2, best_i, best_t = 1e300, 0, 0.0
    i = lo
    ax, ay = path[i, 0], path[i, 1]
    for _ in range(count):          # (segment i runs from point i to j, wrapping at the end)
        j = i + 1 if i + 1 < n else 0
        bx, by = path[j, 0], path[j, 1]
        dx, dy = bx - ax, by - ay
        seg2 = dx * dx + dy * dy
        t = ((x - ax) * dx + (y - ay) * dy) / seg2
        t = min(1.0, max(0.0, t))
        px, py = ax + t * dx - x, ay + t * dy - y
        d2 = px * px + py * py
        if d2 < best_d2:
            best_d2, best_i, best_t = d2, i, t
        i, ax, ay = j, bx, by
    s = arc[best_i] + best_t * (arc[best_i + 1] - arc[best_i])
    if s >= arc[n]:
        s -= arc[n]
    return s, best_i, best_d2


class LapCounter:
    """Counts laps on the unwrapped progress along the loop.

    Each update adds the wrapped change in arc length, so driving backwards over the
    start line subtracts progress and a lap needs a full forward loop past the best so far.
    """

    def __init__(self, length: float, s0: float = 0.0):
        self.length = length
        self.reset(s0)

    def reset(self, s0: float = 0.0) -> None:
        self.s = s0
        self.total = 0.0   # unwrapped progress since reset (m)
        self.laps = 0

    def update(self, s: float) -> bool:
        """Feed the new arc length; returns True when this update completes a lap."""
        ds = (s - self.s + 0.5 * self.length) % self.length - 0.5 * self.length
        self.s = s
        self.total += ds
        if self.total >= (self.laps + 1) * self.length:
            self.laps += 1
            return True
        return False


# ---------------------------------------------------------------------- loading
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


MAP_KEYS = ("image", "resolution", "origin")      # what makes a YAML a map_server map


def read_map_yaml(path: Path) -> dict:
    """The map_server YAML fields we use, validated."""
    if not path.is_file():
        raise InputError(path, "map file not found")
    try:
        meta = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(meta, dict):
        raise InputError(path, "not a map_server YAML mapping")
    for key in MAP_KEYS:
        if key not in meta:
            raise InputError(path, f"missing '{key}'")
    try:
        res = float(meta["resolution"])
    except (TypeError, ValueError):
        raise InputError(path, f"'resolution' is not a number: {meta['resolution']!r}") from None
    if not (res > 0 and math.isfinite(res)):
        raise InputError(path, f"'resolution' must be positive, got {res}")
    origin = meta["origin"]
    try:
        origin = tuple(float(v) for v in origin)
    except (TypeError, ValueError):
        origin = ()
    if len(origin) != 3 or not all(map(math.isfinite, origin)):
        raise InputError(path, f"'origin' must be [x, y, yaw], got {meta['origin']!r}")
    negate = meta.get("negate", 0) or 0
    if type(negate) is not int and not (isinstance(negate, float) and negate in (0.0, 1.0)):
        raise InputError(path, f"'negate' must be 0 or 1, got {meta['negate']!r}")
    return {"image": str(meta["image"]), "resolution": res, "origin": origin, "negate": int(negate)}


def read_occupancy(image_path: Path, negate: int) -> np.ndarray:
    """Free cells (bool, row 0 at the bottom) from a PNG/PGM, by the gym's > 128 rule."""
    if not image_path.is_file():
        raise InputError(image_path, "map image not found")
    kind = image_path.suffix[1:].upper() or "image"
    try:
        with Image.open(image_path) as im:
            pixels = np.asarray(im.convert("L"), dtype=np.uint8)
    except UnidentifiedImageError:
        raise InputError(image_path, f"not a {kind} file (or any image format Pillow reads)") from None
    except (OSError, ValueError, SyntaxError, EOFError, struct.error, zlib.error,
            Image.DecompressionBombError, MemoryError) as e:       # what Pillow raises on a damaged file
        why = (str(e).splitlines() or [""])[0] or e.__class__.__name__
        raise InputError(image_path, f"truncated or corrupt {kind}: {why}") from None
    if negate:
        pixels = 255 - pixels
    return np.flipud(pixels > FREE_ABOVE).copy()


def read_csv(path: Path, columns: tuple[int, ...], layout: str = "") -> np.ndarray:
    """Numeric CSV with ',' or ';' separators; '#' lines and a text header are skipped.

    Every row must have one of the allowed column counts (`layout` names them in the error).
    """
    if not path.is_file():
        raise InputError(path, "CSV file not found")
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as e:
        raise InputError(path, f"not a text CSV file (byte {e.start} is not UTF-8)") from None
    except OSError as e:
        raise InputError(path, f"unreadable CSV ({e.strerror or e.__class__.__name__})") from None
    want = " or ".join(map(str, columns)) + (f" ({layout})" if layout else "")
    rows = []
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.replace(";", ",").split(",")]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            if not rows:      # a header line without '#'
                continue
            raise InputError(path, f"line {lineno}: not numeric") from None
        if len(values) not in columns:
            raise InputError(path, f"line {lineno}: {len(values)} columns, expected {want}")
        if not all(map(math.isfinite, values)):
            raise InputError(path, f"line {lineno}: non-finite value")
        rows.append(values)
    if len(rows) < 3:
        raise InputError(path, f"fewer than 3 data rows of {want} numbers")
    if len({len(r) for r in rows}) != 1:
        raise InputError(path, "rows have different column counts")
    return np.array(rows, dtype=np.float64)


def read_centerline(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """`x, y, w_right, w_left` (4 columns), or the 6-column `x, y, nx, ny, w_right, w_left`."""
    data = read_csv(path, (4, 6), "x, y, w_right, w_left")
    if data.shape[1] == 6:
        return data[:, :2], data[:, 4:6]
    return data[:, :2], data[:, 2:4]


def read_raceline(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUMFTM raceline `s, x, y, psi, kappa, vx[, ax]` -> (M, 2) points and (M,) speeds.

    Both dialects in use parse: comma-separated without a header, and ';'-separated
    under '#' header lines.
    """
    data = read_csv(path, (6, 7), "s, x, y, psi, kappa, vx[, ax]")
    return data[:, 1:3], data[:, 5]


def _beside(yaml_path: Path) -> list[tuple[Path, str]]:
    """(folder, stem) pairs a map's files are named by: the YAML as given, `<T>` for a
    `<T>_map.yaml` (the F1Tenth racetracks layout), and the same for a symlink's target."""
    pairs: list[tuple[Path, str]] = []
    for p in (yaml_path, yaml_path.resolve()):
        for stem in (p.stem, p.stem[:-4] if p.stem.endswith("_map") and len(p.stem) > 4 else None):
            if stem and (p.parent, stem) not in pairs:
                pairs.append((p.parent, stem))
    return pairs


def _find_path_files(yaml_path: Path) -> tuple[list[Path], list[Path]]:
    """Where the centerline and the raceline may be, in order, by the names public F1Tenth
    maps use (`<stem>_std.csv` and `<stem>_opti.csv` are the centerline and raceline of
    some older maps, `*_waypoints.csv` the gym's raceline)."""
    pairs = _beside(yaml_path)
    centerline = [d / f"{s}_centerline.csv" for d, s in pairs] + [d / f"{s}_std.csv" for d, s in pairs]
    raceline = [d / f"{s}_raceline.csv" for d, s in pairs] + [d / f"{s}_opti.csv" for d, s in pairs]
    raceline += sorted({p for d, _ in pairs for p in d.glob("*_waypoints.csv")})
    return centerline, raceline


def _first_file(paths: list[Path]) -> Path | None:
    return next((p for p in paths if p.is_file()), None)


def map_yaml(path: str | Path) -> Path:
    """The map YAML a user named: the file itself, or, for a folder (a track of the
    f1tenth_racetracks layout: T/T_map.yaml beside its image and CSVs), the one map_server
    YAML in it."""
    path = Path(path)
    if not path.is_dir():
        return path
    maps = sorted(f for f in (*path.glob("*.yaml"), *path.glob("*.yml")) if f.is_file() and _is_map_yaml(f))
    if len(maps) == 1:
        return maps[0]
    if not maps:
        raise InputError(path, f"a folder with no map YAML in it (a map_server YAML with {', '.join(MAP_KEYS)})")
    raise InputError(path, f"a folder with {len(maps)} map YAMLs ({', '.join(f.name for f in maps)}); name one")


def _is_map_yaml(path: Path) -> bool:
    try:
        meta = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return False
    return isinstance(meta, dict) and all(key in meta for key in MAP_KEYS)


def load_track(yaml_path: str | Path, centerline: str | Path | None = None,
               raceline: str | Path | None = None) -> Track:
    """Load a map_server YAML (or the one in a folder, `map_yaml`) and its reference path.

    The centerline and raceline are the files beside the YAML (see `_find_path_files`)
    unless given.  A map with only a raceline uses it as its reference path, with widths
    from the distance transform.
    """
    yaml_path = map_yaml(yaml_path)
    meta = read_map_yaml(yaml_path)
    folders = dict.fromkeys(d for d, _ in _beside(yaml_path))     # the YAML's, then a symlink target's
    image_path = _first_file([d / meta["image"] for d in folders]) or yaml_path.parent / meta["image"]
    free = read_occupancy(image_path, meta["negate"])

    center_candidates, race_candidates = _find_path_files(yaml_path)
    center_path = Path(centerline) if centerline is not None else _first_file(center_candidates)
    race_path = Path(raceline) if raceline is not None else _first_file(race_candidates)
    for path, what in ((center_path, "centerline"), (race_path, "raceline")):
        if path is not None and not path.is_file():
            raise InputError(path, f"{what} file not found")
    race_points, race_speed = read_raceline(race_path) if race_path is not None else (None, None)
    if center_path is not None:
        points, widths = read_centerline(center_path)
        path_csv = center_path
    elif race_points is not None:
        points, widths, path_csv = race_points, None, race_path
    else:
        names = dict.fromkeys(f"{stem}_{kind}.csv" for kind in ("centerline", "raceline")
                              for _, stem in _beside(yaml_path))
        raise InputError(yaml_path, f"no centerline beside it (looked for {', '.join(names)}); "
                                    "give one with --centerline FILE")

    track = Track(name=yaml_path.stem, free=free, resolution=meta["resolution"],
                  origin=meta["origin"], centerline=points,
                  widths=widths if widths is not None else np.zeros_like(points),
                  raceline=race_points, raceline_speed=race_speed,
                  files=MapFiles(yaml_path, image_path, path_csv, _sha256(yaml_path), _sha256(image_path),
                                 raceline_csv=race_path))
    if widths is None:
        track.widths = np.repeat(track.free_distance_at(track.centerline)[:, None], 2, axis=1)
    return track


@dataclass(frozen=True)
class TrackSource:
    """Which track to load, as the user named it: a map YAML (None: the built-in track),
    and a centerline / raceline file in place of the ones beside it.  Small, frozen and
    picklable, so a run hands it to its other processes and each loads the same track."""

    map: str | None = None
    centerline: str | None = None
    raceline: str | None = None

    def __post_init__(self):
        for name in ("map", "centerline", "raceline"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, os.fspath(value))
        if self.map is not None:                # a track's folder names its map YAML
            object.__setattr__(self, "map", os.fspath(map_yaml(self.map)))
        else:
            for name in ("centerline", "raceline"):
                if getattr(self, name) is not None:
                    raise InputError(f"--{name}", "needs --map: it replaces the file beside a map, and the "
                                                  "built-in track has its own")

    def load(self) -> Track:
        if self.map is None:
            from shared.builtin_track import builtin_track    # it imports this module

            return builtin_track()
        return load_track(self.map, centerline=self.centerline, raceline=self.raceline)

    def __str__(self) -> str:
        """The map's path (or 'builtin'), and any file given in place of one beside it."""
        if self.map is None:
            return "builtin"
        given = [f"{name} {getattr(self, name)}" for name in ("centerline", "raceline") if getattr(self, name)]
        return self.map + (f" ({', '.join(given)})" if given else "")
