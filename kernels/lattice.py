"""State sets as bitmaps: one bit per (cell, plane) on a padded grid, 64 cells per word.

plane = heading * S + s, s the state within the heading (the steering state; for a racing
kernel the (speed, steering) pair, `kernels/transitions.py`).  The grid is the track cells' bounding box, `rows` x
`words` uint64 words, padded all round so that every checked point of a track cell
stays inside it; padding bits are 0, i.e. off the map is unsafe (never clamped onto the
edge).  Word x = j * planes + p holds the 64 cells of grid word j (row * words + w) in
plane p: the planes of one grid word sit side by side, so a transition's checked points,
which land within half a metre, in whichever plane, stay in the few hundred kilobytes of
grid words around it (the cache), and only the grid words near the track are ever
touched in memory (the rest of the box stays unallocated zero pages).

The transition table becomes word offsets: mode u's k-th checked point from a cell of
plane p lies in plane t at (row + dr, col + dc), so the 64 cells of a word read 64
consecutive bits of plane t, `dr` rows and `dc` bits away: one or two word loads and a
shift.  `open_bits` tests all 64 states of a word at once.  A checked point that need only
be clear of walls (`KernelParams.kernel_checks`) reads K0 instead, which never changes:
the same loads from K0's planes (one per heading and speed level, interleaved by grid
word as the bitmaps are: `k0_offset`), and no reverse entry; of those, a transition reads
only as many as keep its read points at most `KernelParams.check_spacing` apart (a slow transition's recorded points are closer than
that, and the footprints of points that close overlap anyway: `k0_count`).
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass

import numpy as np
from numba import prange

from kernels.grid import CellGrid, count_bits, popcount
from kernels.params import mode_test_order
from shared.jit import jit

# Bytes of a state bitmap (`Lattice.size` words of 8 bytes) above which `Lattice.zeros`
# maps its arrays 4 kB at a time.  numpy asks the OS for 2 MB pages on large arrays, and
# one word written maps the whole 2 MB around it, so the padded box around a thin loop of
# track became resident nearly whole (BrandsHatch's racing bitmap: 2.3 GB, 0.4 GB of it
# near the track).  Under this (the fixed-speed kernels of the built-in track and the
# paper maps, 34-182 MiB; the racing ones of the built-in track and f1_aut, 189-256 MiB)
# the large pages cost little and make a fixed-speed fixed point about 10 % faster; over
# it (the other paper maps' racing kernels, 615-877 MiB) 4 kB pages were no slower
# (docs/kernels.md, "Memory on a big map").
SMALL_PAGES_ABOVE = 256 << 20
WORKING_BYTES_PER_WORD = 11     # the fixed point's bitmap (8 bytes a word), its two mark arrays and its hints
PAGE = 4096


@dataclass
class Lattice:
    rows: int                  # padded rows
    words: int                 # words per padded row
    row0: int                  # grid row r is padded row r - row0
    col0: int                  # grid col c is bit c - col0 of its padded row
    planes: int
    k0_planes: int             # K0's planes: one per heading, and racing per speed level (`kernels/footprint.py`)
    track: np.ndarray          # uint64 [rows * words]: the track cells
    active: np.ndarray         # int64 [n]: grid word (row * words + word) of every word with a track cell
    offset: np.ndarray         # int64 [plane, mode, check]: (dr * words + (dc >> 6)) * planes + target plane
    shift: np.ndarray          # int64 [plane, mode, check]: dc & 63
    valid: np.ndarray          # bool [plane, mode]   (modes and checks in test order, see `of`)
    k0_offset: np.ndarray      # int64 [plane, mode, K0 check]: (dr * words + (dc >> 6)) * k0_planes + the
                               #        target's K0 plane, from the grid word's K0
    k0_shift: np.ndarray       # int64 [plane, mode, K0 check]: dc & 63
    k0_count: np.ndarray       # int64 [plane, mode]: K0 checks read (the first ones of k0_offset)
    rev_start: np.ndarray      # int64 [plane + 1]: CSR over target planes of ...
    rev_offset: np.ndarray     # int64: ... how far back the reading word is, (dr * words + (dc >> 6)) * planes
                               #        + target - source, and
    rev_shift: np.ndarray      # int64: ... dc & 63, for every distinct way a source word reads the target

    @property
    def plane_words(self) -> int:
        """Words in one plane (the padded grid)."""
        return self.rows * self.words

    @property
    def size(self) -> int:
        """Words of a state bitmap: every plane of every grid word."""
        return self.plane_words * self.planes

    @property
    def small_pages(self) -> bool:
        """Whether `zeros` maps its arrays 4 kB at a time (a big map: SMALL_PAGES_ABOVE)."""
        return self.size * 8 > SMALL_PAGES_ABOVE

    def working_bytes(self) -> int:
        """About the build's peak memory beyond the interpreter and the map: the fixed
        point's bitmap, its two mark arrays and its hints, K0, and the kernel's packed
        states (a bit a state).  The whole padded box, or on a big map (`small_pages`) the
        4 kB pages that hold the track's grid words."""
        packed = self.planes * count_bits(self.track) // 8
        if not self.small_pages:
            return self.plane_words * (self.planes * WORKING_BYTES_PER_WORD + self.k0_planes * 8) + packed
        pages = (_pages(self.active, self.planes * 8) + 3 * _pages(self.active, self.planes)
                 + _pages(self.active, self.k0_planes * 8))
        return pages * PAGE + packed

    def zeros(self, dtype, planes: int | None = None) -> np.ndarray:
        """A zeroed array of one `dtype` per word of a state bitmap (or of `planes` planes:
        K0's).  Only the track's grid words are ever written, and the pages of the rest
        stay unmapped; on a big map (`small_pages`) 4 kB pages rather than numpy's 2 MB
        ones (SMALL_PAGES_ABOVE)."""
        n = self.plane_words * (self.planes if planes is None else planes)
        if not (self.small_pages and hasattr(mmap, "MAP_PRIVATE")):     # (MAP_PRIVATE: a POSIX system)
            return np.zeros(n, dtype=dtype)
        n_bytes = n * np.dtype(dtype).itemsize
        pages = mmap.mmap(-1, n_bytes, flags=mmap.MAP_PRIVATE)      # anonymous: zero until written
        if hasattr(mmap, "MADV_NOHUGEPAGE"):
            try:
                pages.madvise(mmap.MADV_NOHUGEPAGE)
            except OSError:         # a kernel without huge pages: 4 kB pages are all there are
                pass
        return np.frombuffer(pages, dtype=dtype)

    @classmethod
    def of(cls, grid: CellGrid, table, params=None, k0_rows=None) -> "Lattice":
        """The lattice of a grid under the table of `params` (None: a fixed-speed table,
        every checked point a kernel state); `k0_rows` (`kernels/footprint.py`) places the
        K0 of the checked points that need only that."""
        H, S, M, C = table.shape
        speed_modes = params.speed_modes if params is not None else 1
        in_k = params.kernel_checks() if params is not None else np.ones(C, dtype=bool)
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
        dr = table.d_row.astype(np.int64).reshape(P, M, C)
        dc = table.d_col.astype(np.int64).reshape(P, M, C)
        target = (table.heading.astype(np.int64) * S + table.steer).reshape(P, M, C)
        valid = table.valid.reshape(P, M).copy()
        offset = (dr * words + (dc >> 6)) * P + target
        shift = dc & 63
        # test order (the result does not depend on it): straight modes first, the end of a
        # transition before its middle - the likeliest to cover a word, the likeliest to fail
        order = mode_test_order(M // speed_modes, speed_modes)
        # K0's planes: one per heading, and racing per speed level (its transient margin), as
        # `safe_footprints` paints them; a speed level may hold no plane (no steering its grip
        # allows), so this is not the planes' highest K0 plane
        k0_planes = H * (len(params.speed_levels()) if params is not None and params.racing else 1)
        k0_offset = np.zeros((P, M, 0), dtype=np.int64)
        if not in_k.all():
            k0_offset = (dr[:, :, ~in_k] * words + (dc[:, :, ~in_k] >> 6)) * k0_planes + k0_rows[target[:, :, ~in_k]]
        k0_shift = shift[:, :, ~in_k]
        spacing = params.check_spacing / grid.cell if params is not None else 0.0
        k0_offset, k0_shift, k0_count = _thin(k0_offset, k0_shift, dr, dc, in_k, spacing)
        first_k0 = (slice(None), order, slice(None))          # _thin put them farthest first already
        dr, dc, target, offset, shift = (a[:, :, in_k] for a in (dr, dc, target, offset, shift))
        Ck = int(in_k.sum())
        first = (slice(None), order, slice(None, None, -1))
        # predecessors: per target plane, the distinct (source plane, dr, dc) that read it
        src = np.broadcast_to(np.arange(P)[:, None, None], (P, M, Ck))
        keep = np.broadcast_to(valid[:, :, None], (P, M, Ck))
        key = np.unique(np.stack([target[keep], src[keep], dr[keep], dc[keep]], axis=1), axis=0)
        rev_start = np.searchsorted(key[:, 0], np.arange(P + 1)).astype(np.int64)
        return cls(rows=rows, words=words, row0=r0 - pad_rows, col0=c0 - pad_cols, planes=P, k0_planes=k0_planes,
                   track=track,
                   active=active, offset=np.ascontiguousarray(offset[first]),
                   shift=np.ascontiguousarray(shift[first]), valid=np.ascontiguousarray(valid[:, order]),
                   k0_offset=np.ascontiguousarray(k0_offset[first_k0]),
                   k0_shift=np.ascontiguousarray(k0_shift[first_k0]),
                   k0_count=np.ascontiguousarray(k0_count[:, order]),
                   rev_start=rev_start,
                   rev_offset=(key[:, 2] * words + (key[:, 3] >> 6)) * P + key[:, 0] - key[:, 1],
                   rev_shift=key[:, 3] & 63)

    def evaluation(self):
        """What `open_bits` needs but the bitmaps and K0."""
        return self.offset, self.shift, self.valid, self.k0_offset, self.k0_shift, self.k0_count, self.k0_planes

    def predecessors(self):
        return self.rev_start, self.rev_offset, self.rev_shift


def _pages(active: np.ndarray, block: int) -> int:
    """The 4 kB pages that blocks of `block` bytes, one per grid word of `active` (in
    order), cover; a page shared by two blocks counts once."""
    first = active * block // PAGE
    last = ((active + 1) * block - 1) // PAGE
    start = np.maximum(first, np.concatenate([[-1], last[:-1]]) + 1)
    return int(np.maximum(0, last - start + 1).sum())


@jit
def _thin(k0_offset, k0_shift, dr, dc, in_k, spacing):
    """Of each transition's K0 checks, those that keep the points read - the start, these,
    the kernel checks - at most `spacing` cells apart (dr, dc: every check's cell offset,
    in time order): a K0 check is left out when the next point is within `spacing` of the
    last one kept.  Returns the kept ones first, farthest first (the likeliest to fail),
    and how many."""
    P, M, C = dr.shape
    offset, shift = np.zeros_like(k0_offset), np.zeros_like(k0_shift)
    count = np.zeros((P, M), dtype=np.int64)
    kept = np.empty(C, dtype=np.int64)
    for p in range(P):
        for u in range(M):
            lr, lc, n, i0 = 0.0, 0.0, 0, 0
            for i in range(C):
                if in_k[i]:
                    lr, lc = dr[p, u, i], dc[p, u, i]
                    continue
                # the next point exists: the last check is a kernel check
                if (dr[p, u, i + 1] - lr) ** 2 + (dc[p, u, i + 1] - lc) ** 2 > spacing * spacing:
                    kept[n] = i0
                    n += 1
                    lr, lc = dr[p, u, i], dc[p, u, i]
                i0 += 1
            for k in range(n):
                offset[p, u, k] = k0_offset[p, u, kept[n - 1 - k]]
                shift[p, u, k] = k0_shift[p, u, kept[n - 1 - k]]
            count[p, u] = n
    return offset, shift, count


@jit(inline="always")
def read_bits(bits, at, shift, stride):
    """64 bits of a plane starting `shift` bits into word `at` (the next grid word of the
    same plane is `stride` words on)."""
    if shift == 0:
        return bits[at]
    return (bits[at] >> np.uint64(shift)) | (bits[at + stride] << np.uint64(64 - shift))


@jit(inline="always")
def open_bits(live, bits, plane, base, offset, shift, valid, k0, k0_offset, k0_shift, k0_count, k0_planes,
              start=0):
    """Of the states set in `live` (word base + plane, base = grid word * planes), those
    with a mode whose kernel checked points are all set in `bits` and whose other checked
    points are all set in `k0` (`k0_planes` planes, interleaved as the bitmaps' are:
    `spread_k0`); and the first mode that kept any.
    Modes are tried from `start` on (the word's last witness: the likeliest again), round
    the test order."""
    stride = offset.shape[0]
    modes = offset.shape[1]
    k0_base = (base // stride) * k0_planes
    covered = np.uint64(0)
    first = start
    for i in range(modes):
        u = start + i
        if u >= modes:
            u -= modes
        if not valid[plane, u]:
            continue
        m = live & ~covered
        for k in range(offset.shape[2]):
            m &= read_bits(bits, offset[plane, u, k] + base, shift[plane, u, k], stride)
            if m == 0:
                break
        for k in range(k0_count[plane, u]):
            if m == 0:
                break
            m &= read_bits(k0, k0_offset[plane, u, k] + k0_base, k0_shift[plane, u, k], k0_planes)
        if m != 0 and covered == 0:
            first = u
        covered |= m
        if covered == live:
            break
    return covered, first


@jit(parallel=True)
def spread_k0(k0, rows, active, plane_words, bits):
    """Every plane p starts from its K0, K0 plane rows[p] (k0: uint64 [grid word *
    K0 planes + K0 plane], one per heading, and per speed level for a racing kernel:
    `kernels/footprint.py`); only the track's grid words are written."""
    P = bits.shape[0] // plane_words
    R = k0.shape[0] // plane_words
    for a in prange(active.shape[0]):
        j = active[a]
        for p in range(P):
            bits[j * P + p] = k0[j * R + rows[p]]


@jit(inline="always")
def _first_run(m):
    """(start, length) of the lowest run of set bits of a non-zero word, and the word
    without it."""
    start = _ctz(m & (~m + np.uint64(1)))
    rest = m >> np.uint64(start)
    run = 64 - start if rest == ~np.uint64(0) else _ctz(~rest)
    if start + run >= 64:
        return start, run, np.uint64(0)
    return start, run, m & ~(((np.uint64(1) << np.uint64(run)) - np.uint64(1)) << np.uint64(start))


@jit(inline="always")
def _low_bits(x, n):
    return x if n >= 64 else x & ((np.uint64(1) << np.uint64(n)) - np.uint64(1))


@jit
def _first_cells(track, active):
    """Index of the first track cell of every active grid word (cells in row-major order)."""
    out = np.empty(active.shape[0], dtype=np.int64)
    c = 0
    for a in range(active.shape[0]):
        out[a] = c
        c += popcount(track[active[a]])
    return out


GATHER_BLOCK = 8     # planes packed together: one cache line of each grid word's planes


@jit
def _track_runs(track, active):
    """The runs of track cells of every active grid word: (start bit, length) pairs,
    `count[a]` of them from `first[a]` (the same for every plane, so found once)."""
    count = np.empty(active.shape[0], dtype=np.int64)
    for a in range(active.shape[0]):
        count[a] = popcount(track[active[a]] & ~(track[active[a]] << np.uint64(1)))
    first = np.zeros(active.shape[0] + 1, dtype=np.int64)
    first[1:] = np.cumsum(count)
    starts = np.empty(first[-1], dtype=np.int64)
    lengths = np.empty(first[-1], dtype=np.int64)
    for a in range(active.shape[0]):
        m, k = track[active[a]], first[a]
        while m != 0:
            starts[k], lengths[k], m = _first_run(m)
            k += 1
    return first, starts, lengths


@jit(inline="always")
def _gather_block(bits, active, cells, runs, planes, n_cells, p0, p1, out):
    """Pack planes p0..p1-1: one pass over the grid words, which reads their planes side
    by side, writing as many sequential streams of `out`."""
    first, starts, lengths = runs
    for a in range(active.shape[0]):
        j = active[a]
        for p in range(p0, p1):
            d = bits[j * planes + p]
            pos = p * n_cells + cells[a]
            for k in range(first[a], first[a + 1]):
                start, run = starts[k], lengths[k]
                chunk = _low_bits(d >> np.uint64(start), run)
                w, b = pos >> 6, pos & 63
                out[w] |= chunk << np.uint64(b)
                if b + run > 64:
                    out[w + 1] |= chunk >> np.uint64(64 - b)
                pos += run


@jit(parallel=True)
def gather_states(bits, track, active, planes, n_cells, out):
    """Pack the bits of track cells, plane by plane in cell order, into `out` (zeroed
    uint64, little-endian bit stream: state plane * n_cells + cell).  Both cores, a block
    of GATHER_BLOCK planes each: even blocks, then odd ones, so that no two threads write
    the same word of `out` (a block spans more than a word)."""
    cells = _first_cells(track, active)
    runs = _track_runs(track, active)
    B = GATHER_BLOCK
    blocks = (planes + B - 1) // B
    if n_cells < 64:
        _gather_block(bits, active, cells, runs, planes, n_cells, 0, planes, out)
        return
    for parity in range(2):
        for q in prange((blocks - parity + 1) // 2):
            b = 2 * q + parity
            _gather_block(bits, active, cells, runs, planes, n_cells, b * B, min(planes, (b + 1) * B), out)


@jit(parallel=True)
def scatter_states(packed, track, active, planes, n_cells, bits):
    """The inverse of `gather_states`: spread a state bit stream over the bitmaps."""
    first = _first_cells(track, active)
    for p in prange(planes):
        for a in range(active.shape[0]):
            j = active[a]
            m, word = track[j], np.uint64(0)
            pos = p * n_cells + first[a]
            while m != 0:
                start, run, m = _first_run(m)
                w, b = pos >> 6, pos & 63
                chunk = packed[w] >> np.uint64(b)
                if b + run > 64:
                    chunk |= packed[w + 1] << np.uint64(64 - b)
                word |= _low_bits(chunk, run) << np.uint64(start)
                pos += run
            bits[j * planes + p] = word


@jit(inline="always")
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
    """Bitmaps interleaved by grid word (K0: [grid word * planes + plane]) -> bool [plane,
    row, col] on the whole grid (for tests)."""
    planes = bits.size // lattice.plane_words
    raw = np.ascontiguousarray(bits.reshape(lattice.rows, lattice.words, planes).transpose(2, 0, 1)).view(np.uint8)
    flags = np.unpackbits(raw, axis=2, bitorder="little").astype(bool)
    out = np.zeros((planes, grid_rows, grid_cols), dtype=bool)
    r0, c0 = max(0, lattice.row0), max(0, lattice.col0)
    r1, c1 = min(grid_rows, lattice.row0 + lattice.rows), min(grid_cols, lattice.col0 + lattice.words * 64)
    out[:, r0:r1, c0:c1] = flags[:, r0 - lattice.row0:r1 - lattice.row0, c0 - lattice.col0:c1 - lattice.col0]
    return out
