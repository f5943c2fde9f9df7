"""A viability kernel in memory, and the lookups the car makes (numpy and numba only).

`Kernel.contains(x, y, yaw, steering)` answers in world coordinates; compiled code calls
`contains(kernel.lut, x, y, yaw, steering)` with the arrays in `kernel.lut`.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numba
import numpy as np

from kernels.grid import count_bits, packed_index
from kernels.params import KernelParams, heading_index, steering_state_index
from kernels.transitions import Transitions
from shared.vehicle_model import VehicleParams


@dataclass(frozen=True)
class MapInfo:
    """The map a kernel was built for; the digests pin it."""

    name: str
    path: str | None
    yaml_sha256: str
    image_sha256: str
    resolution: float
    origin: tuple[float, float, float]
    shape: tuple[int, int]          # pixels (rows, cols)

    @classmethod
    def of(cls, track) -> "MapInfo":
        files = track.files
        if files is not None:
            yaml_sha, image_sha = files.yaml_sha256, files.image_sha256
        else:                       # a track made in code: digest what it is made of
            image_sha = hashlib.sha256(np.packbits(track.free).tobytes() + repr(track.free.shape).encode()).hexdigest()
            yaml_sha = hashlib.sha256(repr((float(track.resolution), tuple(track.origin))).encode()).hexdigest()
        return cls(name=track.name,
                   path=str(files.yaml_path.resolve()) if files is not None and files.yaml_path else None,
                   yaml_sha256=yaml_sha, image_sha256=image_sha,
                   resolution=float(track.resolution), origin=tuple(float(v) for v in track.origin),
                   shape=tuple(int(v) for v in track.free.shape))

    def same_map(self, other: "MapInfo") -> bool:
        return (self.yaml_sha256, self.image_sha256) == (other.yaml_sha256, other.image_sha256)


# geometry vector layout for the compiled lookup
_OX, _OY, _COS, _SIN, _YAW0, _CELL, _COLS, _H, _S, _MAXSTEER, _SPACING, _NCELLS = range(12)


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

    def __post_init__(self):
        p = self.params
        spacing = 2 * p.max_steer / (p.modes - 1) if p.modes > 1 else 1.0
        ox, oy, yaw0 = self.map.origin
        self.geom = np.array([ox, oy, math.cos(yaw0), math.sin(yaw0), yaw0, p.cell, self.cols,
                              p.headings, p.steering_states, p.max_steer, spacing, self.n_cells])
        self.lut = (self.mask_words, self.rank, self.safe, self.geom)
        self._cells = None

    # ------------------------------------------------------------- sizes
    @property
    def planes(self) -> int:
        """(heading, steering) pairs: states per cell."""
        return self.params.headings * self.params.steering_states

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
        arrays = [self.mask_words, self.rank, self.safe] + [getattr(self.table, n) for n in Transitions.ARRAYS]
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

    def random_pose(self, rng: np.random.Generator, steering: float = 0.0,
                    tries: int = 100000) -> tuple[float, float, float]:
        """A world pose drawn uniformly from the safe states holding `steering` (anywhere in
        the state's cell and heading bin)."""
        p = self.params
        S = p.steering_states
        s = steering_state_index(steering, p.max_steer, p.modes) if S > 1 else 0
        if self._cells is None:
            self._cells = np.flatnonzero(self.track_mask())
        for _ in range(tries):
            cell, h = int(rng.integers(self.n_cells)), int(rng.integers(p.headings))
            state = (h * S + s) * self.n_cells + cell
            if (self.safe[state >> 3] >> (state & 7)) & 1:
                row, col = divmod(int(self._cells[cell]), self.cols)
                mx, my = (col + rng.random()) * p.cell, (row + rng.random()) * p.cell
                ox, oy, yaw0 = self.map.origin
                x = ox + math.cos(yaw0) * mx - math.sin(yaw0) * my
                y = oy + math.sin(yaw0) * mx + math.cos(yaw0) * my
                return x, y, yaw0 + (h + rng.random() - 0.5) * p.heading_bin
        raise ValueError("no safe state found: the kernel is empty")

    def contains(self, x: float, y: float, yaw: float, steering: float = 0.0) -> bool:
        """Whether the state at world pose (x, y, yaw), holding `steering`, is in the kernel
        (steering matters only for a kernel that tracks it)."""
        return bool(contains(self.lut, float(x), float(y), float(yaw), float(steering)))


@numba.njit(cache=True)
def state_index(lut, x, y, yaw, steer):
    """The kernel state of a world pose and steering angle, or -1 off the track cells."""
    words, rank, _, g = lut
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
    return (h * S + s) * int(g[_NCELLS]) + cell


@numba.njit(cache=True)
def contains(lut, x, y, yaw, steer):
    """True when the state of (x, y, yaw, steer) is safe; off the track cells is not."""
    state = state_index(lut, x, y, yaw, steer)
    if state < 0:
        return False
    safe = lut[2]
    return (safe[state >> 3] >> (state & 7)) & 1 == 1
