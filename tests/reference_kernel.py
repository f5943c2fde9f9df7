"""The recursion exactly as the paper states it, with nothing clever: dense arrays over
every (heading, state within the heading, row, col) and repeated full sweeps

    K^{i+1} = {x in K^i | exists u: every checked point of f(x, u) in K^i}

until nothing changes.  Slow, obviously right; the tests hold the fast builder to it.
A racing kernel's checked points between its decision points need only be in K0, and of
those only the ones that keep the points read at most `spacing` cells apart (the rule of
`kernels/lattice.py`, written out plainly here).
"""

from __future__ import annotations

import numpy as np


def _shifted(a: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """out[r, c] = a[r + dr, c + dc], False where that falls off the grid."""
    out = np.zeros_like(a)
    rows, cols = a.shape
    r0, r1 = max(0, -dr), min(rows, rows - dr)
    c0, c1 = max(0, -dc), min(cols, cols - dc)
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = a[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
    return out


def _read(kernel_checks, points, spacing):
    """Which checked points are read: every kernel check, and the K0 checks the spacing rule keeps."""
    read, last = [], (0, 0)
    for k, in_k in enumerate(kernel_checks):
        nxt = points[k + 1] if k + 1 < len(points) else None
        if in_k or nxt is None or (nxt[0] - last[0]) ** 2 + (nxt[1] - last[1]) ** 2 > spacing ** 2:
            read.append(k)
            last = points[k]
    return read


def reference_kernel(k0_dense: np.ndarray, table, k0_of_plane=None, kernel_checks=None,
                     spacing: float = 0.0) -> np.ndarray:
    """k0_dense: bool [K0 row, row, col] (False off the track); table: a `Transitions`;
    k0_of_plane[plane]: the K0 row of a plane (default: its heading); kernel_checks: bool
    [check], the checked points that must be kernel states (default: all; the others are
    checked against K0).  Returns bool [heading * S + state, row, col]."""
    H, S, M, C = table.shape
    planes = np.arange(H * S)
    rows = planes // S if k0_of_plane is None else np.asarray(k0_of_plane)
    in_k = np.ones(C, dtype=bool) if kernel_checks is None else np.asarray(kernel_checks)
    k0 = k0_dense[rows]
    K = k0.copy()
    while True:
        new = np.zeros_like(K)
        for h in range(H):
            for s in range(S):
                plane = h * S + s
                for u in range(M):
                    if not table.valid[h, s, u]:
                        continue
                    cells = [(int(table.d_row[h, s, u, k]), int(table.d_col[h, s, u, k])) for k in range(C)]
                    ok = np.ones(K.shape[1:], dtype=bool)
                    for k in _read(in_k, cells, spacing):
                        target = int(table.heading[h, s, u, k]) * S + int(table.steer[h, s, u, k])
                        ok &= _shifted(K[target] if in_k[k] else k0[target], *cells[k])
                    new[plane] |= ok
        new &= K
        if np.array_equal(new, K):
            return K
        K = new
