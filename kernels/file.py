"""The kernel file: self-describing, checksummed, loaded in milliseconds.

Layout (little-endian):

    8 bytes   magic b"VKERNEL\\n"
    4 bytes   format version (uint32)
    4 bytes   header length N (uint32)
    32 bytes  sha256 of the header
    N bytes   header: UTF-8 JSON with every parameter, the map's digests, the grid, the
              counts and, per binary section, its offset, dtype, shape and sha256
    sections  raw arrays, each at a 64-byte aligned offset

Sections: the packed track-cell mask and its rank directory, the packed safe bits
(plane-major), and the transition table; since version 2 also the track it was built on
(the packed free cells, the reference path and the raceline: well under 1 % of the file),
so `viable kernel check` needs no map files.  Version 3 is a racing kernel's (speed levels
in the state): version 2's sections, the (speed, steering) pairs a state can hold
(`substates`) and the raceline's speed profile; fixed-speed kernels are still written as
version 2, byte for byte as before.  Version 1 files still load.  Every field and section
is checked on load; anything off gives one `InputError` naming the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from kernels.kernel import Kernel, MapInfo
from kernels.params import KernelParams
from kernels.transitions import Transitions
from shared.atomic import write_atomic
from shared.errors import InputError
from shared.vehicle_model import VehicleParams

MAGIC = b"VKERNEL\n"
FORMAT_VERSION = 2
RACE_FORMAT_VERSION = 3
READS_VERSIONS = (1, 2, 3)      # version 1: no track sections, no grid digest; 3: a racing kernel
_PREAMBLE = struct.Struct("<8sII32s")
_ALIGN = 64
_MAX_HEADER = 1 << 20

_SECTIONS = {
    # name: (dtype, where it lives)
    "mask_words": "<u8", "rank": "<i8", "safe": "u1",
    "d_row": "<i2", "d_col": "<i2", "heading": "<i2", "steer": "<i2", "valid": "u1",
}
_TRACK_SECTIONS = {"track_free": "u1", "track_centerline": "<f8", "track_widths": "<f8", "track_raceline": "<f8"}
_RACE_SECTIONS = {"substates": "<i8", "track_raceline_speed": "<f8"}


def _sections(kernel: Kernel) -> dict[str, np.ndarray]:
    t = kernel.table
    out = {"mask_words": kernel.mask_words, "rank": kernel.rank, "safe": kernel.safe,
           "d_row": t.d_row, "d_col": t.d_col, "heading": t.heading, "steer": t.steer,
           "valid": t.valid.astype(np.uint8)}
    track = dict(kernel.track_data or {})
    speed = track.pop("track_raceline_speed", None)
    out.update(track)
    if kernel.params.racing:
        out["substates"] = kernel.substates
        out["track_raceline_speed"] = np.zeros(0) if speed is None else speed
    return out


def save_kernel(kernel: Kernel, path: str | Path) -> int:
    """Write `kernel` to `path` atomically (write, fsync, rename, fsync the directory);
    returns its size."""
    path = Path(path)
    # each section as its raw bytes, a view (no copy) of the array: hashed and written as is
    dtypes = {**_SECTIONS, **_TRACK_SECTIONS, **_RACE_SECTIONS}
    version = RACE_FORMAT_VERSION if kernel.params.racing else FORMAT_VERSION
    arrays = {name: np.ascontiguousarray(a, dtype=dtypes[name]).reshape(-1).view(np.uint8)
              for name, a in _sections(kernel).items()}
    shapes = {name: list(np.shape(a)) for name, a in _sections(kernel).items()}
    layout, offset, end = {}, 0, 0
    for name, a in arrays.items():
        layout[name] = {"offset": offset, "bytes": a.nbytes, "dtype": dtypes[name], "shape": shapes[name],
                        "sha256": hashlib.sha256(a).hexdigest()}
        end = offset + a.nbytes
        offset += -(-a.nbytes // _ALIGN) * _ALIGN
    header = {
        "format": "viable-kernel", "version": version,
        "params": kernel.params.to_dict(), "vehicle": asdict(kernel.vehicle), "map": asdict(kernel.map),
        "grid": {"rows": kernel.rows, "cols": kernel.cols, "cells": kernel.n_cells},
        "states": kernel.n_states, "safe_states": kernel.safe_states,
        "build": kernel.build, "sections": layout,
    }
    head = json.dumps(header, indent=1).encode()
    start = -(-(_PREAMBLE.size + len(head)) // _ALIGN) * _ALIGN

    def write(f) -> None:
        f.write(_PREAMBLE.pack(MAGIC, version, len(head), hashlib.sha256(head).digest()))
        f.write(head)
        f.write(b"\0" * (start - f.tell()))
        for name, a in arrays.items():
            f.seek(start + layout[name]["offset"])
            f.write(a)                                  # the array's buffer, not a copy
        f.truncate(start + end)

    try:
        write_atomic(path, write)
    except OSError as e:
        raise InputError(path, f"cannot write the kernel file ({e.strerror or e})") from None
    return start + end


def read_header(path: str | Path) -> tuple[dict, memoryview, int]:
    """The validated header, the file's bytes and where the sections start."""
    path = Path(path)
    try:
        with open(path, "rb") as f:                # into a bytearray: the arrays stay writeable
            data = bytearray(path.stat().st_size)
            f.readinto(data)
    except FileNotFoundError:
        raise InputError(path, "kernel file not found") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, not a kernel file") from None
    except OSError as e:
        raise InputError(path, f"cannot read kernel file ({e.strerror or e})") from None
    if len(data) < _PREAMBLE.size:
        raise InputError(path, f"not a kernel file (only {len(data)} bytes)")
    magic, version, n, digest = _PREAMBLE.unpack_from(data)
    if magic != MAGIC:
        raise InputError(path, "not a kernel file (bad magic bytes)")
    if version not in READS_VERSIONS:
        raise InputError(path, f"kernel format version {version}, but this viable reads versions "
                               f"{', '.join(map(str, READS_VERSIONS))}; rebuild it with `viable kernel build`")
    if n > _MAX_HEADER or _PREAMBLE.size + n > len(data):
        raise InputError(path, f"truncated kernel file ({len(data)} bytes, header says {n} bytes of header)")
    head = bytes(data[_PREAMBLE.size:_PREAMBLE.size + n])
    if hashlib.sha256(head).digest() != digest:
        raise InputError(path, "corrupted kernel file (header checksum mismatch)")
    try:
        header = json.loads(head)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"corrupted kernel file (header is not JSON: {e})") from None
    if not isinstance(header, dict) or header.get("format") != "viable-kernel" or header.get("version") != version:
        raise InputError(path, "corrupted kernel file (header does not describe a viable kernel)")
    start = -(-(_PREAMBLE.size + n) // _ALIGN) * _ALIGN
    return header, memoryview(data), start


def _field(header: dict, path: Path, *keys, kind=None):
    value = header
    for key in keys:
        if not isinstance(value, dict) or key not in value:
            raise InputError(path, f"kernel header lacks '{'.'.join(keys)}'")
        value = value[key]
    if kind is not None and not isinstance(value, kind):
        raise InputError(path, f"kernel header field '{'.'.join(keys)}' has the wrong type")
    return value


def load_kernel(path: str | Path, track=None, params: KernelParams | None = None,
                vehicle: VehicleParams | None = None) -> Kernel:
    """Load and validate a kernel file.

    With `track`, refuses a kernel built for another map; with `params` / `vehicle`,
    refuses one built with other parameters.  Every problem is one `InputError`.
    """
    path = Path(path)
    header, data, start = read_header(path)
    try:
        kparams = KernelParams.from_dict(_field(header, path, "params", kind=dict), where=str(path))
    except TypeError:
        raise InputError(path, "kernel header has malformed parameters") from None
    vdata = _field(header, path, "vehicle", kind=dict)
    if set(vdata) != {f.name for f in fields(VehicleParams)} or not all(
            isinstance(v, (int, float)) and math.isfinite(v) for v in vdata.values()):
        raise InputError(path, "kernel header has malformed vehicle parameters")
    kvehicle = VehicleParams(**vdata)
    mdata = _field(header, path, "map", kind=dict)
    try:
        info = MapInfo(**{**mdata, "origin": tuple(mdata["origin"]), "shape": tuple(mdata["shape"])})
        if not (len(info.shape) == 2 and all(type(n) is int and 0 < n < 1 << 20 for n in info.shape)
                and len(info.origin) == 3 and all(isinstance(v, (int, float)) and math.isfinite(v)
                                                  for v in (*info.origin, info.resolution))):
            raise TypeError("map record")
    except (TypeError, KeyError):
        raise InputError(path, "kernel header has a malformed map record") from None
    rows = _field(header, path, "grid", "rows", kind=int)
    cols = _field(header, path, "grid", "cols", kind=int)
    n_cells = _field(header, path, "grid", "cells", kind=int)
    layout = _field(header, path, "sections", kind=dict)

    arrays, end = {}, start
    racing = header["version"] == RACE_FORMAT_VERSION
    if racing != kparams.racing:
        raise InputError(path, f"corrupted kernel file (version {header['version']} with "
                               f"{'no ' if not kparams.racing else ''}speed levels)")
    expected = {**_SECTIONS, **(_TRACK_SECTIONS if any(name in layout for name in _TRACK_SECTIONS) else {}),
                **(_RACE_SECTIONS if racing else {})}
    for name, dtype in expected.items():
        sec = _field(layout, path, name, kind=dict)
        try:
            offset, nbytes, shape, digest = int(sec["offset"]), int(sec["bytes"]), tuple(sec["shape"]), sec["sha256"]
            if not all(type(n) is int and 0 <= n < 1 << 40 for n in shape) or not isinstance(digest, str):
                raise ValueError("shape")
        except (KeyError, TypeError, ValueError, OverflowError):
            raise InputError(path, f"kernel section '{name}' is malformed") from None
        if sec.get("dtype") != dtype or nbytes != math.prod(shape) * np.dtype(dtype).itemsize:
            raise InputError(path, f"kernel section '{name}' has the wrong type or size")
        lo, hi = start + offset, start + offset + nbytes
        if offset < 0 or hi > len(data):
            raise InputError(path, f"truncated kernel file ({len(data)} bytes; section '{name}' ends at {hi})")
        raw = data[lo:hi]
        end = max(end, hi)
        if hashlib.sha256(raw).hexdigest() != digest:
            raise InputError(path, f"corrupted kernel file (section '{name}' checksum mismatch)")
        arrays[name] = np.frombuffer(raw, dtype=dtype).reshape(shape)

    if end != len(data):
        raise InputError(path, f"corrupted kernel file ({len(data) - end} bytes after the last section)")
    H, M, C = kparams.headings, kparams.table_modes, kparams.table_checks
    substates = arrays["substates"] if racing else None
    S = kparams.steering_states
    if racing:
        if substates.shape != (len(kparams.speeds), S) or not np.array_equal(
                substates[substates >= 0], np.arange(int((substates >= 0).sum()))) or (substates < -1).any():
            raise InputError(path, "corrupted kernel file (the speed and steering states are malformed)")
        S = int((substates >= 0).sum())
    n_states = n_cells * H * S
    expect = {"mask_words": (-(-rows * cols // 64),), "rank": (-(-rows * cols // 64),), "safe": (-(-n_states // 8),),
              "d_row": (H, S, M, C), "d_col": (H, S, M, C), "heading": (H, S, M, C), "steer": (H, S, M, C),
              "valid": (H, S, M)}
    if "track_free" in arrays:
        n = len(arrays["track_centerline"])
        expect.update(track_free=(-(-math.prod(info.shape) // 8),), track_centerline=(n, 2), track_widths=(n, 2),
                      track_raceline=(len(arrays["track_raceline"]), 2))
        if n < 3:
            raise InputError(path, "kernel section 'track_centerline' has fewer than 3 points")
    for name, shape in expect.items():
        if arrays[name].shape != shape:
            raise InputError(path, f"kernel section '{name}' has shape {arrays[name].shape}, expected {shape}")
    words, rank = arrays["mask_words"], arrays["rank"]
    if words.size and int(rank[-1]) + int(np.unpackbits(words[-1:].view(np.uint8)).sum()) != n_cells:
        raise InputError(path, "corrupted kernel file (track-cell mask does not match the cell count)")
    if (arrays["heading"] < 0).any() or (arrays["heading"] >= H).any() or (arrays["steer"] < 0).any() \
            or (arrays["steer"] >= S).any():
        raise InputError(path, "corrupted kernel file (transition table out of range)")

    if track is not None:
        other = MapInfo.of(track)
        if not info.same_map(other):
            raise InputError(path, f"built for map '{info.name}', not for '{other.name}': {info.difference(other)}")
    for given, stored, what in ((params, kparams, "kernel parameters"), (vehicle, kvehicle, "vehicle parameters")):
        if given is not None and given != stored:
            diff = [f"{f.name} {getattr(stored, f.name)!r} (wanted {getattr(given, f.name)!r})"
                    for f in fields(stored) if getattr(stored, f.name) != getattr(given, f.name)]
            raise InputError(path, f"built with other {what}: " + ", ".join(diff))

    table = Transitions(arrays["d_row"], arrays["d_col"], arrays["heading"], arrays["steer"],
                        arrays["valid"].astype(bool))
    build = header.get("build") if isinstance(header.get("build"), dict) else {}
    track_data = {name: arrays[name] for name in _TRACK_SECTIONS} if "track_free" in arrays else None
    if track_data is not None and racing:
        track_data["track_raceline_speed"] = arrays["track_raceline_speed"]
    return Kernel(params=kparams, vehicle=kvehicle, map=info, rows=rows, cols=cols, n_cells=n_cells,
                  mask_words=words, rank=rank, safe=arrays["safe"], table=table, build=build, track_data=track_data,
                  substates=substates)
