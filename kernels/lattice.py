"""State sets as bitmaps: one bit per (plane, cell) on a padded grid, 64 cells per word.

plane = heading * S + steering.  Each plane is a grid of `rows` x `words` uint64 words
over the track cells' bounding box, padded all round so that every checked point of a
track cell stays inside it; padding bits are 0, i.e. off the map is unsafe (never
clamped onto the edge).

The transition table becomes word offsets: mode u's k-th checked point from a cell of
plane p lies in plane t at (row + dr, col + dc), so the 64 cells of a word read 64
consecutive bits of plane t, `dr` rows down and `dc` bits along: one or two word loads
and a shift.  `open_bits` tests all 64 states of a word at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import prange

from kernels.grid import CellGrid, count_bits, popcount  # noqa: F401  (count_bits: re-exported)


@dataclass
class Lattice:
    rows: int                  # padded rows
    words: int                 # words per padded row
    row0: int                  # grid row r is padded row r - row0
    col0: int                  # grid col c is bit c - col0 of its padded row
    planes: int
    track: np.ndarray          # uint64 [rows * words]: the track cells
    active: np.ndarray         # int64 [n]: in-plane index (row * words + word) of every word with a track cell
    offset: np.ndarray         # int64 [plane, mode, check]: target plane * plane_words + dr * words + (dc >> 6)
    shift: np.ndarray          # int64 [plane, mode, check]: dc & 63
    valid: np.ndarray          # bool [plane, mode]   (modes and checks in test order, see `of`)
    rev_start: np.ndarray      # int64 [plane + 1]: CSR over target planes of ...
    rev_plane: np.ndarray      # int64: ... the source plane,
    rev_offset: np.ndarray     # int64: ... dr * words + (dc >> 6), and
    rev_shift: np.ndarray      # int64: ... dc & 63 of every distinct way a source word reads the target

    @property
    def plane_words(self) -> int:
        return self.rows * self.words

    @classmethod
    def of(cls, grid: CellGrid, table) -> "Lattice":
        H, S, M, C = table.shape
        reach_r = int(np.abs(table.d_row).max(initial=0))
        reach_c = int(np.abs(table.d_col).max(initial=0))
        pad_rows = reach_r + 1
        pad_cols = 64 * (reach_c // 64 + 1)
        r, c = np.nonzero(grid.track)
        r0, r1, c0, c1 = (int(r.min()), int(r.max()), int(c.min()), int(c.max())) if r.size else (0, 0, 0, 0)
        rows = (r1 - r0 + 1) + 2 * pad_rows
        words = (pad_cols + (c1 - c0 + 1) + pad_cols + 63) // 64
        dense = np.zeros((rows, words * 64), dtype=bool)
        dense[pad_rows:pad_rows + r1 - r0 + 1, pad_cols:pad_cols + c1 - c0 + 1] = grid.track[r0:r1 + 1, c0:c1 + 1]
        track = np.packbits(dense, axis=1, bitorder="little").view(np.uint64).reshape(-1).copy()
        active = np.flatnonzero(track).astype(np.int64)
        P = H * S
        plane_words = rows * words
        dr = table.d_row.astype(np.int64).reshape(P, M, C)
        dc = table.d_col.astype(np.int64).reshape(P, M, C)
        target = (table.heading.astype(np.int64) * S + table.steer).reshape(P, M, C)
        valid = table.valid.reshape(P, M).copy()
        offset = target * plane_words + dr * words + (dc >> 6)
        shift = dc & 63
        # test order (the result does not depend on it): straight modes first, the end of a
        # transition before its middle - the likeliest to cover a word, the likeliest to fail
        order = np.array(sorted(range(M), key=lambda u: abs(u - (M - 1) / 2)))
        first = (slice(None), order, slice(None, None, -1))
        # predecessors: per target plane, the distinct (source plane, dr, dc) that read it
        src = np.broadcast_to(np.arange(P)[:, None, None], (P, M, C))
        keep = np.broadcast_to(valid[:, :, None], (P, M, C))
        key = np.unique(np.stack([target[keep], src[keep], dr[keep], dc[keep]], axis=1), axis=0)
        rev_start = np.searchsorted(key[:, 0], np.arange(P + 1)).astype(np.int64)
        return cls(rows=rows, words=words, row0=r0 - pad_rows, col0=c0 - pad_cols, planes=P, track=track,
                   active=active, offset=np.ascontiguousarray(offset[first]),
                   shift=np.ascontiguousarray(shift[first]), valid=np.ascontiguousarray(valid[:, order]),
                   rev_start=rev_start,
                   rev_plane=key[:, 1].astype(np.int64), rev_offset=key[:, 2] * words + (key[:, 3] >> 6),
                   rev_shift=key[:, 3] & 63)

    def evaluation(self):
        """The arrays `open_bits` needs."""
        return self.offset, self.shift, self.valid

    def predecessors(self):
        return self.rev_start, self.rev_plane, self.rev_offset, self.rev_shift


@numba.njit(cache=True, inline="always")
def read_bits(bits, at, shift):
    """64 bits of `bits` starting `shift` bits into word `at`."""
    if shift == 0:
        return bits[at]
    return (bits[at] >> np.uint64(shift)) | (bits[at + 1] << np.uint64(64 - shift))


@numba.njit(cache=True, inline="always")
def open_bits(live, bits, plane, j, offset, shift, valid):
    """Of the states set in `live` (word j of `plane`), those with a mode whose checked
    points are all set in `bits`."""
    covered = np.uint64(0)
    for u in range(offset.shape[1]):
        if not valid[plane, u]:
            continue
        m = live & ~covered
        for k in range(offset.shape[2]):
            m &= read_bits(bits, offset[plane, u, k] + j, shift[plane, u, k])
            if m == 0:
                break
        covered |= m
        if covered == live:
            break
    return covered


@numba.njit(cache=True, inline="always")
def _first_run(m):
    """(start, length) of the lowest run of set bits of a non-zero word, and the word
    without it."""
    start = _ctz(m & (~m + np.uint64(1)))
    rest = m >> np.uint64(start)
    run = 64 - start if rest == ~np.uint64(0) else _ctz(~rest)
    if start + run >= 64:
        return start, run, np.uint64(0)
    return start, run, m & ~(((np.uint64(1) << np.uint64(run)) - np.uint64(1)) << np.uint64(start))


@numba.njit(cache=True, inline="always")
def _low_bits(x, n):
    return x if n >= 64 else x & ((np.uint64(1) << np.uint64(n)) - np.uint64(1))


@numba.njit(cache=True)
def gather_states(bits, track, active, plane_words, planes, n_cells, out):
    """Pack the bits of track cells, plane by plane in cell order, into `out` (uint64,
    little-endian bit stream: state plane * n_cells + cell).  Returns the bits written."""
    pos = 0
    for p in range(planes):
        base = p * plane_words
        for a in range(active.shape[0]):
            m, d = track[active[a]], bits[base + active[a]]
            while m != 0:
                start, run, m = _first_run(m)
                chunk = _low_bits(d >> np.uint64(start), run)
                w, b = pos >> 6, pos & 63
                out[w] |= chunk << np.uint64(b)
                if b + run > 64:
                    out[w + 1] |= chunk >> np.uint64(64 - b)
                pos += run
    return pos


@numba.njit(cache=True)
def scatter_states(packed, track, active, plane_words, planes, bits):
    """The inverse of `gather_states`: spread a state bit stream over the planes' bitmaps."""
    pos = 0
    for p in range(planes):
        base = p * plane_words
        for a in range(active.shape[0]):
            m, word = track[active[a]], np.uint64(0)
            while m != 0:
                start, run, m = _first_run(m)
                w, b = pos >> 6, pos & 63
                chunk = packed[w] >> np.uint64(b)
                if b + run > 64:
                    chunk |= packed[w + 1] << np.uint64(64 - b)
                word |= _low_bits(chunk, run) << np.uint64(start)
                pos += run
            bits[base + active[a]] = word
    return pos


@numba.njit(cache=True, inline="always")
def _ctz(x):
    """Trailing zeros of a non-zero uint64."""
    n = 0
    if x & np.uint64(0xFFFFFFFF) == 0:
        n += 32
        x >>= np.uint64(32)
    if x & np.uint64(0xFFFF) == 0:
        n += 16
        x >>= np.uint64(16)
    if x & np.uint64(0xFF) == 0:
        n += 8
        x >>= np.uint64(8)
    if x & np.uint64(0xF) == 0:
        n += 4
        x >>= np.uint64(4)
    if x & np.uint64(0x3) == 0:
        n += 2
        x >>= np.uint64(2)
    if x & np.uint64(0x1) == 0:
        n += 1
    return n


def dense_planes(bits: np.ndarray, lattice: Lattice, grid_rows: int, grid_cols: int) -> np.ndarray:
    """Bitmaps -> bool [plane, row, col] on the whole grid (for tests)."""
    planes = bits.size // lattice.plane_words
    raw = bits.reshape(planes, lattice.rows, lattice.words).view(np.uint8)
    flags = np.unpackbits(raw, axis=2, bitorder="little").astype(bool)
    out = np.zeros((planes, grid_rows, grid_cols), dtype=bool)
    r0, c0 = max(0, lattice.row0), max(0, lattice.col0)
    r1, c1 = min(grid_rows, lattice.row0 + lattice.rows), min(grid_cols, lattice.col0 + lattice.words * 64)
    out[:, r0:r1, c0:c1] = flags[:, r0 - lattice.row0:r1 - lattice.row0, c0 - lattice.col0:c1 - lattice.col0]
    return out
