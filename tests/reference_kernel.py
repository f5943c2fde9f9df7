"""The recursion exactly as the paper states it, with nothing clever: dense arrays over
every (heading, steering, row, col) and repeated full sweeps

    K^{i+1} = {x in K^i | exists u: every checked point of f(x, u) in K^i}

until nothing changes.  Slow, obviously right; the tests hold the fast builder to it.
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


def reference_kernel(k0_dense: np.ndarray, table) -> np.ndarray:
    """k0_dense: bool [heading, row, col] (False off the track); table: a `Transitions`.
    Returns bool [heading * S + steering, row, col]."""
    H, S, M, C = table.shape
    k0 = np.repeat(k0_dense, S, axis=0)
    K = k0.copy()
    while True:
        new = np.zeros_like(K)
        for h in range(H):
            for s in range(S):
                plane = h * S + s
                for u in range(M):
                    if not table.valid[h, s, u]:
                        continue
                    ok = np.ones(K.shape[1:], dtype=bool)
                    for k in range(C):
                        target = int(table.heading[h, s, u, k]) * S + int(table.steer[h, s, u, k])
                        ok &= _shifted(K[target], int(table.d_row[h, s, u, k]), int(table.d_col[h, s, u, k]))
                    new[plane] |= ok
        new &= K
        if np.array_equal(new, K):
            return K
        K = new
