"""The supervisor for training and evaluation: a kernel file, or one built for the map
and cached, wrapped in `vehicle.supervisor.Supervisor`.

Built kernels are cached by the map's content (occupancy grid and centerline) and the
kernel parameters, under $VIABLE_CACHE (default ~/.cache/viable/kernels), so a second
run on the same map starts at once.  Kernels are never written into the repository.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from shared.errors import InputError
from shared.track import Track


def cache_dir() -> Path:
    return Path(os.environ.get("VIABLE_CACHE", Path.home() / ".cache" / "viable")) / "kernels"


def _track_digest(track: Track) -> str:
    h = hashlib.sha256()
    h.update(track.free.tobytes())
    h.update(repr((track.free.shape, track.resolution, tuple(track.origin))).encode())
    h.update(track.centerline.tobytes())
    return h.hexdigest()[:16]


def kernel_for(track: Track, kernel_path: str | Path | None = None, speed: float = 2.0,
               cache: str | Path | None = None, on_stage=None):
    """Load `kernel_path` (checked against the track), or the cached kernel for this map
    and speed, building and caching it on first use."""
    from kernels.build import build_kernel
    from kernels.file import load_kernel, save_kernel
    from kernels.params import KernelParams

    if kernel_path is not None:
        return load_kernel(kernel_path, track)
    params = KernelParams(speed=speed)
    key = hashlib.sha256(json.dumps(params.to_dict() if hasattr(params, "to_dict") else repr(params),
                                    sort_keys=True, default=str).encode()).hexdigest()[:12]
    folder = Path(cache) if cache is not None else cache_dir()
    path = folder / f"{track.name}-{_track_digest(track)}-{key}.kernel"
    if path.is_file():
        try:
            return load_kernel(path, track)
        except InputError:          # a stale cache entry (another format or build): build anew
            path.unlink(missing_ok=True)
    kernel = build_kernel(track, params, on_stage=on_stage)
    folder.mkdir(parents=True, exist_ok=True)
    save_kernel(kernel, path)           # atomic: a concurrent builder's file is whole too
    return kernel


def load_supervisor(track: Track, kernel_path: str | Path | None = None, speed: float = 2.0,
                    cache: str | Path | None = None):
    """A `vehicle.supervisor.Supervisor` for the track."""
    from vehicle.supervisor import Supervisor

    return Supervisor(kernel_for(track, kernel_path, speed, cache), track)
