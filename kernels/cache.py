"""The kernel for a map: a kernel file checked against it, or one built for it and cached.

Built kernels are cached by the map's content (occupancy grid and centerline), the
kernel parameters and the vehicle model's revision, under $VIABLE_CACHE (default
~/.cache/viable/kernels), so a second run on the same map starts at once.  Kernels are never written into the repository.
A cache that cannot be written (a full or read-only disk) costs only the next run's
build: the kernel just built is used all the same, with one line on stderr saying so.
The car's commands (a simulated car without a kernel file) and the learner's use it
alike; `vehicle.supervisor.supervisor_for` wraps it in the supervisor.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

from shared.errors import InputError
from shared.track import Track
from shared.vehicle_model import MODEL_REVISION


def cache_dir() -> Path:
    return Path(os.environ.get("VIABLE_CACHE", Path.home() / ".cache" / "viable")) / "kernels"


def _track_digest(track: Track) -> str:
    h = hashlib.sha256()
    h.update(track.free.tobytes())
    h.update(repr((track.free.shape, track.resolution, tuple(track.origin))).encode())
    h.update(track.centerline.tobytes())
    return h.hexdigest()[:16]


def kernel_for(track: Track, kernel_path: str | Path | None = None, speed: float = 2.0,
               cache: str | Path | None = None, on_stage=None, race: bool = False):
    """Load `kernel_path` (checked against the track), or the cached kernel for this map
    and speed (`race`: the default racing kernel), building and caching it on first use; a
    built kernel with no safe start state is refused (InputError naming --speed), not
    cached.  With `race`, a kernel file must be a racing one."""
    from kernels.build import build_kernel
    from kernels.file import load_kernel, save_kernel
    from kernels.params import KernelParams
    from kernels.check import check_start

    if kernel_path is not None:
        kernel = load_kernel(kernel_path, track)
        if race and not kernel.params.racing:
            raise InputError(kernel_path, "a fixed-speed kernel; racing needs a racing one (viable kernel build "
                                          "--race)")
        return kernel
    params = KernelParams.race() if race else KernelParams(speed=speed)
    key = hashlib.sha256(json.dumps({"params": params.to_dict(), "model": MODEL_REVISION},
                                    sort_keys=True, default=str).encode()).hexdigest()[:12]
    folder = Path(cache) if cache is not None else cache_dir()
    path = folder / f"{track.name}-{_track_digest(track)}-{key}.kernel"
    kernel = None
    if path.is_file():
        try:
            kernel = load_kernel(path, track)
        except InputError:          # a stale cache entry (another format or build): build anew
            path.unlink(missing_ok=True)
    if kernel is None:
        kernel = build_kernel(track, params, on_stage=on_stage)
        check_start(kernel, track, "--speed", "lower --speed")      # an unusable kernel is not cached
        try:
            folder.mkdir(parents=True, exist_ok=True)
            save_kernel(kernel, path)           # atomic: a concurrent builder's file is whole too
        except (OSError, InputError) as e:      # (save_kernel's InputError: the write failed)
            why = e.problem if isinstance(e, InputError) else (e.strerror or str(e))
            print(f"viable: the kernel is not cached ({why}): {path}; it is built again next time",
                  file=sys.stderr)
    check_start(kernel, track, "--speed", "lower --speed")
    return kernel
