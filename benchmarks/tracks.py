"""The tracks the benchmarks run on: the built-in track and the public paper maps."""

from __future__ import annotations

from pathlib import Path

from shared.builtin_track import builtin_track
from shared.track import Track, load_track

PAPER_MAPS = ("f1_aut", "f1_esp", "f1_gbr", "f1_mco")
MAPS_DIR = Path(__file__).resolve().parents[2] / "shared" / "maps"


def benchmark_tracks(maps_dir: str | Path = MAPS_DIR, names=PAPER_MAPS, builtin: bool = True) -> dict[str, Track]:
    """{name: Track}: the built-in track (if asked) and those of `names` present in maps_dir."""
    tracks = {"builtin": builtin_track()} if builtin else {}
    for name in names:
        path = Path(maps_dir) / name / f"{name}.yaml"
        if path.is_file():
            tracks[name] = load_track(path)
    return tracks
