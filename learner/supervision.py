"""The supervisor for training and evaluation: load a kernel file, or build one for the
map and cache it, and wrap it in `vehicle.supervisor.Supervisor`."""

from __future__ import annotations

from pathlib import Path

from shared.errors import InputError
from shared.track import Track


def load_supervisor(track: Track, kernel_path: str | Path | None = None, cache_dir: str | Path | None = None,
                    speed: float = 2.0):
    try:
        from vehicle.supervisor import Supervisor  # noqa: F401
    except ImportError:
        raise InputError("supervisor", "vehicle.supervisor is not available in this installation") from None
    raise InputError("supervisor", "kernel loading is not wired up yet")
