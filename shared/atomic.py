"""Crash-safe files: every file viable writes goes through `write_atomic`.

    write_atomic(path, data)              # bytes
    write_atomic(path, lambda f: ...)     # or a function that writes into the open file
    write_json(path, obj)

The data goes to a temporary file beside the target (same directory, so the rename
stays on one file system), is flushed and fsync'd, renamed over the target, and the
directory is fsync'd so the rename itself is durable.  A crash or power cut at any
moment leaves either the old file or the new one, never a torn mix; once the call
returns, the new file survives a power cut.  Temporary names end in `.tmp` (and carry
the process id and a random tag, so two writers never share one); a crash can leave
one behind, which readers ignore and owners of a directory may delete.

This is the write side; each format verifies itself on load (a checksum, a size or a
full decode), so a file damaged after it was written is refused, never half-used.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import BinaryIO, Callable

TMP_SUFFIX = ".tmp"


def temporary_path(path: Path) -> Path:
    """A fresh temporary name beside `path`."""
    return path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}")


def fsync_dir(directory: str | Path) -> None:
    """Make renames and deletions in `directory` durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | Path, data: bytes | bytearray | memoryview | Callable[[BinaryIO], None]) -> None:
    """Replace `path` with `data` (bytes, or a function given the open binary file):
    write a temporary file, fsync it, rename it over `path`, fsync the directory.
    On any error the temporary file is removed and the old `path` is untouched."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.errno is None:
            raise
        # the same error (a full disk is still ENOSPC), naming the file meant, not the temporary one
        raise OSError(e.errno, e.strerror, str(path)) from e
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def replace_atomic(source: str | Path, target: str | Path) -> None:
    """Rename `source` over `target` and make the rename durable."""
    os.replace(source, target)
    fsync_dir(Path(target).parent)


def write_json(path: str | Path, obj, **dumps) -> None:
    """`obj` as indented JSON (plus a newline), atomically."""
    dumps = {"indent": 2, "default": float, **dumps}
    write_atomic(path, (json.dumps(obj, **dumps) + "\n").encode())
