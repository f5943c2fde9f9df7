"""How the project compiles its numeric code (the model, the kernel, the supervisor, the
ray casting): numba's `njit`, cached on disk, with numpy's error model.

Under numba's default (Python's) error model every division first tests its divisor for
zero, to raise ZeroDivisionError; numpy's gives inf or nan instead (an integer division:
0), as numpy does.  The results are bit for bit the same wherever no divisor is zero
(the code never divides by one: low speeds take the kinematic model, parameters that
would are refused where they are read), and the model step is a third faster without
the tests.

numba's own cache knows only the file a function is written in: a supervisor compiled
before the vehicle model changed would go on inlining the old model.  So the cache is
kept per version of the compiled code: a folder named by a digest of every source file
under `shared/`, `kernels/`, `vehicle/` and `benchmarks/` (taken once, at the first
compiled function), in ~/.cache/viable/numba (or $NUMBA_CACHE_DIR/viable).  Version
folders that no process has opened for a day are removed, beyond the newest eight.
Where there is no such folder to write (no home, a read-only one), the code is compiled
at each start instead, never cached where a stale copy could be picked up.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import shutil
import time
from pathlib import Path

import numba

COMPILED_PACKAGES = ("shared", "kernels", "vehicle", "benchmarks")
_KEPT_VERSIONS = 8
_IN_USE_S = 24 * 3600          # a version folder opened this recently is never removed
_VERSION = re.compile(r"[0-9a-f]{16}")


def source_digest(root: Path) -> str:
    """A digest of the compiled packages' sources under `root` (paths and contents; a file
    that cannot be read, such as an editor's lock link, is left out)."""
    digest = hashlib.sha256()
    for package in COMPILED_PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            try:
                data = path.read_bytes()
            except OSError:
                continue
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + data + b"\0")
    return digest.hexdigest()[:16]


def _prune(base: Path, here: Path) -> None:
    """Remove old version folders under `base` (only digest-named ones: never anything else)."""
    now = time.time()
    old = sorted((p for p in base.iterdir() if p != here and p.is_dir() and _VERSION.fullmatch(p.name)),
                 key=lambda p: p.stat().st_mtime, reverse=True)
    for stale in old[_KEPT_VERSIONS - 1:]:
        if now - stale.stat().st_mtime > _IN_USE_S:
            shutil.rmtree(stale, ignore_errors=True)


@functools.cache
def cache_dir() -> str | None:
    """This version's cache folder, created on first use; None where none can be written
    (then nothing is cached)."""
    try:
        user = os.environ.get("NUMBA_CACHE_DIR")
        base = Path(user) / "viable" if user else Path.home() / ".cache" / "viable" / "numba"
        here = base / source_digest(Path(__file__).resolve().parents[1])
        here.mkdir(parents=True, exist_ok=True)
        if not os.access(here, os.W_OK):
            return None
        os.utime(here)                       # (in use: see `_prune`)
        _prune(base, here)
    except (OSError, RuntimeError):          # (RuntimeError: no home directory to be found)
        return None
    return str(here)


def jit(fn=None, **options):
    """`numba.njit(cache=True, error_model="numpy", **options)`, bare (`@jit`) or with
    options (`@jit(parallel=True)`), cached in `cache_dir()`."""
    options = {"cache": True, "error_model": "numpy", **options}

    def compile_(f):
        folder = cache_dir() if options["cache"] and not numba.config.DISABLE_JIT else None
        if folder is None:
            return numba.njit(f, **{**options, "cache": False})
        saved = numba.config.CACHE_DIR          # numba picks a function's cache folder here, once
        numba.config.CACHE_DIR = folder
        try:
            return numba.njit(f, **options)
        finally:
            numba.config.CACHE_DIR = saved

    return compile_ if fn is None else compile_(fn)


def direct(dispatcher, args, constant=()):
    """`dispatcher`'s compiled function for the types of `args`, to call without numba's
    dispatch (which types every argument at every call: a microsecond for thirty of
    them).  Only for arguments whose types never change between calls.  The arguments
    at the indices in `constant` (ints and bools) are compiled in as the values given:
    the loops they bound and the branches they choose are fixed at compile time, and a
    later call's values for them are not read (give the same ones every time)."""
    if not hasattr(dispatcher, "compile"):          # NUMBA_DISABLE_JIT=1: a plain function
        return dispatcher
    return dispatcher.compile(tuple(numba.types.literal(a) if i in constant else dispatcher.typeof_pyval(a)
                                    for i, a in enumerate(args)))
