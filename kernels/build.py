"""Build a viability kernel for a track: cells, transitions, K0, the fixed point, packing."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from kernels.fixed_point import greatest_fixed_point, k0_states
from kernels.footprint import k0_rows, safe_footprints
from kernels.grid import cell_grid, pack_mask
from kernels.lattice import Lattice, gather_states
from kernels.kernel import Kernel, MapInfo, track_sections
from kernels.params import KernelParams
from kernels.transitions import substate_map, transition_table
from shared.errors import InputError
from shared.track import Track
from shared.vehicle_model import VehicleParams

STAGES = ("cells", "transitions", "footprints", "fixed point")
MAX_BYTES = 8 << 30       # the build's working memory (`Lattice.working_bytes`): beyond it, fewer cells or headings


def build_kernel(track: Track, params: KernelParams = KernelParams(), vehicle: VehicleParams = VehicleParams(),
                 on_stage: Callable[[str], None] | None = None) -> Kernel:
    """The greatest viable set of `track` under `params`; `on_stage(name)` is called as
    each of STAGES begins."""
    stage = on_stage or (lambda name: None)
    start = time.perf_counter()
    stage("cells")
    grid = cell_grid(track, params.cell)
    n_cells = grid.n_cells
    if n_cells == 0:
        raise InputError(track.name, "no track cell: the free space is narrower than a cell")
    stage("transitions")
    spacing = params.check_spacing
    if params.racing and spacing >= vehicle.length:
        raise InputError(track.name, f"checked points {spacing:.2f} m apart at {params.top_speed:g} m/s, not closer "
                                     f"than the car's {vehicle.length:g} m length: a transition could jump a "
                                     "wall; raise --checks")
    table = transition_table(params, vehicle)
    substates = substate_map(params, vehicle)
    rows = k0_rows(substates, params.headings)
    lattice = Lattice.of(grid, table, params, rows)
    working = lattice.working_bytes()
    if working > MAX_BYTES:
        raise InputError(track.name, f"would need {working / 2**30:.1f} GiB; lower --cells-per-m or --headings")
    stage("footprints")
    k0 = safe_footprints(grid, params, vehicle, lattice, table.transient).ravel()
    stage("fixed point")
    sweeps: list[int] = []
    bits = greatest_fixed_point(k0, rows, lattice, on_sweep=sweeps.append)
    words, rank = pack_mask(grid.track)
    build = {"k0_states": k0_states(k0, rows, lattice.plane_words),
             "sweeps": len(sweeps), "seconds": round(time.perf_counter() - start, 4)}
    if params.racing:
        build["transient_margin_m"] = [round(float(m), 6) for m in table.transient]
    return Kernel(params=params, vehicle=vehicle, map=MapInfo.of(track), rows=grid.rows, cols=grid.cols,
                  n_cells=n_cells, mask_words=words, rank=rank, safe=pack_states(bits, lattice, n_cells),
                  table=table, build=build, track_data=track_sections(track),
                  substates=substates)


def pack_states(bits: np.ndarray, lattice: Lattice, n_cells: int) -> np.ndarray:
    """Bitmaps -> the file's packed bits (uint8, little-endian, state plane * n_cells + cell)."""
    n_states = lattice.planes * n_cells
    out = np.zeros(n_states // 64 + 2, dtype=np.uint64)
    gather_states(bits, lattice.track, lattice.active, lattice.planes, n_cells, out)
    return out.view(np.uint8)[:-(-n_states // 8)]
