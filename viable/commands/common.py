"""What several commands share: the --map options, checked numbers and output paths, JSON
output, progress bars."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

from shared.errors import EXIT_BAD_INPUT, InputError
from shared.track import Track, TrackSource
from shared.vehicle_model import MAX_SPEED


class Parser(argparse.ArgumentParser):
    """argparse with the project's error style: one line naming the bad value, exit 2."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def add_map_argument(parser: argparse.ArgumentParser,
                     help: str = "map_server YAML with its centerline CSV beside it (default: the built-in track)"
                     ) -> None:
    """`--map`, and `--centerline` / `--raceline` for files not named or placed as the map's;
    read them with `track_source(args)`."""
    parser.add_argument("--map", metavar="M.yaml", default=None, help=help)
    parser.add_argument("--centerline", metavar="FILE.csv", default=None,
                        help="the map's centerline, x, y, w_right, w_left (default: M_centerline.csv beside it, "
                             "or T_centerline.csv for a T_map.yaml)")
    parser.add_argument("--raceline", metavar="FILE.csv", default=None,
                        help="the map's raceline, s, x, y, psi, kappa, vx[, ax] separated by ',' or ';' (default: "
                             "M_raceline.csv or T_raceline.csv beside it, if there); the reference path when there "
                             "is no centerline")


def track_source(args: argparse.Namespace) -> TrackSource:
    """The track the --map options name (an InputError for --centerline/--raceline without --map)."""
    return TrackSource(args.map, args.centerline, args.raceline)


def add_recording_arguments(parser: argparse.ArgumentParser, note: str = "") -> None:
    """`--no-recording` (sets `args.record`) and `--rerun-connect URL`, as every training command has them."""
    parser.add_argument("--no-recording", dest="record", action="store_false",
                        help=f"do not write RUN_DIR/recording.rrd{note}")
    parser.add_argument("--rerun-connect", metavar="URL", default=None,
                        help=f"also stream to a rerun viewer, e.g. rerun+http://laptop:9876/proxy{note}")


def racing(args: argparse.Namespace) -> bool:
    """Whether `--race` (or `--recipe race`) asks for a racing policy; an InputError for
    `--race` with another `--recipe`, or a racing policy with a `--speed` of its own."""
    from shared.recipes import RACING

    if args.race and args.recipe not in (None, RACING):
        raise InputError("--recipe", f"--race is the {RACING} recipe's policy (steering and speed); leave "
                                     f"--recipe out, or drop --race")
    race = args.race or args.recipe == RACING
    if race and getattr(args, "speed", None) is not None:
        raise InputError("--speed", "a racing policy picks its own speed within the racing kernel's range; leave "
                                    "--speed out with --race")
    return race


def load_map(source: TrackSource | str | None) -> Track:
    """The track of a TrackSource, or of a bare map path (None: the built-in track)."""
    return (source if isinstance(source, TrackSource) else TrackSource(source)).load()


def map_name(source: TrackSource | str | None) -> str:
    """How outputs name the track: the map path or 'builtin', and any file given in place of one beside it."""
    return str(source if isinstance(source, TrackSource) else TrackSource(source))


def emit_json(obj: dict) -> None:
    """The single machine-readable result object on stdout."""
    json.dump(obj, sys.stdout, separators=(",", ":"))
    sys.stdout.write("\n")
    sys.stdout.flush()


def progress(total: int, desc: str, enabled: bool = True):
    """A progress bar on stderr (quiet when stderr is not a terminal)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", file=sys.stderr, dynamic_ncols=True,
                disable=not enabled or not sys.stderr.isatty(), mininterval=0.5)


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def int_arg(low: int, high: int, unit: str = ""):
    """An argparse type: a whole number in [low, high], refused where it is parsed, in a
    message naming the flag."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be a whole number in [{low}, {high}]{unit}, got {text!r}")
        return value

    return parse


def tcp_port(text: str) -> int:
    value = int(text)
    if not 0 < value < 65536:
        raise argparse.ArgumentTypeError(f"must be a TCP port (1..65535), got {value}")
    return value


def float_arg(low: float | None = None, high: float | None = None, *, above: bool = False, unit: str = ""):
    """An argparse type: a finite number at least `low` (above it with `above`) and at
    most `high`, so a bad value is refused where it is parsed, in a message naming the flag."""
    if low is not None and high is not None:
        wanted = f" in {'(' if above else '['}{low:g}, {high:g}]"
    elif low is not None:
        wanted = f" {'>' if above else '>='} {low:g}"
    else:
        wanted = "" if high is None else f" <= {high:g}"

    def parse(text: str) -> float:
        try:
            value, shown = float(text), text
        except ValueError:
            value, shown = math.nan, repr(text)
        if not (math.isfinite(value) and (low is None or value > low or (not above and value == low))
                and (high is None or value <= high)):
            raise argparse.ArgumentTypeError(f"must be a finite number{wanted}{unit}, got {shown}")
        return value

    return parse


finite_float = float_arg()
positive_float = float_arg(0, above=True)
non_negative_float = float_arg(0)
# the speed of the car, the simulator, a kernel or an evaluation: one limit for every command
speed_arg = float_arg(0, MAX_SPEED, above=True, unit=" m/s")


def writable_dir(path: str | Path, flag: str | None = None) -> Path:
    """`path` as a folder files can be written in, created if missing; else InputError
    naming `flag` and the path.  Called before a command starts work, so a bad output
    path costs nothing."""
    path = Path(path)
    problem = _folder_problem(path)
    if problem:
        raise InputError(f"{flag} {path}" if flag else path, problem)
    return path


def writable_file(path: str | Path, flag: str | None = None) -> Path:
    """`path` as a file that can be written: not a folder, in a folder that takes files
    (created if missing); else InputError naming `flag` and the path."""
    path = Path(path)
    problem = "is a folder; give a file name" if path.is_dir() else _folder_problem(path.parent, itself=False)
    if problem:
        raise InputError(f"{flag} {path}" if flag else path, problem)
    return path


def _folder_problem(path: Path, itself: bool = True) -> str | None:
    """Why files cannot be written in folder `path` (made if missing), in words naming
    the folder at fault (unless it is the path the error names, `itself`); None when
    they can (a temporary file is made and removed)."""
    for parent in (path, *path.parents):
        if parent.exists() and not parent.is_dir():
            return "is a file, not a folder" if itself and parent == path else f"{parent} is a file, not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".viable-probe-", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except PermissionError:
        return f"no permission to write in {_nearest_existing(path)}"
    except OSError as e:
        return f"cannot write in {path} ({e.strerror or e})"
    return None


def _nearest_existing(path: Path) -> Path:
    return next((p for p in (path, *path.parents) if p.exists()), path)


class Status:
    """Live progress of a long-running node on stderr: a bar on a terminal, else one
    plain line every `every_s` seconds (what a log such as journalctl keeps), every
    value named: `learner: updates=1200 stored=5000 ...`, `train: steps=300/3000 ...`."""

    def __init__(self, desc: str, total: int | None = None, unit: str = "step", every_s: float = 10.0):
        import time

        self.desc, self.every_s, self._clock = desc, every_s, time.monotonic
        self.unit, self.total = unit, total
        self.tty = sys.stderr.isatty()
        self._bar = progress(total, desc) if self.tty else None
        if self._bar is not None:
            self._bar.unit = unit
        self._last = self._clock() - every_s          # off a terminal the first update prints at once

    def update(self, n: int, **fields) -> None:
        if self._bar is not None:
            self._bar.update(n - self._bar.n)
            self._bar.set_postfix(fields, refresh=False)
        elif self._clock() - self._last >= self.every_s:
            self._last = self._clock()
            count = f"{self.unit}s={n}" + (f"/{self.total}" if self.total else "")
            print(" ".join([f"{self.desc}: {count}", *(f"{k}={v}" for k, v in fields.items())]), file=sys.stderr,
                  flush=True)

    def note(self, text: str) -> None:
        """A line of its own, at once (what the run is doing before, between or after the steps)."""
        if self._bar is not None:
            self._bar.write(f"{self.desc}: {text}", file=sys.stderr)
        else:
            print(f"{self.desc}: {text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> "Status":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
