"""The kernel's cells over a track, and which of them are track cells.

Cells are squares of side `1 / cells_per_m` aligned with the map's grid (row 0 at the
bottom, like `Track.free`).  A cell is a *wall* when it overlaps an occupied pixel or
reaches past the map's edge; a *track cell* is a cell that is not a wall and lies in a
free region the reference path runs through (so the inside and outside of a track drawn
as two thin lines do not count).  Only track cells are stored: a packed bit mask over the
grid plus a rank directory give a cell's index in O(1), which is what the on-car lookup
and the kernel file use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import prange
from scipy import ndimage

from shared.errors import InputError
from shared.jit import jit
from shared.track import Track


@dataclass
class CellGrid:
    """Track cells of one track at one cell size."""

    cell: float                  # m
    rows: int
    cols: int
    track: np.ndarray            # bool (rows, cols): track cells
    wall: np.ndarray             # bool (rows, cols): cells overlapping an occupied pixel or the map edge

    @property
    def n_cells(self) -> int:
        return int(self.track.sum())

    def cell_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of every track cell, in index order."""
        r, c = np.nonzero(self.track)
        return r.astype(np.int32), c.astype(np.int32)


def _pixel_span(n_cells: int, cell: float, res: float, n_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """First and last pixel each cell overlaps along one axis (last may be >= n_pixels:
    the cell reaches off the map)."""
    k = np.arange(n_cells)
    eps = 1e-9
    first = np.floor(k * cell / res + eps).astype(np.int64)
    last = np.ceil((k + 1) * cell / res - eps).astype(np.int64) - 1
    return first, np.maximum(first, last)


@jit(parallel=True)
def _classify(occupied, in_track, r0, r1, c0, c1, centre_r, centre_c, wall, track):
    """wall: the cell overlaps an occupied pixel or the map edge; track: not a wall and
    the pixel under its centre is in a track region."""
    px_rows, px_cols = occupied.shape
    for i in prange(wall.shape[0]):
        for j in range(wall.shape[1]):
            w = r1[i] >= px_rows or c1[j] >= px_cols
            if not w:
                for pr in range(r0[i], r1[i] + 1):
                    for pc in range(c0[j], c1[j] + 1):
                        if occupied[pr, pc]:
                            w = True
                            break
                    if w:
                        break
            wall[i, j] = w
            track[i, j] = not w and in_track[centre_r[i], centre_c[j]]


def cell_grid(track: Track, cell: float) -> CellGrid:
    """The track cells of `track` at cell side `cell` (m)."""
    res = track.resolution
    px_rows, px_cols = track.free.shape
    rows = int(math.ceil(px_rows * res / cell - 1e-9))
    cols = int(math.ceil(px_cols * res / cell - 1e-9))
    r0, r1 = _pixel_span(rows, cell, res, px_rows)
    c0, c1 = _pixel_span(cols, cell, res, px_cols)

    # free regions the reference path runs through (4-connected, as a car cannot squeeze
    # through two pixels that touch at a corner)
    labels, _ = ndimage.label(track.free)
    path = np.vstack([track.centerline] + ([track.raceline] if track.raceline is not None else []))
    pr, pc = track.world_to_cell(path[:, 0], path[:, 1])
    inside = track.in_grid(pr, pc)
    ids = np.unique(labels[pr[inside], pc[inside]])
    ids = ids[ids > 0]
    if ids.size == 0:
        raise InputError(track.name, "the reference path runs through no free space of the map")
    in_track = np.isin(labels, ids)
    # a cell belongs to the region of the pixel under its centre
    centre_r = np.minimum(np.floor((np.arange(rows) + 0.5) * cell / res).astype(np.int64), px_rows - 1)
    centre_c = np.minimum(np.floor((np.arange(cols) + 0.5) * cell / res).astype(np.int64), px_cols - 1)
    wall = np.empty((rows, cols), dtype=bool)
    track_cells = np.empty((rows, cols), dtype=bool)
    _classify(~track.free, in_track, r0, r1, c0, c1, centre_r, centre_c, wall, track_cells)
    return CellGrid(cell=cell, rows=rows, cols=cols, track=track_cells, wall=wall)


# ------------------------------------------------------------------ packed lookup
def pack_mask(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A bool grid as little-endian uint64 words over its row-major bits, and the rank
    directory: rank[w] = set bits in words[:w]."""
    flat = np.packbits(mask.ravel(), bitorder="little")
    flat = np.concatenate([flat, np.zeros((-len(flat)) % 8, dtype=np.uint8)])
    words = flat.view(np.uint64).copy()
    counts = np.unpackbits(flat, bitorder="little").reshape(-1, 64).sum(axis=1)
    rank = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    return words, rank


@jit(inline="always")
def popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return int((x * np.uint64(0x0101010101010101)) >> np.uint64(56))


@jit(parallel=True)
def _count(bits, chunks):
    step = (bits.shape[0] + chunks - 1) // chunks
    out = np.zeros(chunks, dtype=np.int64)
    for c in prange(chunks):
        s = 0
        for i in range(c * step, min(bits.shape[0], (c + 1) * step)):
            s += popcount(bits[i])
        out[c] = s
    return out


def count_bits(bits: np.ndarray) -> int:
    """Set bits in a uint64 array."""
    return int(_count(bits.ravel(), 64).sum())


@jit
def packed_index(words, rank, cols, row, col):
    """Index of track cell (row, col) from the packed mask, or -1 (also off the grid)."""
    if row < 0 or col < 0 or col >= cols:
        return -1
    bit = row * cols + col
    w = bit >> 6
    if w >= words.shape[0]:
        return -1
    word = words[w]
    b = np.uint64(bit & 63)
    if (word >> b) & np.uint64(1) == np.uint64(0):
        return -1
    below = word & ((np.uint64(1) << b) - np.uint64(1))
    return rank[w] + popcount(below)
