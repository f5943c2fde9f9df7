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
        path = track_yaml(maps_dir, name)
        if path is not None:
            tracks[name] = load_track(path)
    return tracks


def track_yaml(maps_dir: str | Path, name: str) -> Path | None:
    """A track's map YAML in maps_dir: `<name>/<name>.yaml`, or the f1tenth_racetracks
    layout's `<name>/<name>_map.yaml`; None when it is not there."""
    for path in (Path(maps_dir) / name / f"{name}.yaml", Path(maps_dir) / name / f"{name}_map.yaml"):
        if path.is_file():
            return path
    return None
