"""`viable kernel check`: an exhaustive verification of a kernel file against its map.

- cells and table: the track cells and the transition table are rebuilt from the map and
  the shared vehicle model and compared with the file's;
- inside K0: every safe state's footprint is clear;
- closed: every safe state has a mode whose checked points are all safe;
- maximal: no removed state of K0 has a mode whose checked points are all safe (the
  kernel cannot grow by one state);
- greatest: closed and maximal do not rule out removed states that would keep each other
  alive, so the fixed point is rebuilt from K0 and compared with the file, state for state.
All of them test every state (64 at a time).  `check_start` is the cheap check every
supervisor makes: that a car can start under the kernel at all.
"""

from __future__ import annotations

import time

import numpy as np
from numba import prange

from kernels.fixed_point import greatest_fixed_point, k0_states
from kernels.footprint import k0_rows, safe_footprints
from kernels.grid import cell_grid, popcount
from kernels.kernel import Kernel
from kernels.lattice import Lattice, open_bits, scatter_states
from kernels.transitions import substate_map, transition_table
from shared.errors import InputError
from shared.jit import jit
from shared.track import Track


@jit(parallel=True)
def _tally(safe, k0, rows, active, offset, shift, valid, k0_offset, k0_shift, k0_count, k0_planes):
    """Over all words: (safe states with no safe mode, removed states of K0 with a safe
    mode, safe states outside K0).  Plane p's K0 is K0 plane rows[p] (`spread_k0`)."""
    planes = offset.shape[0]
    unsafe, addable, outside = 0, 0, 0
    for a in prange(active.shape[0]):
        j = active[a]
        base = j * planes
        for p in range(planes):
            live, free = safe[base + p], k0[j * k0_planes + rows[p]]
            if live != 0:
                unsafe += popcount(live & ~open_bits(live, safe, p, base, offset, shift, valid, k0, k0_offset, k0_shift,
                                                     k0_count, k0_planes)[0])
                outside += popcount(live & ~free)
            removed = free & ~live
            if removed != 0:
                addable += popcount(open_bits(removed, safe, p, base, offset, shift, valid, k0, k0_offset, k0_shift,
                                              k0_count, k0_planes)[0])
    return unsafe, addable, outside


@jit(parallel=True)
def _differ(a, b):
    n = a.shape[0]
    chunks = 64
    out = np.zeros(chunks, dtype=np.int64)
    step = (n + chunks - 1) // chunks
    for c in prange(chunks):
        for i in range(c * step, min(n, (c + 1) * step)):
            out[c] += popcount(a[i] ^ b[i])
    return out.sum()


def check_kernel(kernel: Kernel, track: Track) -> dict:
    """Verify `kernel` against `track` (already matched by digest); returns the findings."""
    start = time.perf_counter()
    p = kernel.params
    grid = cell_grid(track, p.cell)
    cells_match = (grid.rows, grid.cols) == (kernel.rows, kernel.cols) and np.array_equal(grid.track,
                                                                                          kernel.track_mask())
    table = transition_table(p, kernel.vehicle)
    table_matches = table.equal(kernel.table) and np.array_equal(substate_map(p, kernel.vehicle), kernel.substates)
    result = {"states": kernel.n_states, "safe_states": kernel.safe_states, "cells_match": bool(cells_match),
              "table_matches_model": bool(table_matches)}
    if not cells_match:
        return {**result, "closed": False, "maximal": False, "greatest": False, "inside_k0": False,
                "seconds": round(time.perf_counter() - start, 3)}
    rows = k0_rows(kernel.substates, p.headings)
    lattice = Lattice.of(grid, kernel.table, p, rows)
    k0 = safe_footprints(grid, p, kernel.vehicle, lattice, table.transient).ravel()
    safe = lattice.zeros(np.uint64)
    packed = np.zeros(kernel.n_states // 64 + 2, dtype=np.uint64)
    packed.view(np.uint8)[:kernel.safe.size] = kernel.safe
    scatter_states(packed, lattice.track, lattice.active, lattice.planes, kernel.n_cells, safe)
    closure_violations, could_be_added, safe_outside_k0 = (int(v) for v in _tally(
        safe, k0, rows, lattice.active, *lattice.evaluation()))
    differ = int(_differ(greatest_fixed_point(k0, rows, lattice), safe))
    return {**result, "closed": closure_violations == 0, "maximal": could_be_added == 0, "greatest": differ == 0,
            "inside_k0": safe_outside_k0 == 0, "k0_states": k0_states(k0, rows, lattice.plane_words),
            "closure_violations": closure_violations, "removed_with_a_safe_mode": could_be_added,
            "states_differing_from_the_fixed_point": differ, "safe_outside_k0": safe_outside_k0,
            "seconds": round(time.perf_counter() - start, 3)}


def check_start(kernel: Kernel, track: Track, where: str, fix: str = "lower --speed or --margin") -> None:
    """Refuse (InputError at `where`, suggesting `fix`) a kernel a car cannot start
    under: the track's start pose, steering 0, must be a safe state, or the supervisor
    could only declare emergencies from the first step (an empty kernel: always)."""
    x, y, yaw = track.start_pose()
    if kernel.contains(x, y, yaw, 0.0):
        return
    safe = kernel.safe_states
    share = f"{100 * safe / kernel.n_states:.1f} % of track states are viable, not the start" if safe \
        else "0 % of track states are viable"
    speeds = "/".join(f"{v:g}" for v in kernel.params.speed_levels())
    raise InputError(where, f"the kernel built for {speeds} m/s has no safe start state on "
                            f"{track.name} ({share}): {fix}")
