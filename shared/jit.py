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
under `shared/`, `kernels/` and `vehicle/` ($NUMBA_CACHE_DIR, default
~/.cache/viable/numba; the newest few versions are kept).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
from pathlib import Path

import numba

COMPILED_PACKAGES = ("shared", "kernels", "vehicle")
_KEPT_VERSIONS = 4


def source_digest(root: Path) -> str:
    """A digest of the compiled packages' sources under `root` (paths and contents)."""
    digest = hashlib.sha256()
    for package in COMPILED_PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


@functools.cache
def cache_dir() -> str:
    """This version's cache folder (created, and the versions before the newest few
    removed, on first use)."""
    base = Path(os.environ.get("NUMBA_CACHE_DIR") or Path.home() / ".cache" / "viable" / "numba")
    here = base / source_digest(Path(__file__).resolve().parents[1])
    try:
        here.mkdir(parents=True, exist_ok=True)
        os.utime(here)                       # (the newest in use, for the pruning below)
        old = sorted((p for p in base.iterdir() if p.is_dir() and p != here), key=lambda p: p.stat().st_mtime)
        for stale in old[:max(0, len(old) - (_KEPT_VERSIONS - 1))]:
            shutil.rmtree(stale, ignore_errors=True)
    except OSError:
        pass                                 # not writable: numba falls back to its own places
    return str(here)


def jit(fn=None, **options):
    """`numba.njit(cache=True, error_model="numpy", **options)`, bare (`@jit`) or with
    options (`@jit(parallel=True)`), cached in `cache_dir()`."""
    options = {"cache": True, "error_model": "numpy", **options}

    def compile_(f):
        saved = numba.config.CACHE_DIR           # numba picks a function's cache folder here, once
        numba.config.CACHE_DIR = cache_dir() if options["cache"] else saved
        try:
            return numba.njit(f, **options)
        finally:
            numba.config.CACHE_DIR = saved

    return compile_ if fn is None else compile_(fn)


def direct(dispatcher, args):
    """`dispatcher`'s compiled function for the types of `args`, to call without numba's
    dispatch (which types every argument at every call: a microsecond for thirty of
    them).  Only for arguments whose types never change between calls."""
    if not hasattr(dispatcher, "compile"):          # NUMBA_DISABLE_JIT=1: a plain function
        return dispatcher
    return dispatcher.compile(tuple(map(dispatcher.typeof_pyval, args)))
