"""The greatest fixed point K = {x in K0 | exists u: every checked point of f(x, u) in K},
in time linear in states x modes, 64 states per machine word.

The state set lives in bitmaps (`kernels/lattice.py`); a word holds 64 neighbouring
cells of one (heading, steering) plane, the planes of a grid word side by side, and
`open_bits` tests all of them at once: the states that still have a mode whose checked
points are all alive (those between a racing kernel's decision points: clear of walls,
in K0, which never changes and so marks nothing).  Dropping the others is one step of the recursion for those 64
states.

One rule: a word is tested again only if a word it reads has lost states.  When a word
loses states, the words that read it are found through the translation-invariant reverse
table (per target plane: the source planes and offsets that read it) and marked.
- *Sweeps*, on both cores (numba `prange` over grid words), in place, alternately
  forwards and backwards (a state sees the deaths of states tested before it in the same
  pass; turning left and turning right depend on opposite neighbours): while whole layers
  die at once (the first passes kill over 1/FULL_PAYS of the live states each) every word
  is tested and nothing is marked; then one more full pass marks, and the next passes
  test only the marked words.  Threads may read a word another is changing; a stale read
  only delays a death (the reader is marked again), and dead states never come back, so
  the result is the same fixed point.
- A *worklist* of words once fewer than MIN_SWEEP words are marked: the same rule, one
  word at a time, until nothing is left.
A word changes at most 64 times and each change marks a fixed number of readers, so the
tests after the first sweep are bounded by a constant times states x modes; each later
sweep costs a scan of the words plus its marked words, and runs only while at least
MIN_SWEEP are marked.  So the whole is linear.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from kernels.lattice import Lattice, open_bits, popcount, spread_k0
from shared.jit import jit

FULL_PAYS = 5       # full passes (no marking) while a pass kills over 1/5 of the live states (measured)
MIN_SWEEP = 20000   # below this many marked words a worklist beats another parallel pass (measured)


@jit(inline="always")
def _mark_readers(bits, x, lost, planes, rev_start, rev_offset, rev_shift, marks):
    """Mark the live words that read word x, which lost the bits `lost`.  Returns how many
    were newly marked."""
    t = x % planes
    n = 0
    for e in range(rev_start[t], rev_start[t + 1]):
        y = x - rev_offset[e]
        s = rev_shift[e]
        # reader word y reads bits s.. of word x as its low part; the reader one grid word
        # before it (y - planes) reads bits ..s-1 as its high part
        if (lost >> np.uint64(s)) != 0 and marks[y] == 0 and bits[y] != 0:
            marks[y] = 1
            n += 1
        z = y - planes
        if s != 0 and (lost << np.uint64(64 - s)) != 0 and marks[z] == 0 and bits[z] != 0:
            marks[z] = 1
            n += 1
    return n


@jit(parallel=True)
def _sweep(bits, todo, marks, everything, mark, backward, hints, k0, active, offset, shift, valid, k0_offset,
           k0_shift, k0_count, k0_planes, rev_start, rev_offset, rev_shift):
    """Test in place every live word (`everything`) or those set in `todo` (clearing them);
    with `mark`, mark in `marks` the readers of words that lost states.  `backward` runs
    grid words and planes in reverse order.  Returns (dead states, newly marked words)."""
    planes = offset.shape[0]
    n = active.shape[0]
    deaths = 0
    marked = 0
    for b in prange(n):
        a = np.int64(b)
        if backward:
            a = n - 1 - a
        base = active[a] * planes
        for q in range(planes):
            p = np.int64(q)
            if backward:
                p = planes - 1 - p
            x = base + p
            if not everything:
                if todo[x] == 0:
                    continue
                todo[x] = 0
            live = bits[x]
            if live == 0:
                continue
            keep, hints[x] = open_bits(live, bits, p, base, offset, shift, valid, k0, k0_offset, k0_shift, k0_count,
                                       k0_planes, hints[x])
            if keep != live:
                bits[x] = keep
                deaths += popcount(live & ~keep)
                if mark:
                    marked += _mark_readers(bits, x, live & ~keep, planes, rev_start, rev_offset, rev_shift, marks)
    return deaths, marked


@jit
def _worklist(bits, seeds, marks, capacity, hints, k0, offset, shift, valid, k0_offset, k0_shift, k0_count,
              k0_planes, rev_start, rev_offset, rev_shift):
    """Test the words `seeds` (set in `marks`), and the readers of those that change, until
    none is left.  A word is queued once at a time and only while it has live states, so
    `capacity` (the number of live words at most) bounds the queue."""
    planes = offset.shape[0]
    stack = np.empty(capacity, dtype=np.int64)
    stack[:seeds.shape[0]] = seeds
    top = seeds.shape[0]
    while top > 0:
        top -= 1
        y = stack[top]
        marks[y] = 0
        live = bits[y]
        p = y % planes
        keep, hints[y] = open_bits(live, bits, p, y - p, offset, shift, valid, k0, k0_offset, k0_shift, k0_count,
                                   k0_planes, hints[y])
        if keep != live:
            bits[y] = keep
            lost = live & ~keep
            for e in range(rev_start[p], rev_start[p + 1]):
                z = y - rev_offset[e]
                s = rev_shift[e]
                if (lost >> np.uint64(s)) != 0 and marks[z] == 0 and bits[z] != 0:
                    marks[z] = 1
                    stack[top] = z
                    top += 1
                z -= planes
                if s != 0 and (lost << np.uint64(64 - s)) != 0 and marks[z] == 0 and bits[z] != 0:
                    marks[z] = 1
                    stack[top] = z
                    top += 1


@jit
def _plane_bits(k0, planes):
    """Set bits in each of the `planes` interleaved planes of k0."""
    out = np.zeros(planes, dtype=np.int64)
    for j in range(k0.shape[0] // planes):
        for r in range(planes):
            out[r] += popcount(k0[j * planes + r])
    return out


def k0_states(k0: np.ndarray, rows: np.ndarray, plane_words: int) -> int:
    """States in K0: each K0 plane's set bits times the planes that start from it."""
    planes = k0.size // plane_words
    return int((np.bincount(rows, minlength=planes) * _plane_bits(k0, planes)).sum())


def greatest_fixed_point(k0: np.ndarray, rows: np.ndarray, lattice: Lattice, on_sweep=None) -> np.ndarray:
    """The kernel as bitmaps (uint64 [grid word * planes + plane], `kernels/lattice.py`)
    from K0's (uint64 [grid word * K0 planes + K0 plane]; plane p starts from K0 plane
    rows[p], `kernels/footprint.py: k0_rows`).  `on_sweep(deaths)` after each sweep."""
    # zeroed pages are mapped when first touched: only the words near the track ever are
    bits = lattice.zeros(np.uint64)
    spread_k0(k0, rows, lattice.active, lattice.plane_words, bits)
    todo = lattice.zeros(np.uint8)
    marks = lattice.zeros(np.uint8)
    hints = lattice.zeros(np.uint8)      # per word, the mode that last kept its states
    arrays = (k0, lattice.active, *lattice.evaluation(), *lattice.predecessors())
    live = k0_states(k0, rows, lattice.plane_words)
    # full passes while whole layers die; then one full pass that marks; then marked passes
    everything, mark, backward = True, False, False
    while True:
        deaths, marked = _sweep(bits, todo, marks, everything, mark, backward, hints, *arrays)
        backward = not backward
        live -= int(deaths)
        if on_sweep is not None:
            on_sweep(int(deaths))
        if not mark:
            mark = deaths * FULL_PAYS <= live
            continue
        everything = False
        todo, marks = marks, todo          # the sweep left its `todo` all clear
        if marked < MIN_SWEEP:
            break
    seeds = np.flatnonzero(todo)
    _worklist(bits, seeds, todo, lattice.active.size * lattice.planes, hints, k0, *lattice.evaluation(),
              *lattice.predecessors())
    return bits
