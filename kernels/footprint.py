"""K0: the (cell, heading) states where the car's footprint, plus a margin, touches no wall
wherever in the cell and heading bin the car actually is.

The footprint is the car's rectangle (length x width, plus `margin` on every side), grown
to cover every pose of the cell and bin (`covering_footprint`: +3 to +4 cm at the paper's
2.5 cm cells and 41 headings), centred on the cell centre and turned to the bin's heading.
It is safe when its interior overlaps no wall cell (a cell over an occupied pixel or past
the map edge); that is exact on the map's pixels when a pixel is a whole number of cells,
and conservative by under a cell otherwise.

Rather than testing every state, each run of wall cells next to the track "paints" the cells from
which a car at that heading would overlap it: a per-heading stencil of row intervals
(the rectangle is convex).  A footprint that overlaps any wall also overlaps one next to a
free cell of the same region (follow the segment from the centre), so wall cells next to
track cells are enough.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from kernels.grid import CellGrid
from kernels.lattice import Lattice
from kernels.params import KernelParams
from shared.jit import jit
from shared.vehicle_model import VehicleParams


def covering_footprint(params: KernelParams, vehicle: VehicleParams, extra: float = 0.0) -> tuple[float, float]:
    """Half length and half width of the rectangle, at a cell centre and a bin's heading,
    that holds the car's footprint plus the margin (and `extra`: a racing kernel's
    transient margin, `kernels/transitions.py`) at *every* pose of that cell and bin.

    Turning a rectangle (a, b) by up to half a bin d stays inside (a cos d + b sin d,
    b cos d + a sin d); moving its centre anywhere in the cell shifts it by at most
    cell / sqrt(2) along either of its axes.  So a state of K0 is safe for the car however
    it sits in its cell and bin, not just at the centre.
    """
    a = 0.5 * vehicle.length + params.margin + extra
    b = 0.5 * vehicle.width + params.margin + extra
    d = 0.5 * params.heading_bin
    shift = params.cell / math.sqrt(2.0)
    return a * math.cos(d) + b * math.sin(d) + shift, b * math.cos(d) + a * math.sin(d) + shift


def stencils(params: KernelParams, vehicle: VehicleParams, extra: float = 0.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Column intervals lo[h, r], hi[h, r] (r = row offset + D) of cells whose square
    overlaps the covering footprint's interior when the car sits at the centre of cell
    (0, 0).  Empty rows have lo > hi.  Returns (lo, hi, D)."""
    e = params.cell
    a, b = covering_footprint(params, vehicle, extra)
    reach = math.hypot(a, b) + e
    D = int(math.ceil(reach / e)) + 1
    offsets = np.arange(-D, D + 1)
    cx, cy = np.meshgrid(offsets * e, offsets * e)           # [row, col] cell centre offsets
    half = 0.5 * e
    H = params.headings
    lo = np.full((H, 2 * D + 1), 1, dtype=np.int32)
    hi = np.full((H, 2 * D + 1), 0, dtype=np.int32)
    for h in range(H):
        th = h * params.heading_bin
        ux, uy = math.cos(th), math.sin(th)
        ext_x = a * abs(ux) + b * abs(uy)
        ext_y = a * abs(uy) + b * abs(ux)
        cell_u = half * (abs(ux) + abs(uy))
        # separating-axis test between each cell square and the rectangle (strict: touching is not overlap)
        overlap = ((np.abs(cx) < ext_x + half) & (np.abs(cy) < ext_y + half)
                   & (np.abs(cx * ux + cy * uy) < a + cell_u)
                   & (np.abs(-cx * uy + cy * ux) < b + cell_u))
        for r in range(2 * D + 1):
            cols = np.nonzero(overlap[r])[0]
            if cols.size:
                lo[h, r], hi[h, r] = cols[0] - D, cols[-1] - D
    return lo, hi, D


def boundary_walls(grid: CellGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wall cells (the ring just off the grid included) 4-adjacent to a track cell, as
    runs along rows: (row, first col, last col)."""
    t = np.pad(grid.track, 1)
    near = np.zeros_like(t)
    near[1:, :] |= t[:-1, :]
    near[:-1, :] |= t[1:, :]
    near[:, 1:] |= t[:, :-1]
    near[:, :-1] |= t[:, 1:]
    walls = near & np.pad(grid.wall, 1, constant_values=True)
    edges = np.diff(np.pad(walls, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    r0, c0 = np.nonzero(edges == 1)
    r1, c1 = np.nonzero(edges == -1)          # same rows, same order: runs never overlap
    return (r0 - 1).astype(np.int32), (c0 - 1).astype(np.int32), (c1 - 2).astype(np.int32)


@jit(parallel=True)
def _paint(run_r, run_c0, run_c1, lo, hi, D, track, rows, words, row0, col0, active, first, out):
    """K0 plane first + h of `out` (uint64 [grid word * K0 planes + K0 plane]) = the track
    bits less the cells some wall run's stencil covers at heading h; written on the
    track's grid words only (`active`: off them the track bits are 0, as `out` is)."""
    H = lo.shape[0]
    R = out.shape[0] // track.shape[0]
    width = words * 64
    for h in prange(H):
        plane = track.copy()
        for b in range(run_r.shape[0]):
            for k in range(2 * D + 1):
                a, z = lo[h, k], hi[h, k]
                r = run_r[b] + k - D - row0
                if a > z or r < 0 or r >= rows:
                    continue
                c0 = max(0, run_c0[b] + a - col0)
                c1 = min(width - 1, run_c1[b] + z - col0)
                if c0 > c1:
                    continue
                w0, w1 = c0 >> 6, c1 >> 6
                for w in range(w0, w1 + 1):
                    m = ~np.uint64(0)
                    if w == w0:
                        m &= ~np.uint64(0) << np.uint64(c0 & 63)
                    if w == w1 and (c1 & 63) != 63:
                        m &= (np.uint64(1) << np.uint64((c1 & 63) + 1)) - np.uint64(1)
                    plane[r * words + w] &= ~m
        for i in range(active.shape[0]):
            out[active[i] * R + first + h] = plane[active[i]]


def safe_footprints(grid: CellGrid, params: KernelParams, vehicle: VehicleParams, lattice: Lattice,
                    extra=None) -> np.ndarray:
    """K0 as bitmaps on the lattice's padded grid, one K0 plane per heading; with `extra`
    (m per speed level: a racing kernel's transient margins, which grow the footprint on
    every side), one such block per level: K0 plane level * headings + heading.  Interleaved
    as the kernel's bitmaps are (uint64 [grid word * K0 planes + K0 plane], the K0 planes
    of one grid word side by side): a transition's K0 reads stay near the word it tests,
    and only the track's grid words are written (`Lattice.zeros`)."""
    runs = boundary_walls(grid)
    extras = np.zeros(1) if extra is None else np.asarray(extra, dtype=np.float64)
    if len(extras) * params.headings != lattice.k0_planes:
        raise ValueError(f"{len(extras)} transient margins x {params.headings} headings are not the lattice's "
                         f"{lattice.k0_planes} K0 planes")
    out = lattice.zeros(np.uint64, planes=lattice.k0_planes)
    for i, e in enumerate(extras):
        lo, hi, D = stencils(params, vehicle, float(e))
        _paint(*runs, lo, hi, D, lattice.track, lattice.rows, lattice.words, lattice.row0, lattice.col0,
               lattice.active, i * params.headings, out)
    return out


def k0_rows(substates: np.ndarray, headings: int) -> np.ndarray:
    """int64 [plane]: the K0 plane of `safe_footprints` (one per speed level and heading)
    that is K0 for each plane (heading x states per heading + state, `kernels/lattice.py`)."""
    Q = int(substates.max()) + 1
    level = np.empty(Q, dtype=np.int64)
    for v, q in zip(*np.nonzero(substates >= 0)):
        level[substates[v, q]] = v
    h = np.repeat(np.arange(headings), Q)
    return (np.tile(level, headings) * headings + h).astype(np.int64)
