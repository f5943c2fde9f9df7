"""The greatest fixed point K = {x in K0 | exists u: every checked point of f(x, u) in K},
in time linear in states x modes, 64 states per machine word.

The state set lives in bitmaps (`kernels/lattice.py`); a word holds 64 neighbouring
cells of one (heading, steering) plane, and `open_bits` tests all of them at once: the
states that still have a mode whose checked points are all alive.  Dropping the others
is one step of the recursion for those 64 states.

One rule: a word is tested again only if a word it reads has lost states.  When a word
loses states, the words that read it are found through the translation-invariant reverse
table (per target plane: the source planes and offsets that read it) and marked.
- *Sweeps*, on both cores (numba `prange` over planes), in place, alternately forwards and
  backwards (a state sees the deaths of states tested before it in the same pass; turning
  left and turning right depend on opposite neighbours): while whole layers die at once
  (the first passes kill over 1/FULL_PAYS of the live states each) every word is tested
  and nothing is marked; then one more full pass marks, and the next passes test only the
  marked words.  Threads may read a word another
  is changing; a stale read only delays a death (the reader is marked again), and dead
  states never come back, so the result is the same fixed point.
- A *worklist* of words once fewer than MIN_SWEEP words are marked: the same rule, one
  word at a time, until nothing is left.
A word changes at most 64 times and each change marks a fixed number of readers, so the
tests after the first sweep are bounded by a constant times states x modes; each later
sweep costs a scan of the words plus its marked words, and runs only while at least
MIN_SWEEP are marked.  So the whole is linear.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import prange

from kernels.lattice import Lattice, count_bits, open_bits, popcount

FULL_PAYS = 100     # full passes (no marking) while a pass kills over 1/100 of the live states
MIN_SWEEP = 20000   # below this many marked words a worklist beats another parallel pass (measured)


@numba.njit(cache=True, inline="always")
def _mark_readers(bits, x, lost, plane_words, rev_start, rev_plane, rev_offset, rev_shift, marks):
    """Mark the live words that read word x, which lost the bits `lost`.  Returns how many
    were newly marked."""
    t = x // plane_words
    j = x - t * plane_words
    n = 0
    for e in range(rev_start[t], rev_start[t + 1]):
        y = rev_plane[e] * plane_words + j - rev_offset[e]
        s = rev_shift[e]
        # reader word y reads bits s.. of word x as its low part; word y - 1 reads bits ..s-1
        if (lost >> np.uint64(s)) != 0 and marks[y] == 0 and bits[y] != 0:
            marks[y] = 1
            n += 1
        if s != 0 and (lost << np.uint64(64 - s)) != 0 and marks[y - 1] == 0 and bits[y - 1] != 0:
            marks[y - 1] = 1
            n += 1
    return n


@numba.njit(parallel=True, cache=True)
def _sweep(bits, todo, marks, everything, mark, backward, active, plane_words, offset, shift, valid,
           rev_start, rev_plane, rev_offset, rev_shift):
    """Test in place every word (`everything`) or those set in `todo`; with `mark`, mark in
    `marks` the readers of words that lost states.  `backward` runs planes and words in
    reverse order.  Returns the number of dead states."""
    planes = offset.shape[0]
    n = active.shape[0]
    deaths = np.zeros(planes, dtype=np.int64)
    for q in prange(planes):
        p = np.int64(q)
        if backward:
            p = planes - 1 - p
        base = p * plane_words
        for b in range(n):
            a = np.int64(b)
            if backward:
                a = n - 1 - a
            x = base + active[a]
            if not everything and todo[x] == 0:
                continue
            live = bits[x]
            if live == 0:
                continue
            keep = open_bits(live, bits, p, active[a], offset, shift, valid)
            if keep != live:
                bits[x] = keep
                deaths[p] += popcount(live & ~keep)
                if mark:
                    _mark_readers(bits, x, live & ~keep, plane_words, rev_start, rev_plane, rev_offset, rev_shift,
                                  marks)
    return deaths.sum()


@numba.njit(cache=True)
def _worklist(bits, seeds, marks, capacity, plane_words, offset, shift, valid, rev_start, rev_plane, rev_offset,
              rev_shift):
    """Test the words `seeds` (set in `marks`), and the readers of those that change, until
    none is left.  A word is queued once at a time and only while it has live states, so
    `capacity` (the number of words with track cells) bounds the queue."""
    stack = np.empty(capacity, dtype=np.int32)
    stack[:seeds.shape[0]] = seeds
    top = seeds.shape[0]
    while top > 0:
        top -= 1
        y = stack[top]
        marks[y] = 0
        live = bits[y]
        p = y // plane_words
        keep = open_bits(live, bits, p, y - p * plane_words, offset, shift, valid)
        if keep != live:
            bits[y] = keep
            t = y // plane_words
            j = y - t * plane_words
            lost = live & ~keep
            for e in range(rev_start[t], rev_start[t + 1]):
                z = rev_plane[e] * plane_words + j - rev_offset[e]
                s = rev_shift[e]
                if (lost >> np.uint64(s)) != 0 and marks[z] == 0 and bits[z] != 0:
                    marks[z] = 1
                    stack[top] = z
                    top += 1
                if s != 0 and (lost << np.uint64(64 - s)) != 0 and marks[z - 1] == 0 and bits[z - 1] != 0:
                    marks[z - 1] = 1
                    stack[top] = z - 1
                    top += 1


@numba.njit(parallel=True, cache=True)
def _spread(k0, bits, S, plane_words):
    """Every steering state of a heading starts from the heading's K0."""
    for p in prange(bits.shape[0] // plane_words):
        h = p // S
        bits[p * plane_words:(p + 1) * plane_words] = k0[h * plane_words:(h + 1) * plane_words]


def greatest_fixed_point(k0: np.ndarray, lattice: Lattice, on_sweep=None) -> np.ndarray:
    """The kernel as bitmaps (uint64 [plane * plane_words]) from K0's (uint64 [heading *
    plane_words], the same for every steering state).  `on_sweep(deaths)` after each sweep."""
    headings = k0.shape[0] // lattice.plane_words
    S = lattice.planes // headings
    bits = np.empty(lattice.planes * lattice.plane_words, dtype=np.uint64)
    _spread(k0, bits, S, lattice.plane_words)
    todo = np.zeros(bits.shape[0], dtype=np.uint8)
    marks = np.zeros(bits.shape[0], dtype=np.uint8)
    arrays = (lattice.active, lattice.plane_words, *lattice.evaluation(), *lattice.predecessors())
    live = count_bits(k0) * S
    # full passes while whole layers die; then one full pass that marks; then marked passes
    everything, mark, backward = True, False, False
    while True:
        deaths = int(_sweep(bits, todo, marks, everything, mark, backward, *arrays))
        backward = not backward
        live -= deaths
        if on_sweep is not None:
            on_sweep(deaths)
        if not mark:
            mark = deaths * FULL_PAYS <= live
            continue
        everything = False
        todo, marks = marks, todo
        marks[:] = 0
        seeds = np.flatnonzero(todo)
        if seeds.size < MIN_SWEEP:
            break
    _worklist(bits, seeds.astype(np.int32), todo, lattice.active.size * lattice.planes, lattice.plane_words,
              *lattice.evaluation(), *lattice.predecessors())
    return bits
