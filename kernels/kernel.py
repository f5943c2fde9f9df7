"""A viability kernel in memory, and the lookups the car makes (numpy and numba only).

`Kernel.contains(x, y, yaw, steering[, speed])` answers in world coordinates; compiled code
calls `contains(kernel.lut, x, y, yaw, steering[, speed])` with the arrays in `kernel.lut`.
A fixed-speed kernel ignores the speed; a racing kernel looks a speed up at the lowest
level at or above it (a car between two levels counts as the faster), and a speed above
its top level, or a steering angle the tyres cannot hold at that level, is not safe.
"""

from __future__ import annotations

import hashlib
import math
import os
import struct
from dataclasses import dataclass, field

import numpy as np

from kernels.grid import count_bits, packed_index
from kernels.params import KernelParams, heading_index, speed_level_index, steering_state_index
from kernels.transitions import Transitions, substate_map
from shared.jit import jit
from shared.track import MapFiles, Track
from shared.vehicle_model import VehicleParams


def grid_sha256(track) -> str:
    """The digest of what a kernel depends on in a map: the free cells, the resolution and
    the origin.  By content, not file bytes, so the same grid from other files (a
    re-encoded PNG, the built-in track's export) is the same map."""
    h = hashlib.sha256(b"viable grid 1\0")
    h.update(struct.pack("<2q4d", *track.free.shape, float(track.resolution), *map(float, track.origin)))
    h.update(np.packbits(track.free).tobytes())
    return h.hexdigest()


def _given(path) -> str | None:
    """A path as the user gave it, made absolute (symlinks kept, so a link's name survives)."""
    return None if path is None else os.path.abspath(path)


@dataclass(frozen=True)
class MapInfo:
    """The map a kernel was built for: the grid digest pins it (the file digests pin it
    for kernel files from before there was one); the paths say where it was loaded from."""

    name: str
    path: str | None
    yaml_sha256: str
    image_sha256: str
    resolution: float
    origin: tuple[float, float, float]
    shape: tuple[int, int]          # pixels (rows, cols)
    grid_sha256: str | None = None
    centerline: str | None = None
    raceline: str | None = None

    @classmethod
    def of(cls, track) -> "MapInfo":
        files = track.files
        if files is not None:
            yaml_sha, image_sha = files.yaml_sha256, files.image_sha256
        else:                       # a track made in code: digest what it is made of
            image_sha = hashlib.sha256(np.packbits(track.free).tobytes() + repr(track.free.shape).encode()).hexdigest()
            yaml_sha = hashlib.sha256(repr((float(track.resolution), tuple(track.origin))).encode()).hexdigest()
        return cls(name=track.name, path=_given(files.yaml_path) if files is not None else None,
                   yaml_sha256=yaml_sha, image_sha256=image_sha,
                   resolution=float(track.resolution), origin=tuple(float(v) for v in track.origin),
                   shape=tuple(int(v) for v in track.free.shape), grid_sha256=grid_sha256(track),
                   centerline=_given(files.path_csv) if files is not None else None,
                   raceline=_given(files.raceline_csv) if files is not None else None)

    def same_map(self, other: "MapInfo") -> bool:
        if self.grid_sha256 and other.grid_sha256:
            return self.grid_sha256 == other.grid_sha256
        return (self.yaml_sha256, self.image_sha256) == (other.yaml_sha256, other.image_sha256)

    def difference(self, other: "MapInfo") -> str:
        """What differs between this map and `other`, in words."""
        if self.shape != other.shape:
            return f"its grid is {self.shape[0]}x{self.shape[1]} px, this one's {other.shape[0]}x{other.shape[1]}"
        if self.resolution != other.resolution:
            return f"its resolution is {self.resolution!r} m, this one's {other.resolution!r}"
        if self.origin != other.origin:
            return f"its origin is {list(self.origin)}, this one's {list(other.origin)}"
        if self.grid_sha256 and other.grid_sha256:
            return f"the free cells differ (grid sha256 {self.grid_sha256[:12]}, not {other.grid_sha256[:12]})"
        return (f"the map files differ (an older kernel file: yaml/image sha256 {self.yaml_sha256[:8]}/"
                f"{self.image_sha256[:8]}, not {other.yaml_sha256[:8]}/{other.image_sha256[:8]}; rebuild it)")


def track_sections(track) -> dict[str, np.ndarray]:
    """The track a kernel is built on, as its file stores it (the packed free cells, the
    reference path and the raceline: what `kernel check` rebuilds the cells from; and the
    raceline's speed profile, which a racing kernel's file keeps for `kernel show`)."""
    race = track.raceline if track.raceline is not None else np.zeros((0, 2))
    speed = track.raceline_speed if track.raceline is not None and track.raceline_speed is not None \
        else np.zeros(len(race))
    return {"track_free": np.packbits(track.free, axis=None), "track_centerline": track.centerline,
            "track_widths": track.widths, "track_raceline": np.asarray(race, dtype=np.float64),
            "track_raceline_speed": np.asarray(speed, dtype=np.float64)}


# geometry vector layout for the compiled lookup
_OX, _OY, _COS, _SIN, _YAW0, _CELL, _COLS, _H, _S, _MAXSTEER, _SPACING, _NCELLS, _Q = range(13)


@dataclass
class Kernel:
    params: KernelParams
    vehicle: VehicleParams
    map: MapInfo
    rows: int                       # cell grid
    cols: int
    n_cells: int                    # track cells
    mask_words: np.ndarray          # uint64: packed track-cell mask over rows x cols
    rank: np.ndarray                # int64: set bits before each word
    safe: np.ndarray                # uint8: packed (little-endian) safe bit per state
    table: Transitions
    build: dict                     # how it was built (seconds, sweeps, ...)
    track_data: dict[str, np.ndarray] | None = field(default=None, repr=False)   # track_sections(), or None
    substates: np.ndarray | None = None   # int64 [speed level, steering]: index within a heading (racing), or None

    def built_track(self):
        """The track the kernel was built on, from its own record (None for older files)."""
        if self.track_data is None:
            return None
        rows, cols = self.map.shape
        d = self.track_data
        free = np.unpackbits(d["track_free"], count=rows * cols).reshape(rows, cols).astype(bool)
        race = d["track_raceline"] if len(d["track_raceline"]) else None
        speed = d.get("track_raceline_speed")
        speed = speed if race is not None and speed is not None and len(speed) == len(race) and speed.any() else None
        return Track(name=self.map.name, free=free, resolution=self.map.resolution, origin=self.map.origin,
                     centerline=d["track_centerline"], widths=d["track_widths"], raceline=race,
                     raceline_speed=speed,
                     files=MapFiles(None, None, None, self.map.yaml_sha256, self.map.image_sha256))

    def __post_init__(self):
        p = self.params
        spacing = 2 * p.max_steer / (p.modes - 1) if p.modes > 1 else 1.0
        ox, oy, yaw0 = self.map.origin
        if self.substates is None:
            self.substates = substate_map(p)            # a fixed-speed kernel: every steering state
        self.substates = np.ascontiguousarray(self.substates, dtype=np.int64)
        self.geom = np.array([ox, oy, math.cos(yaw0), math.sin(yaw0), yaw0, p.cell, self.cols,
                              p.headings, p.steering_states, p.max_steer, spacing, self.n_cells,
                              self.table.shape[1]])
        self.lut = (self.mask_words, self.rank, self.safe, self.geom, self.substates, p.speed_levels())
        self._cells = None

    # ------------------------------------------------------------- sizes
    @property
    def per_heading(self) -> int:
        """States per (cell, heading): steering states, or a racing kernel's (speed, steering) pairs."""
        return int(self.table.shape[1])

    @property
    def planes(self) -> int:
        """(heading, steering[, speed]) states per cell."""
        return self.params.headings * self.per_heading

    def substate(self, speed_level: int, steering_state: int) -> int:
        """Index within a heading of a (speed level, steering state) pair, or -1 (not a state)."""
        return int(self.substates[speed_level, steering_state])

    def plane(self, heading_bin: int, speed_level: int, steering_state: int) -> int:
        """The plane (index of a (heading, state) slice of cells) of a heading bin, speed
        level and steering state, or -1 when the pair is not a state."""
        q = self.substate(speed_level, steering_state)
        return heading_bin * self.per_heading + q if q >= 0 else -1

    @property
    def n_states(self) -> int:
        return self.n_cells * self.planes

    @property
    def safe_states(self) -> int:
        padded = np.zeros(-(-self.safe.size // 8) * 8, dtype=np.uint8)
        padded[:self.safe.size] = self.safe
        return count_bits(padded.view(np.uint64))

    @property
    def memory_bytes(self) -> int:
        arrays = [self.mask_words, self.rank, self.safe, self.substates] + [getattr(self.table, n)
                                                                             for n in Transitions.ARRAYS]
        return int(sum(a.nbytes for a in arrays))

    def mode_angles(self) -> np.ndarray:
        return self.params.mode_angles()

    # ----------------------------------------------------------- lookups
    def states(self) -> np.ndarray:
        """The safe flag of every state, bool [plane * n_cells + cell]."""
        return np.unpackbits(self.safe, count=self.n_states, bitorder="little").astype(bool)

    def track_mask(self) -> np.ndarray:
        bits = np.unpackbits(self.mask_words.view(np.uint8), count=self.rows * self.cols, bitorder="little")
        return bits.reshape(self.rows, self.cols).astype(bool)

    def random_pose(self, rng: np.random.Generator, steering: float = 0.0, speed: float | None = None,
                    tries: int = 100000) -> tuple[float, float, float]:
        """A world pose drawn uniformly from the safe states holding `steering` (and, for a
        racing kernel, `speed`; default its lowest level), anywhere in the state's cell and
        heading bin."""
        p = self.params
        s = steering_state_index(steering, p.max_steer, p.modes) if p.steering_states > 1 else 0
        level = speed_level_index(p.speed_levels()[0] if speed is None else speed, p.speed_levels())
        q = self.substate(level, s) if level >= 0 else -1
        if q < 0:
            raise ValueError(f"no state holds steering {steering} at speed {speed}")
        S = self.per_heading
        if self._cells is None:
            self._cells = np.flatnonzero(self.track_mask())
        for _ in range(tries):
            cell, h = int(rng.integers(self.n_cells)), int(rng.integers(p.headings))
            state = (h * S + q) * self.n_cells + cell
            if (self.safe[state >> 3] >> (state & 7)) & 1:
                row, col = divmod(int(self._cells[cell]), self.cols)
                mx, my = (col + rng.random()) * p.cell, (row + rng.random()) * p.cell
                ox, oy, yaw0 = self.map.origin
                x = ox + math.cos(yaw0) * mx - math.sin(yaw0) * my
                y = oy + math.sin(yaw0) * mx + math.cos(yaw0) * my
                return x, y, yaw0 + (h + rng.random() - 0.5) * p.heading_bin
        raise ValueError("no safe state found: the kernel is empty")

    def contains(self, x: float, y: float, yaw: float, steering: float = 0.0, speed: float | None = None) -> bool:
        """Whether the state at world pose (x, y, yaw), holding `steering` at `speed`, is in
        the kernel (steering matters only for a kernel that tracks it, speed only for a
        racing kernel: default its lowest level)."""
        speed = float(self.params.speed_levels()[0]) if speed is None else float(speed)
        return bool(contains(self.lut, float(x), float(y), float(yaw), float(steering), speed))


@jit
def state_index(lut, x, y, yaw, steer, speed=0.0):
    """The kernel state of a world pose, steering angle and speed, or -1 off the track
    cells (or, for a racing kernel, above its top speed or at a steering angle the tyres
    cannot hold at that speed)."""
    words, rank, _, g, substates, levels = lut
    dx, dy = x - g[_OX], y - g[_OY]
    mx = g[_COS] * dx + g[_SIN] * dy
    my = -g[_SIN] * dx + g[_COS] * dy
    col = int(math.floor(mx / g[_CELL]))
    row = int(math.floor(my / g[_CELL]))
    cell = packed_index(words, rank, int(g[_COLS]), row, col)
    if cell < 0:
        return -1
    h = heading_index(yaw - g[_YAW0], int(g[_H]))
    S = int(g[_S])
    s = steering_state_index(steer, g[_MAXSTEER], S) if S > 1 else 0
    level = speed_level_index(speed, levels)
    if level < 0:
        return -1
    q = substates[level, s]
    if q < 0:
        return -1
    return (h * int(g[_Q]) + q) * int(g[_NCELLS]) + cell


@jit
def contains(lut, x, y, yaw, steer, speed=0.0):
    """True when the state of (x, y, yaw, steer[, speed]) is safe; off the track cells is not."""
    state = state_index(lut, x, y, yaw, steer, speed)
    if state < 0:
        return False
    safe = lut[2]
    return (safe[state >> 3] >> (state & 7)) & 1 == 1
