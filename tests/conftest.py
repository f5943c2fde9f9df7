"""Shared fixtures: the public F1Tenth maps (read from ../shared/maps, never copied) and
small synthetic tracks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kernels.params import KernelParams
from shared.track import Track

MAPS_DIR = Path(__file__).resolve().parents[2] / "shared" / "maps"
PAPER_MAPS = ("f1_aut", "f1_esp", "f1_gbr", "f1_mco")
ALL_MAPS = ("f1_aut", "f1_aut_wide", "f1_esp", "f1_gbr", "f1_mco", "porto", "example_map")


def map_yaml(name: str) -> Path:
    path = MAPS_DIR / name / f"{name}.yaml"
    if not path.is_file():
        pytest.skip(f"public map {name} not available at {MAPS_DIR}")
    return path


def ring_track(outer: float = 6.0, inner: float = 4.2, resolution: float = 0.05) -> Track:
    """A circular corridor centred on the origin (width outer - inner), counter-clockwise."""
    half = outer + 0.5
    n = int(round(2 * half / resolution))
    centres = (np.arange(n) + 0.5) * resolution - half
    xx, yy = np.meshgrid(centres, centres)
    r = np.hypot(xx, yy)
    free = (r < outer) & (r > inner)
    radius = 0.5 * (outer + inner)
    a = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    center = np.column_stack([radius * np.cos(a - np.pi / 2), radius * np.sin(a - np.pi / 2)])
    widths = np.full((len(a), 2), 0.5 * (outer - inner))
    return Track("ring", free, resolution, (-half, -half, 0.0), center, widths)


# small and quick: two levels on a coarse grid (the default racing kernel has five, 17 modes)
SMALL_RACE = KernelParams.race(cells_per_m=20, headings=32, modes=5, speeds=(2.0, 3.5))


def race_ring() -> Track:
    """A small ring whose raceline is its centerline at 3 m/s (racing supervisor tests)."""
    ring = ring_track(3.0, 1.6)
    return Track("ring-race", ring.free, ring.resolution, ring.origin, ring.centerline, ring.widths,
                 raceline=ring.centerline, raceline_speed=np.full(len(ring.centerline), 3.0))


# A scenario test decorated with this runs twice over: `bars` False in the default suite,
# asserting behaviour with room for a loaded machine (a busy laptop's `python -m pytest`
# must pass); `bars` True under the `realtime` marker, asserting the real-time bars too
# (`python -m pytest -m realtime`, a step of its own in .ci/run, on a quiet machine).
realtime_bars = pytest.mark.parametrize("bars", [pytest.param(False, id="behaviour"),
                                                 pytest.param(True, id="bars", marks=pytest.mark.realtime)])
# The same for a scenario of half a minute or more (a 15 s pause, a kill and restart, a
# cut link): its behaviour run is `slow` (`python -m pytest -m slow`), so the default
# suite stays a few minutes; .ci/run still runs the scenario, once, with its bars.
realtime_bars_long = pytest.mark.parametrize("bars", [
    pytest.param(False, id="behaviour", marks=pytest.mark.slow),
    pytest.param(True, id="bars", marks=pytest.mark.realtime)])


@pytest.fixture
def ring() -> Track:
    return ring_track()
