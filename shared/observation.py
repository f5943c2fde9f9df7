"""The agent's observation, built the same way from a simulated or a real scan.

Beams are chosen by angle, not by index, so a scanner with another beam count or field
of view gives the agent the same view: 20 beams evenly over 4.7 rad, each range divided
by 10 m and clipped to [0, 1].
"""

from __future__ import annotations

import numpy as np

OBS_BEAMS = 20
OBS_FOV = 4.7
OBS_SCALE = 10.0  # m


def beam_indices(angle_min: float, angle_increment: float, n_ranges: int,
                 beams: int = OBS_BEAMS, fov: float = OBS_FOV) -> np.ndarray:
    """Indices of the scan beams nearest to `beams` angles evenly spread over `fov`."""
    if n_ranges < 1 or not angle_increment:
        raise ValueError("a scan needs at least one beam and a non-zero angle increment")
    wanted = np.linspace(-fov / 2, fov / 2, beams)
    idx = np.rint((wanted - angle_min) / angle_increment).astype(np.int64)
    return np.clip(idx, 0, n_ranges - 1)


def observe(ranges: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """The float32 observation; NaN, inf and non-positive ranges read as 'nothing seen'."""
    r = ranges[indices].astype(np.float32)
    r[~np.isfinite(r) | (r <= 0)] = OBS_SCALE
    return np.clip(r / OBS_SCALE, 0.0, 1.0)
