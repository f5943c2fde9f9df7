"""What several commands share: the --map option, JSON output, progress bars."""

from __future__ import annotations

import argparse
import json
import sys

from shared.builtin_track import builtin_track
from shared.errors import EXIT_BAD_INPUT
from shared.track import Track, load_track


class Parser(argparse.ArgumentParser):
    """argparse with the project's error style: one line naming the bad value, exit 2."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def add_map_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", metavar="M.yaml", default=None,
                        help="map_server YAML with a centerline CSV beside it (default: the built-in track)")


def add_recording_arguments(parser: argparse.ArgumentParser, note: str = "") -> None:
    """`--no-recording` (sets `args.record`) and `--rerun-connect URL`, as every training command has them."""
    parser.add_argument("--no-recording", dest="record", action="store_false",
                        help=f"do not write RUN_DIR/recording.rrd{note}")
    parser.add_argument("--rerun-connect", metavar="URL", default=None,
                        help=f"also stream to a rerun viewer, e.g. rerun+http://laptop:9876/proxy{note}")


def load_map(path: str | None) -> Track:
    return builtin_track() if path is None else load_track(path)


def map_name(path: str | None) -> str:
    return "builtin" if path is None else path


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


class Status:
    """Live progress of a long-running node on stderr: a bar on a terminal, else one
    plain line every `every_s` seconds (what a log such as journalctl keeps)."""

    def __init__(self, desc: str, total: int | None = None, unit: str = "step", every_s: float = 10.0):
        import time

        self.desc, self.every_s, self._clock = desc, every_s, time.monotonic
        self.tty = sys.stderr.isatty()
        self._bar = progress(total, desc) if self.tty else None
        if self._bar is not None:
            self._bar.unit = unit
        self._last = self._clock()

    def update(self, n: int, **fields) -> None:
        if self._bar is not None:
            self._bar.update(n - self._bar.n)
            self._bar.set_postfix(fields, refresh=False)
        elif self._clock() - self._last >= self.every_s:
            self._last = self._clock()
            print(f"{self.desc}: {n} " + " ".join(f"{k}={v}" for k, v in fields.items()), file=sys.stderr,
                  flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> "Status":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
